"""The fused CPU kernels of the PCG stream (``csrc/photometric.cpp``, issue #17).

* The per-pair photometric error: eq. (2)'s SSIM + L1 error and its gradient with the same float32
  operations, in the same order, as the torch formulation in :mod:`dcpi.losses.photometric`, in one
  pass for the forward and three for the backward instead of some ninety memory-bound torch passes.
* The rigid warp's grid (:func:`rigid_grid`): eq. (1) and ``grid_sample``'s sampling grid, as
  ``geometry.rigid_flow`` + ``geometry.warp`` compute them, and their gradient, in one pass each.

Both give the same bits as the torch code they replace (``tests/test_fused_kernel.py``).

It is built on first use with ``torch.utils.cpp_extension`` (a C++ compiler and ``ninja`` are
needed; about a minute, then cached under ``TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``).
Which implementation runs is :func:`set_kernel`'s choice, or the ``DCPI_PHOTOMETRIC_KERNEL``
environment variable's (``auto``, ``cpp``, ``torch``):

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

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from dcpi._kernels import CLAMP_GRAD_INCLUSIVE

SOURCE = Path(__file__).resolve().parent / "csrc" / "photometric.cpp"
#: -ffp-contract=off: no fused multiply-add, which rounds differently from torch's separate ops
CFLAGS = ["-O3", "-ffp-contract=off", "-march=native"]
KERNELS = ("auto", "cpp", "torch")

_kernel = os.environ.get("DCPI_PHOTOMETRIC_KERNEL", "auto")
_ext = None  # the built module; False once a build has failed
_error: str | None = None
_warned = False  # the fallback warning is given once per process


def _check(name: str) -> str:
    if name not in KERNELS:
        raise ValueError(f"photometric kernel must be one of {list(KERNELS)}, got {name!r} "
                         "(set_kernel or DCPI_PHOTOMETRIC_KERNEL)")
    return name


def set_kernel(name: str) -> None:
    """Choose the per-pair photometric kernel: ``auto``, ``cpp`` or ``torch`` (module docstring).
    ``cpp`` builds the extension now and raises if it cannot."""
    global _kernel
    if _check(name) == "cpp":
        _load(strict=True)
    _kernel = name


def get_kernel() -> str:
    return _check(_kernel)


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


def _load(strict: bool = False):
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
    return _ext


def available() -> bool:
    """Whether the fused kernel is built (building it now if needed); never raises."""
    try:
        return _load() is not None
    except RuntimeError:
        return False


def applies(x: Tensor) -> bool:
    """Whether the fused kernel computes the error of ``x`` under the current choice."""
    k = get_kernel()
    if k == "torch" or x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    return _load(strict=(k == "cpp")) is not None


def _c(t: Tensor) -> Tensor:
    return t if t.is_contiguous() else t.contiguous()


class _FusedPhotometricError(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y, yp, mu_y, mu2, sigma_y, alpha, c1, c2):
        args = tuple(_c(t) for t in (x, y, yp, mu_y, mu2, sigma_y))
        ctx.save_for_backward(*args)
        ctx.consts = (alpha, c1, c2)
        return _ext.forward(*args, alpha, c1, c2)

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        gx = _ext.backward(_c(g), *ctx.saved_tensors, *ctx.consts, CLAMP_GRAD_INCLUSIVE)
        return gx, None, None, None, None, None, None, None, None


def photometric_error(x: Tensor, y: Tensor, yp: Tensor, mu_y: Tensor, mu2: Tensor, sigma_y: Tensor,
                      alpha: float, c1: float, c2: float) -> Tensor:
    """(B,1,H,W) error of ``x`` against the target given by its statistics (call :func:`applies`
    first); differentiable with respect to ``x``. ``c1``, ``c2`` are SSIM's constants, passed by
    :mod:`dcpi.losses.photometric`, which owns them (it imports this module, not the reverse)."""
    if x.requires_grad and torch.is_grad_enabled():
        return _FusedPhotometricError.apply(x, y, yp, mu_y, mu2, sigma_y, alpha, c1, c2)
    return _ext.forward(*(_c(t) for t in (x, y, yp, mu_y, mu2, sigma_y)), alpha, c1, c2)


class _RigidGrid(torch.autograd.Function):
    """``grid_sample``'s grid of eq. (1)'s rigid warp (``csrc/photometric.cpp``, ``rigid_grid_*``).

    The poses come as separate inputs (stacked along the batch inside), so that each gets its
    gradient from this node directly, as from autograd's own graph of ``rigid_flow``: the order in
    which a pose's gradients from the scales and the CPG losses are summed stays the same, and with it
    the bits (``tests/test_fused_kernel.py``)."""

    @staticmethod
    def forward(ctx, depth, rays, K, min_depth, *Ts):
        args = _rigid_args(depth, rays, K, Ts)
        ctx.save_for_backward(*args)
        ctx.min_depth, ctx.sizes = min_depth, [x.shape[0] for x in Ts]
        return _ext.rigid_grid_forward(*args, min_depth).permute(0, 2, 3, 1)

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        gX, P, g_depth = _ext.rigid_grid_backward(_c(g), *ctx.saved_tensors, ctx.min_depth, CLAMP_GRAD_INCLUSIVE)
        g_Ts = [None] * len(ctx.sizes)
        if any(ctx.needs_input_grad[4:]):
            # autograd's reductions over the pixels, on the same tensors: bmm for R, sum for t
            g_T = gX.new_zeros((gX.shape[0], 4, 4))
            g_T[:, :3, :3] = gX.bmm(P.transpose(1, 2))
            g_T[:, :3, 3:] = gX.sum(2, keepdim=True)
            g_Ts = [gt if need else None for gt, need in zip(g_T.split(ctx.sizes), ctx.needs_input_grad[4:], strict=True)]
        return (g_depth if ctx.needs_input_grad[0] else None), None, None, None, *g_Ts


def _poses(T: Tensor | list[Tensor] | tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    return (T,) if isinstance(T, Tensor) else tuple(T)


def _rigid_args(depth: Tensor, rays: Tensor, K: Tensor, Ts: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    """The kernel's (depth, rays, R, t, K), contiguous, with the poses stacked along the batch."""
    T = Ts[0] if len(Ts) == 1 else torch.cat(Ts)
    return _c(depth), _c(rays), T[:, :3, :3].contiguous(), T[:, :3, 3].contiguous(), _c(K)


def rigid_grid_applies(rays: Tensor, T: Tensor | list[Tensor], K: Tensor) -> bool:
    """Whether :func:`rigid_grid` computes the warp with these rays, poses and intrinsics: float32
    CPU tensors of one batch size, the kernel built and chosen, and no gradient wanted for the rays
    or K (the kernel has none; the depth must be float32 too)."""
    Ts = _poses(T)
    ts = (rays, K, *Ts)
    return (all(t.dtype == torch.float32 for t in ts) and rays.shape[0] == K.shape[0] == sum(x.shape[0] for x in Ts)
            and not ((rays.requires_grad or K.requires_grad) and torch.is_grad_enabled()) and applies(rays))


def rigid_grid(depth: Tensor, rays: Tensor, T: Tensor | list[Tensor], K: Tensor, min_depth: float = 1e-3) -> Tensor:
    """``grid_sample``'s grid (B,H,W,2) for warping a source by eq. (1)'s rigid flow of ``depth``
    (B,1,H,W) with ``rays = pixel_rays(K)``, ``T`` (B,4,4) and ``K`` (B,3,3): the grid that
    ``geometry.warp(src, geometry.rigid_flow(depth, K, T, min_depth, rays)[0])`` samples at, and its
    gradient with respect to depth and T, with the same bits, in one pass each (call
    :func:`rigid_grid_applies` first). ``T`` may be a list of poses whose batches stack to B (the
    objective's sources): each then gets its own gradient, as ``rigid_flow`` of ``torch.cat(T)`` would
    not give it (the cat's single contribution sums the gradients in another order)."""
    Ts = _poses(T)
    if torch.is_grad_enabled() and (depth.requires_grad or any(x.requires_grad for x in Ts)):
        return _RigidGrid.apply(depth, rays, K, min_depth, *Ts)
    return _ext.rigid_grid_forward(*_rigid_args(depth, rays, K, Ts), min_depth).permute(0, 2, 3, 1)
