"""dcpi.runtime.keep_freed_memory: glibc keeps the memory a step frees, so the next step does not
fault it in again (issue 17). Each case runs in a fresh interpreter: the setting is process-wide."""
import os
import platform
import subprocess
import sys
import textwrap

import pytest

import dcpi.runtime as rt
from dcpi import settings

# Allocate and touch 5 x 8 MiB, free it all, 20 times: with glibc's defaults the 40 MiB at the top
# of the heap exceed the (dynamic) trim threshold and go back to the kernel every time, so every
# round faults ~10,000 pages in again.
_PROBE = textwrap.dedent("""
    import resource, sys
    from dcpi.runtime import keep_freed_memory
    if sys.argv[1] == "keep":
        assert keep_freed_memory(), "mallopt refused"
    def rounds(n):
        for _ in range(n):
            blocks = [bytearray(8 << 20) for _ in range(5)]  # zero-filled: every page touched
            del blocks
    rounds(2)  # warm-up: the dynamic thresholds settle
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    rounds(20)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
""")

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="needs glibc's mallopt (Linux)")


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@glibc
def test_kept_memory_is_not_faulted_in_again():
    default, kept = _faults("default"), _faults("keep")
    # 20 rounds x 40 MiB = 204,800 pages: glibc's defaults fault most of them in again
    assert default > 50_000, default
    assert kept < 1_000, kept


@glibc
def test_keep_freed_memory_reports_what_it_set():
    code = ("from dcpi.runtime import keep_freed_memory, applied, MMAP_THRESHOLD_MAX\n"
            "assert applied() is None\n"
            "assert keep_freed_memory(trim_threshold=1 << 28)\n"
            "print(applied())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == str({"trim_threshold": 1 << 28, "mmap_threshold": 32 << 20})


def test_bad_thresholds_are_refused_by_name():
    with pytest.raises(ValueError, match="mmap_threshold"):
        rt.keep_freed_memory(mmap_threshold=64 << 20)  # above glibc's limit: mallopt would refuse it
    with pytest.raises(ValueError, match="trim_threshold"):
        rt.keep_freed_memory(trim_threshold=0)


@pytest.mark.parametrize("on", [False, True])
def test_the_setting_switches_it(monkeypatch, on):
    calls = []
    monkeypatch.setattr(rt, "keep_freed_memory", lambda: calls.append(1) or True)
    with settings.overridden(keep_freed_memory=on):
        assert rt.apply_settings() is on
    assert len(calls) == int(on)


@glibc
@pytest.mark.parametrize("value, on", [("0", False), ("off", False), ("1", True), (None, True)])
def test_the_environment_override_reaches_it_through_the_settings(value, on):
    """``DCPI_KEEP_FREED_MEMORY`` (read by dcpi.settings only) decides, in a fresh process."""
    env = {k: v for k, v in os.environ.items() if k != "DCPI_KEEP_FREED_MEMORY"}
    if value is not None:
        env["DCPI_KEEP_FREED_MEMORY"] = value
    code = "import dcpi.runtime as rt\nprint(rt.apply_settings(), rt.applied() is not None)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.split() == [str(on), str(on)]


@glibc
@pytest.mark.parametrize("value, on", [("0", False), (None, True)])
def test_the_command_line_applies_it_at_start(tmp_path, value, on):
    """``dcpi`` sets the thresholds before it runs a command (here one that fails on its config
    file at once), unless the setting is off; in a fresh process, as the command line runs."""
    env = {k: v for k, v in os.environ.items() if k != "DCPI_KEEP_FREED_MEMORY"}
    if value is not None:
        env["DCPI_KEEP_FREED_MEMORY"] = value
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [unclosed\n")
    code = ("import sys, dcpi.cli as cli, dcpi.runtime as rt\n"
            f"rc = cli.main(['fit', '--config', {str(bad)!r}])\n"
            "print(rc, rt.applied() is not None)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.split() == ["2", str(on)]
