"""The networks' precision and memory format on the CPU (issue #40): ``DCPIDepth(cpu_precision=...,
cpu_channels_last=...)``.

* ``cpu_precision="bf16-mixed"``: the DepthNet's and the PoseNet's forward passes run under
  ``torch.autocast("cpu", dtype=torch.bfloat16)`` (the FlowNet turns autocast off inside and
  runs in float32 under any precision, as the release runs RAFT: ``dcpi.models.FlowNet.forward``);
  what they return is cast to float32 before the geometry and the losses (the project's autocast
  rule: geometry, triangulation, the losses and the optimiser state stay float32; the parameters
  and their gradients stay float32, autocast only changes the dtype that the operations compute in).
* ``cpu_channels_last=True``: the networks' parameters and their image inputs in
  ``torch.channels_last`` memory format (the same values; oneDNN's convolutions prefer it).

Both apply on the CPU only. On a GPU the Trainer's ``precision`` flag (AMP) sets the precision,
as before, and these settings are ignored with a warning at the start of ``fit``.

**An unsupported CPU is an error, not a fallback.** bf16 is "supported" when the CPU has native
bf16 arithmetic: x86 ``avx512_bf16`` or ``amx_bf16`` (Cooper Lake, Sapphire Rapids and later, AMD
Zen 4 and later), ARM ``bf16`` (Neoverse V1/N2, Graviton 3 and later). Elsewhere (e.g. an AVX2-only
CPU) torch's bf16 autocast still runs, but by converting every operand, so it is slower than float32
*and* less precise: neither what the setting was asked for. Falling back to float32 with a warning
would instead run a different experiment than the config records (its ``hparams.yaml`` would say
bf16). So ``fit`` stops at its start with :class:`UnsupportedPrecisionError`, which names the
setting, what the CPU lacks and the fix. Only ``fit`` checks; ``compute_losses`` itself runs what
it is given (the speed benchmark times emulated bf16 on purpose, saying so).
"""
from __future__ import annotations

import contextlib
import platform
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

#: the values of ``DCPIDepth(cpu_precision=...)``
CPU_PRECISIONS = ("32", "bf16-mixed")
#: the /proc/cpuinfo flags that mean native bf16 arithmetic (x86; ARM names it ``bf16``)
X86_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
ARM_BF16_FLAGS = ("bf16",)


class UnsupportedPrecisionError(RuntimeError):
    """``cpu_precision="bf16-mixed"`` on a CPU without native bf16 arithmetic."""


def cpu_bf16_flags(cpuinfo: str | None = None) -> set[str]:
    """The native-bf16 feature flags of this CPU (a subset of :data:`X86_BF16_FLAGS` /
    :data:`ARM_BF16_FLAGS`), read from ``cpuinfo`` (the text of ``/proc/cpuinfo``; None: read it).
    Empty where there is no ``/proc/cpuinfo`` (macOS, Windows)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return set()
    found: set[str] = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            found |= set(value.split()) & set(X86_BF16_FLAGS + ARM_BF16_FLAGS)
    return found


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 arithmetic (the seam that tests patch)."""
    return bool(cpu_bf16_flags())


def check_cpu_precision(precision: str) -> None:
    """Raise ``ValueError`` for an unknown ``precision`` and :class:`UnsupportedPrecisionError`
    for ``"bf16-mixed"`` on a CPU without native bf16 (see the module docstring)."""
    if precision not in CPU_PRECISIONS:
        raise ValueError(f"cpu_precision must be one of {list(CPU_PRECISIONS)}, got {precision!r}")
    if precision == "bf16-mixed" and not cpu_supports_bf16():
        cap = torch.backends.cpu.get_cpu_capability()
        raise UnsupportedPrecisionError(
            f"cpu_precision='bf16-mixed' needs a CPU with native bf16 arithmetic (one of the flags "
            f"{', '.join(X86_BF16_FLAGS)} on x86, {', '.join(ARM_BF16_FLAGS)} on ARM); this CPU "
            f"({platform.machine()}, torch capability {cap}) has none of them, so bf16 would run emulated, "
            f"slower than float32. Set --model.init_args.cpu_precision 32 (the default).")


def check_settings(precision: str, channels_last: bool) -> None:
    """Type checks of the settings at construction (nothing about the CPU)."""
    if precision not in CPU_PRECISIONS:
        raise ValueError(f"cpu_precision must be one of {list(CPU_PRECISIONS)}, got {precision!r}")
    if not isinstance(channels_last, bool):
        raise TypeError(f"cpu_channels_last must be a bool, got {channels_last!r}")


def network_autocast(precision: str, device_type: str) -> contextlib.AbstractContextManager:
    """The context the networks' forward passes run in: bf16 autocast for ``"bf16-mixed"`` on the
    CPU, nothing otherwise (``"32"``, or any other device: the Trainer's precision rules there)."""
    if precision == "bf16-mixed" and device_type == "cpu":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def to_float32(x: Any) -> Any:
    """``x`` (a tensor, or a dict / list / tuple of them) with every bf16/fp16 tensor as float32
    (the autograd path kept); float32 tensors are returned as they are."""
    if isinstance(x, Tensor):
        return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x
    if isinstance(x, dict):
        return {k: to_float32(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_float32(v) for v in x)
    return x


def set_memory_format(nets: Iterable[nn.Module | None], channels_last: bool) -> None:
    """Convert the networks' 4-d parameters and buffers in place to ``channels_last`` (or back to
    contiguous); the Parameter objects stay the same, so an optimiser holding them is unaffected."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    for net in nets:
        if net is not None:
            net.to(memory_format=fmt)


def image_format(x: Tensor, channels_last: bool) -> Tensor:
    """An image batch (B,C,H,W) in the networks' memory format (a copy only when it changes)."""
    return x.contiguous(memory_format=torch.channels_last) if channels_last and x.dim() == 4 else x
