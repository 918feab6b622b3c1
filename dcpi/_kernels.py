"""Hand-written autograd kernels of :mod:`dcpi.geometry` (projection, ``grid_sample``'s grid)
and the clamp rule they share with the fused C++ kernels (:mod:`dcpi.losses._fused_cpu`).

Each computes the same floating-point operations per element, in the same order, as autograd's
backward of the plain formulation (issue #17: the same maths with less work), so losses and
gradients are unchanged bit for bit (``tests/test_speed_opts.py`` compares them with autograd's).
They live apart from ``geometry.py`` so that it stays the readable statement of the convention.
"""
from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import FunctionCtx, once_differentiable


def _project_ops(points: Tensor, K: Tensor, min_depth: float) -> tuple[Tensor, Tensor, Tensor]:
    B, _, H, W = points.shape
    x = (K @ points.reshape(B, 3, -1)).reshape(B, 3, H, W)
    z = x[:, 2:3]
    valid = z > min_depth
    z_safe = torch.where(valid, z, min_depth)
    return x[:, :2] / z_safe, valid, z_safe


class _Project(torch.autograd.Function):
    """:func:`project` for points that need a gradient and a constant ``K``, with a hand-written
    backward.

    Hand-written because autograd's backward of the slices ``x[:, :2]`` and ``x[:, 2:3]`` builds
    two zero-filled (B,3,H,W) tensors and adds them, and the division's backward recomputes
    ``x01 / z`` and negates a full tensor; this one computes the same floating-point operations
    per element (``g / z``; ``-g ((x01 / z) / z)`` summed over the two channels, the negation moved
    after the sum, where it is exact; ``where(valid, ., 0)``; ``K^T`` times it by the same ``bmm``
    call as autograd's), so the gradient is the same bit for bit (``tests/test_speed_opts.py``)."""

    @staticmethod
    def forward(ctx: FunctionCtx, points: Tensor, K: Tensor, min_depth: float) -> tuple[Tensor, Tensor]:
        pix, valid, z_safe = _project_ops(points, K, min_depth)
        ctx.mark_non_differentiable(valid)
        ctx.save_for_backward(K, pix, z_safe, valid)
        return pix, valid

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, g: Tensor, _g_valid: Tensor | None) -> tuple[Tensor, None, None]:
        K, pix, z_safe, valid = ctx.saved_tensors  # type: ignore[attr-defined]  # set by save_for_backward
        B, _, H, W = pix.shape
        gx = pix.new_empty((B, 3, H, W))
        torch.div(g, z_safe, out=gx[:, :2])
        q = torch.div(pix, z_safe).mul_(g).sum(1, keepdim=True)  # = -(dL/dz_safe)
        torch.where(valid, q.neg_(), q.new_zeros(()), out=gx[:, 2:3])
        return K.transpose(1, 2).bmm(gx.reshape(B, 3, -1)).reshape(B, 3, H, W), None, None


def _clamp_grad_is_inclusive() -> bool:
    """Whether this torch's ``clamp`` backward passes the gradient at the bounds themselves (older
    releases) or not (torch 2.14: ``(x > min) & (x < max)``); the hand-written backwards
    (:class:`_SampleGrid`, the photometric kernel's) follow it to stay equal to autograd's."""
    x = torch.tensor([0.0, 1.0], requires_grad=True)
    torch.clamp(x, 0, 1).sum().backward()
    assert x.grad is not None
    return bool(x.grad.all())


CLAMP_GRAD_INCLUSIVE = _clamp_grad_is_inclusive()


def _sample_grid(p: Tensor, keep: bool = False) -> tuple[Tensor, Tensor | None]:
    """``grid_sample``'s grid (B,H,W,2) for pixel positions ``p`` (B,2,H,W):
    ``nan_to_num(stack([clamp(2 u / (W-1) - 1, -2, 2), (same for v)], -1), nan=-2)``, the same
    operations on a (B,2,H,W) tensor, in place, returned as its (B,H,W,2) permuted view (no stack
    copy; ``grid_sample`` reads any strides and gives the same bits). With ``keep`` also the
    (B,2,H,W) mask where the clamp's backward passes the gradient."""
    B, _, H, W = p.shape
    q = torch.mul(p, 2.0)
    q[:, 0].div_(max(W - 1, 1))
    q[:, 1].div_(max(H - 1, 1))
    q.sub_(1.0)
    mask = None
    if keep:
        mask = (q >= -2.0).logical_and_(q <= 2.0) if CLAMP_GRAD_INCLUSIVE else (q > -2.0).logical_and_(q < 2.0)
    return q.clamp_(-2.0, 2.0).nan_to_num_(nan=-2.0).permute(0, 2, 3, 1), mask


class _SampleGrid(torch.autograd.Function):
    """:func:`_sample_grid` with a hand-written backward.

    Hand-written because autograd's backward of ``stack`` + ``nan_to_num`` + two ``select`` calls
    builds zero-filled tensors, an ``isfinite`` mask and their sum; per element the gradient is
    ``where(mask, g, 0) / (n - 1) * 2`` (``nan_to_num``'s ``g * isfinite`` is ``g`` itself wherever
    the clamp's mask passes it), the same operations in the same order, so the same bits."""

    @staticmethod
    def forward(ctx: FunctionCtx, p: Tensor) -> Tensor:
        grid, mask = _sample_grid(p, keep=True)
        assert mask is not None  # keep=True gives it
        ctx.save_for_backward(mask)
        return grid

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, g: Tensor) -> Tensor:
        (mask,) = ctx.saved_tensors  # type: ignore[attr-defined]  # set by save_for_backward
        gp = torch.where(mask, g.permute(0, 3, 1, 2), 0.0)
        H, W = gp.shape[-2:]
        gp[:, 0].div_(max(W - 1, 1)).mul_(2.0)
        gp[:, 1].div_(max(H - 1, 1)).mul_(2.0)
        return gp
