"""Process-wide runtime switches: the one place that reads the environment.

These are not model settings (those live in the YAML configs and the typed dataclasses); they choose
*how* the same maths runs on this machine:

=====================  ==============================  ===========================================
field                  environment override            what it does
=====================  ==============================  ===========================================
``photometric_kernel``  ``DCPI_PHOTOMETRIC_KERNEL``     ``auto`` (the fused C++ kernel where it
                                                        builds, else torch), ``cpp`` (required),
                                                        ``torch`` (the reference, no build)
``keep_freed_memory``   ``DCPI_KEEP_FREED_MEMORY``      glibc keeps freed memory between steps
                                                        (:mod:`dcpi.runtime`); ``0`` turns it off
``debug``               ``DCPI_DEBUG``                  the command line prints full tracebacks
=====================  ==============================  ===========================================

:func:`get` returns the settings, read from the environment once per process; :func:`update`
changes them for the rest of the process (tests and drivers), :func:`overridden` for a block. A
malformed value is an error that names the variable.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Literal, get_args

Kernel = Literal["auto", "cpp", "torch"]
KERNELS: tuple[str, ...] = get_args(Kernel)

#: the environment variable of each field
ENV = {
    "photometric_kernel": "DCPI_PHOTOMETRIC_KERNEL",
    "keep_freed_memory": "DCPI_KEEP_FREED_MEMORY",
    "debug": "DCPI_DEBUG",
}
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off", "")


@dataclasses.dataclass(frozen=True)
class Settings:
    photometric_kernel: Kernel = "auto"
    keep_freed_memory: bool = True
    debug: bool = False

    def __post_init__(self) -> None:
        if self.photometric_kernel not in KERNELS:
            raise ValueError(f"photometric_kernel must be one of {list(KERNELS)}, got {self.photometric_kernel!r} "
                             f"(dcpi.settings; environment: {ENV['photometric_kernel']})")
        for name in ("keep_freed_memory", "debug"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool, got {getattr(self, name)!r} (dcpi.settings)")


def _flag(name: str, raw: str) -> bool:
    value = raw.strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise ValueError(f"{ENV[name]}={raw!r}: expected one of {list(_TRUE)} or {[v for v in _FALSE if v]}")


def from_env(environ: Mapping[str, str] | None = None) -> Settings:
    """The defaults, with each variable of :data:`ENV` that is set applied."""
    env = os.environ if environ is None else environ
    fields: dict = {}
    raw = env.get(ENV["photometric_kernel"])
    if raw is not None:
        kernel = raw.strip().lower()
        if kernel not in KERNELS:
            raise ValueError(f"{ENV['photometric_kernel']}={raw!r}: expected one of {list(KERNELS)}")
        fields["photometric_kernel"] = kernel
    for name in ("keep_freed_memory", "debug"):
        raw = env.get(ENV[name])
        if raw is not None:
            fields[name] = _flag(name, raw)
    return Settings(**fields)


_current: Settings | None = None


def get() -> Settings:
    """The process's settings (the environment is read on the first call)."""
    global _current
    if _current is None:
        _current = from_env()
    return _current


def update(**fields) -> Settings:
    """Change fields for the rest of the process; returns the new settings."""
    global _current
    _current = dataclasses.replace(get(), **fields)
    return _current


@contextmanager
def overridden(**fields) -> Iterator[Settings]:
    """The settings with ``fields`` changed inside the block, restored after it."""
    global _current
    before = get()
    _current = dataclasses.replace(before, **fields)
    try:
        yield _current
    finally:
        _current = before
