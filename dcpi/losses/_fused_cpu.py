"""The fused CPU kernels of the PCG stream (``csrc/photometric.cpp``, issue #17): accelerators of
the torch code, tested against it at a stated tolerance (``tests/test_fused_kernel.py``).

* The per-pair photometric error: eq. (2)'s SSIM + L1 error of :func:`dcpi.losses.photometric.
  photometric_error` (the reference) and its gradient, in one pass for the forward and three for
  the backward instead of some ninety memory-bound torch passes.
* The rigid warp's grid (:func:`rigid_grid`): eq. (1) and ``grid_sample``'s sampling grid, as
  ``geometry.rigid_flow`` + ``geometry.warp`` compute them, and their gradient, in one pass each.

It is built on first use with ``torch.utils.cpp_extension`` (a C++ compiler and ``ninja`` are
needed; about a minute, then cached under ``TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``).
Whether it runs is the setting ``dcpi.settings.get().photometric_kernel`` (environment:
``DCPI_PHOTOMETRIC_KERNEL``; ``dcpi.settings.update`` / ``overridden`` in code):

* ``auto`` (default): the fused kernel for float32 CPU tensors when it builds; otherwise the torch
  formulation, with one warning that says why;
* ``cpp``: the fused kernel, and an error if it cannot be built;
* ``torch``: the torch formulation (CUDA tensors always take it).
"""
from __future__ import annotations

import hashlib
import os
import platform
import warnings
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor
from torch.autograd.function import FunctionCtx, once_differentiable

from dcpi import settings
from dcpi._kernels import CLAMP_GRAD_INCLUSIVE

SOURCE = Path(__file__).resolve().parent / "csrc" / "photometric.cpp"
#: -ffp-contract=off: no fused multiply-add, which rounds differently from torch's separate ops
CFLAGS = ["-O3", "-ffp-contract=off", "-march=native"]

_ext: ModuleType | None | bool = None  # the built module; False once a build has failed
_error: str | None = None
_warned = False  # the fallback warning is given once per process


def _cpu_tag() -> str:
    """-march=native compiles for this CPU: the cache name carries its model and flags, so that a
    home directory shared with another CPU never loads a binary built for this one."""
    info = platform.machine()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        info += "".join(ln for ln in lines if ln.startswith(("model name", "flags")))[:4096]
    except OSError:
        pass
    return hashlib.sha1(info.encode()).hexdigest()[:10]


def _ninja_on_path() -> None:
    """torch's builder runs ``ninja`` from PATH; the ``ninja`` package's binary is there only when
    its environment is activated (a venv's python run by its full path is not), so add it."""
    try:
        import ninja
    except ImportError:
        return
    bin_dir = getattr(ninja, "BIN_DIR", None)
    path = os.environ.get("PATH", "")
    if bin_dir and bin_dir not in path.split(os.pathsep):
        os.environ["PATH"] = bin_dir + (os.pathsep + path if path else "")


def _load(strict: bool = False) -> ModuleType | None:
    global _ext, _error, _warned
    if _ext is None:
        try:
            from torch.utils.cpp_extension import load

            _ninja_on_path()
            _ext = load(name=f"dcpi_photometric_{_cpu_tag()}", sources=[str(SOURCE)], extra_cflags=CFLAGS,
                        verbose=False)
        except Exception as e:  # no compiler, no ninja, a read-only cache: fall back, say why
            _ext, _error = False, f"{type(e).__name__}: {e}"
    if _ext is False:
        msg = (f"the fused photometric kernel ({SOURCE.name}) could not be built: {_error}. "
               "It needs a C++ compiler and ninja (pip install ninja).")
        if strict:
            raise RuntimeError(msg)
        if not _warned:
            _warned = True
            warnings.warn(msg + " Using the torch formulation (the same values, slower on the CPU).", stacklevel=3)
        return None
    assert isinstance(_ext, ModuleType)
    return _ext


def _built() -> ModuleType:
    """The extension, for the kernels below (called after :func:`applies` said yes)."""
    if not isinstance(_ext, ModuleType):
        raise RuntimeError("the fused photometric kernel is not built: call dcpi.losses._fused_cpu.applies first")
    return _ext


def available() -> bool:
    """Whether the fused kernel is built (building it now if needed); never raises."""
    try:
        return _load() is not None
    except RuntimeError:
        return False


def applies(x: Tensor) -> bool:
    """Whether the fused kernel computes the error of ``x`` under the current setting."""
    k = settings.get().photometric_kernel
    if k == "torch" or x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    return _load(strict=(k == "cpp")) is not None


def _c(t: Tensor) -> Tensor:
    return t if t.is_contiguous() else t.contiguous()


class _FusedPhotometricError(torch.autograd.Function):
    @staticmethod
    def forward(ctx: FunctionCtx, x: Tensor, y: Tensor, yp: Tensor, mu_y: Tensor, mu2: Tensor, sigma_y: Tensor,
                alpha: float, c1: float, c2: float) -> Tensor:
        args = tuple(_c(t) for t in (x, y, yp, mu_y, mu2, sigma_y))
        ctx.save_for_backward(*args)
        ctx.consts = (alpha, c1, c2)  # type: ignore[attr-defined]  # FunctionCtx holds what backward needs
        return _built().forward(*args, alpha, c1, c2)

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, g: Tensor) -> tuple[Tensor | None, ...]:
        saved = ctx.saved_tensors  # type: ignore[attr-defined]  # set by save_for_backward
        gx = _built().backward(_c(g), *saved, *ctx.consts, CLAMP_GRAD_INCLUSIVE)  # type: ignore[attr-defined]
        return gx, None, None, None, None, None, None, None, None


def photometric_error(x: Tensor, y: Tensor, yp: Tensor, mu_y: Tensor, mu2: Tensor, sigma_y: Tensor,
                      alpha: float, c1: float, c2: float) -> Tensor:
    """(B,1,H,W) error of ``x`` against the target given by its statistics (call :func:`applies`
    first); differentiable with respect to ``x``. ``c1``, ``c2`` are SSIM's constants, passed by
    :mod:`dcpi.losses.photometric`, which owns them (it imports this module, not the reverse)."""
    if x.requires_grad and torch.is_grad_enabled():
        out: Tensor = _FusedPhotometricError.apply(x, y, yp, mu_y, mu2, sigma_y, alpha, c1, c2)
        return out
    return _built().forward(*(_c(t) for t in (x, y, yp, mu_y, mu2, sigma_y)), alpha, c1, c2)


def _rigid_args(depth: Tensor, rays: Tensor, K: Tensor, T: Tensor) -> tuple[Tensor, ...]:
    """The kernel's (depth, rays, R, t, K), contiguous."""
    return _c(depth), _c(rays), T[:, :3, :3].contiguous(), T[:, :3, 3].contiguous(), _c(K)


class _RigidGrid(torch.autograd.Function):
    """``grid_sample``'s grid of eq. (1)'s rigid warp (``csrc/photometric.cpp``, ``rigid_grid_*``)."""

    @staticmethod
    def forward(ctx: FunctionCtx, depth: Tensor, rays: Tensor, K: Tensor, T: Tensor, min_depth: float) -> Tensor:
        args = _rigid_args(depth, rays, K, T)
        ctx.save_for_backward(*args)
        ctx.min_depth = min_depth  # type: ignore[attr-defined]  # FunctionCtx holds what backward needs
        return _built().rigid_grid_forward(*args, min_depth).permute(0, 2, 3, 1)

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, g: Tensor) -> tuple[Tensor | None, ...]:
        saved = ctx.saved_tensors  # type: ignore[attr-defined]  # set by save_for_backward
        gX, P, g_depth = _built().rigid_grid_backward(_c(g), *saved, ctx.min_depth,  # type: ignore[attr-defined]
                                                      CLAMP_GRAD_INCLUSIVE)
        g_T = None
        if ctx.needs_input_grad[3]:  # type: ignore[attr-defined]  # set by autograd
            # the reductions over the pixels: bmm for R, sum for t
            g_T = gX.new_zeros((gX.shape[0], 4, 4))
            g_T[:, :3, :3] = gX.bmm(P.transpose(1, 2))
            g_T[:, :3, 3:] = gX.sum(2, keepdim=True)
        return (g_depth if ctx.needs_input_grad[0] else None), None, None, g_T, None  # type: ignore[attr-defined]


def rigid_grid_applies(rays: Tensor, T: Tensor, K: Tensor) -> bool:
    """Whether :func:`rigid_grid` computes the warp with these rays, poses and intrinsics: float32
    CPU tensors of one batch size, the kernel built and chosen, and no gradient wanted for the rays
    or K (the kernel has none; the depth must be float32 too)."""
    return (all(t.dtype == torch.float32 for t in (rays, K, T)) and rays.shape[0] == K.shape[0] == T.shape[0]
            and not ((rays.requires_grad or K.requires_grad) and torch.is_grad_enabled()) and applies(rays))


def rigid_grid(depth: Tensor, rays: Tensor, T: Tensor, K: Tensor, min_depth: float = 1e-3) -> Tensor:
    """``grid_sample``'s grid (B,H,W,2) for warping a source by eq. (1)'s rigid flow of ``depth``
    (B,1,H,W) with ``rays = pixel_rays(K)``, ``T`` (B,4,4) and ``K`` (B,3,3): the grid that
    ``geometry.warp(src, geometry.rigid_flow(depth, K, T, min_depth, rays)[0])`` samples at, and its
    gradient with respect to depth and T, in one pass each (call :func:`rigid_grid_applies` first)."""
    if torch.is_grad_enabled() and (depth.requires_grad or T.requires_grad):
        out: Tensor = _RigidGrid.apply(depth, rays, K, T, min_depth)
        return out
    return _built().rigid_grid_forward(*_rigid_args(depth, rays, K, T), min_depth).permute(0, 2, 3, 1)
