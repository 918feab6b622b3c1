"""dcpi.settings: the runtime switches and their one environment override each."""

import pytest

from dcpi import settings


def test_defaults_without_environment():
    s = settings.from_env({})
    assert s == settings.Settings(photometric_kernel="auto", keep_freed_memory=True, debug=False)


@pytest.mark.parametrize("value,want", [("torch", "torch"), (" CPP ", "cpp"), ("auto", "auto")])
def test_kernel_from_environment(value, want):
    assert settings.from_env({"DCPI_PHOTOMETRIC_KERNEL": value}).photometric_kernel == want


@pytest.mark.parametrize("value,want", [("0", False), ("off", False), ("no", False), ("1", True), ("yes", True)])
def test_flags_from_environment(value, want):
    s = settings.from_env({"DCPI_KEEP_FREED_MEMORY": value, "DCPI_DEBUG": value})
    assert s.keep_freed_memory is want and s.debug is want


def test_empty_debug_is_off():
    assert settings.from_env({"DCPI_DEBUG": ""}).debug is False


@pytest.mark.parametrize("env,name", [({"DCPI_PHOTOMETRIC_KERNEL": "cuda"}, "DCPI_PHOTOMETRIC_KERNEL"),
                                      ({"DCPI_KEEP_FREED_MEMORY": "maybe"}, "DCPI_KEEP_FREED_MEMORY"),
                                      ({"DCPI_DEBUG": "2x"}, "DCPI_DEBUG")])
def test_malformed_value_names_the_variable(env, name):
    with pytest.raises(ValueError, match=name):
        settings.from_env(env)


def test_bad_field_in_code_is_refused():
    with pytest.raises(ValueError, match="photometric_kernel"):
        settings.Settings(photometric_kernel="gpu")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="debug"):
        settings.Settings(debug="1")  # type: ignore[arg-type]


def test_overridden_restores_and_update_persists():
    before = settings.get()
    with settings.overridden(debug=not before.debug) as inside:
        assert settings.get() is inside and inside.debug is (not before.debug)
    assert settings.get() == before
    try:
        assert settings.update(keep_freed_memory=False).keep_freed_memory is False
        assert settings.get().keep_freed_memory is False
    finally:
        settings.update(keep_freed_memory=before.keep_freed_memory)
