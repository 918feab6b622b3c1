"""Process-wide settings that make CPU training steps cheaper without touching their maths.

:func:`keep_freed_memory` (issue 17). A training step allocates and frees the same large
buffers every step (activations, the loss code's per-pixel maps, their gradients). glibc's
``malloc`` gives freed memory at the top of its heap back to the kernel once more than
``M_TRIM_THRESHOLD`` bytes are free, and serves blocks above ``M_MMAP_THRESHOLD`` with fresh
``mmap`` pages. Either way the next step touches new pages, and the kernel takes a page fault
and zeroes 4 KiB for each one. Measured with glibc's defaults (``benchmarks/speed.py --malloc
default``, ResNet18, B=2, 2 cores, 2026-12-21): a median of 4,634 minor faults per PCG step at
96x320 and 11,028 at 192x640, against 1 for the networks-only step. Raising both thresholds keeps
the freed memory in the process, so later steps reuse it: the same operations on the same values,
with 1 fault per step at both sizes. The process's peak resident memory did not change (1691 vs
1703 MiB over 6 rounds of both steps at 96x320); what changes is that it no longer shrinks
between steps.

Only glibc has ``mallopt``; elsewhere (macOS, musl, Windows) this does nothing and returns False.
The ``dcpi`` command line applies it at start (:func:`apply_settings`) unless the runtime setting
``keep_freed_memory`` (:mod:`dcpi.settings`, environment override ``DCPI_KEEP_FREED_MEMORY=0``) is off.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

from dcpi import settings

# <malloc.h>
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

#: glibc's upper limit for M_MMAP_THRESHOLD on 64-bit systems (4 * 1024 * 1024 * sizeof(long)):
#: blocks above it are always mmap-ed
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024
#: free memory at the top of the heap that glibc keeps before it trims (1 GiB)
DEFAULT_TRIM_THRESHOLD = 1 << 30

_applied: dict | None = None


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def keep_freed_memory(trim_threshold: int = DEFAULT_TRIM_THRESHOLD,
                      mmap_threshold: int = MMAP_THRESHOLD_MAX) -> bool:
    """Set glibc's ``M_TRIM_THRESHOLD`` and ``M_MMAP_THRESHOLD`` so that memory a step frees is
    reused by the next one instead of being returned to the kernel and faulted in again.

    Returns True when both settings were accepted (glibc), False where ``mallopt`` is missing
    or refused a value (nothing is changed then, or only what was accepted). Safe to call more
    than once; the values of the last successful call are in :func:`applied`."""
    global _applied
    if not 0 < mmap_threshold <= MMAP_THRESHOLD_MAX:
        raise ValueError(f"mmap_threshold must be in (0, {MMAP_THRESHOLD_MAX}], got {mmap_threshold}")
    if trim_threshold <= 0:
        raise ValueError(f"trim_threshold must be > 0, got {trim_threshold}")
    libc = _libc()
    if libc is None:
        return False
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    trim = min(int(trim_threshold), 2**31 - 1)  # mallopt takes an int
    ok = libc.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok = libc.mallopt(M_TRIM_THRESHOLD, trim) == 1 and ok
    if ok:
        _applied = {"trim_threshold": trim, "mmap_threshold": int(mmap_threshold)}
    return ok


def applied() -> dict | None:
    """The thresholds of the last successful :func:`keep_freed_memory`, or None."""
    return None if _applied is None else dict(_applied)


def apply_settings() -> bool:
    """:func:`keep_freed_memory` unless ``dcpi.settings.get().keep_freed_memory`` is off (the
    settings read ``DCPI_KEEP_FREED_MEMORY`` from the environment); what the ``dcpi`` command line
    calls at start. Returns whether the thresholds were set."""
    if not settings.get().keep_freed_memory:
        return False
    return keep_freed_memory()
