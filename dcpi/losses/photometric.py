"""PCG stream losses (paper eq. 2, Monodepth2 style): SSIM + L1, min-reprojection, auto-mask,
edge-aware smoothness.

Hand-written rather than taken from kornia: eq. (2) needs Monodepth2's exact SSIM (3x3 mean
filter, reflection padding, C1 = 0.01^2, C2 = 0.03^2, output (1-SSIM)/2 clamped to [0,1]);
kornia's SSIM uses a Gaussian window and different padding.

:func:`photometric_error` is the one formulation of eq. (2), in torch operations differentiated by
autograd: the reference, the GPU path and the fallback. The target's statistics (its padding,
``mu_y``, ``sigma_y``) do not depend on the prediction, so the objective computes them once per step
(:func:`target_stats`) and shares them between every source frame and scale. On the CPU the
per-pair error runs by default as one fused C++ loop (:mod:`dcpi.losses._fused_cpu`, chosen by
``dcpi.settings.get().photometric_kernel``), which computes the same maths and is tested against
this formulation at a stated tolerance on values and gradients (``tests/test_fused_kernel.py``).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from dcpi.losses import _fused_cpu as _fused
from dcpi.losses.common import masked_mean

C1 = 0.01**2
C2 = 0.03**2


def box3(xp: Tensor) -> Tensor:
    """3x3 mean of a padded (..., H+2, W+2) tensor -> (..., H, W): ``avg_pool2d(xp, 3, 1)`` (the same
    nine-term sum in the same raster order, then / 9, so the same values), written as shifted slices,
    many times faster on the CPU, where ``avg_pool2d`` with few channels is slow."""
    H, W = xp.shape[-2] - 2, xp.shape[-1] - 2
    out = xp[..., :H, :W] + xp[..., :H, 1:W + 1]  # one new tensor, the other terms added in place
    for i in range(3):
        for j in range(3):
            if 3 * i + j >= 2:
                out.add_(xp[..., i:i + H, j:j + W])
    return out.div_(9.0)


def _pad(x: Tensor) -> Tensor:
    return F.pad(x, (1, 1, 1, 1), mode="reflect")


class TargetStats(NamedTuple):
    """The target image's SSIM statistics, shared by every prediction compared with it."""

    y: Tensor  # (B,C,H,W) the target
    yp: Tensor  # reflection-padded target (B,C,H+2,W+2)
    mu: Tensor  # its 3x3 mean
    mu2: Tensor  # mu ** 2
    sigma: Tensor  # its 3x3 variance


def target_stats(target: Tensor) -> TargetStats:
    """:class:`TargetStats` of ``target`` (differentiable where the target needs a gradient)."""
    y = target.contiguous()  # a frame of (B,F,3,H,W) is a strided view
    yp = _pad(y)
    mu = box3(yp)
    mu2 = mu**2
    return TargetStats(y, yp, mu, mu2, box3(yp * yp) - mu2)


def _ssim(x: Tensor, st: TargetStats) -> Tensor:
    """Monodepth2's SSIM dissimilarity ``(1 - SSIM) / 2`` per pixel and channel, clamped to [0, 1], of
    ``x`` against a target given by its statistics (eq. 2)."""
    xp = _pad(x)
    mu_x = box3(xp)
    sigma_x = box3(xp * xp) - mu_x**2
    sigma_xy = box3(xp * st.yp) - mu_x * st.mu
    n = (2 * mu_x * st.mu + C1) * (2 * sigma_xy + C2)
    d = (mu_x**2 + st.mu2 + C1) * (sigma_x + st.sigma + C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """(1 - SSIM(x, y)) / 2 per pixel, averaged over channels' statistics: (B,C,H,W)."""
    return _ssim(x, target_stats(y))


def photometric_error(pred: Tensor, target: Tensor, alpha: float = 0.85,
                      stats: TargetStats | None = None) -> Tensor:
    """Eq. (2) per pixel: ``alpha (1-SSIM)/2 + (1-alpha) |pred - target|_1`` -> (B,1,H,W), both
    terms averaged over the channels.

    ``stats``: the target's :func:`target_stats`, when the caller compares several predictions
    with one target (the objective: every source frame and scale); computed here otherwise. Where
    :func:`dcpi.losses._fused_cpu.applies` (float32 CPU tensors, a target without gradient, the
    kernel chosen and built) the fused kernel computes it."""
    st = target_stats(target) if stats is None else stats
    if not st.y.requires_grad and _fused.applies(pred):
        return _fused.photometric_error(pred, *st, alpha, C1, C2)
    l1 = (pred - st.y).abs().mean(1, keepdim=True)
    return alpha * _ssim(pred, st).mean(1, keepdim=True) + (1 - alpha) * l1


def min_reprojection_loss(
    reprojection: list[Tensor],
    identity: list[Tensor] | None = None,
    identity_bias: float = 1e-5,
    mean_over: str = "all",
    min_identity: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Monodepth2's per-pixel minimum over source frames, with auto-masking.

    Args:
        reprojection: per-source-frame errors of the warped sources, each (B,1,H,W).
        identity: per-source-frame errors of the *unwarped* sources (auto-masking), or None.
        identity_bias: added to the identity errors so that exact ties go to the reprojection
            (Monodepth2 adds random noise of 1e-5 instead; a constant keeps the loss
            deterministic and flip-invariant).
        min_identity: ``min_identity_error(identity, identity_bias)`` precomputed (the objective
            shares it between scales); replaces ``identity``.

    Returns (loss, min_error (B,1,H,W), automask (B,1,H,W) bool). ``automask`` is True where a
    reprojection beats every identity error. ``mean_over="valid"``: the loss is the mean of
    ``min_error`` over those pixels (0 if there are none). ``mean_over="all"`` (the default,
    Monodepth2's): the mean over every pixel of the minimum over reprojection *and* identity errors,
    so an auto-masked pixel still counts, with its identity error (which has no gradient).
    """
    if mean_over not in ("valid", "all"):
        raise ValueError(f"mean_over must be 'valid' or 'all', got {mean_over!r}")
    min_rep = _min_of(reprojection)
    if min_identity is None and identity is not None:
        min_identity = min_identity_error(identity, identity_bias)
    if min_identity is None:
        mask = torch.ones_like(min_rep, dtype=torch.bool)
        return min_rep.mean(), min_rep, mask
    mask = min_rep < min_identity
    if mean_over == "all":
        return torch.minimum(min_rep, min_identity).mean(), min_rep, mask
    return masked_mean(min_rep, mask), min_rep, mask


def min_identity_error(identity: list[Tensor], identity_bias: float = 1e-5) -> Tensor:
    """The auto-mask's per-pixel minimum of the identity errors plus ``identity_bias``."""
    return _min_of([e + identity_bias for e in identity])


def _min_of(errors: list[Tensor]) -> Tensor:
    """Per-pixel minimum of (B,1,H,W) maps: ``cat(errors, 1).min(1)``'s values, as elementwise
    ``where`` (a reduction over the channel dimension is slow on the CPU); the gradient goes to
    the first minimum, and a NaN propagates, as with ``min``."""
    out = errors[0]
    for e in errors[1:]:
        out = torch.where((e < out) | torch.isnan(e), e, out)
    return out


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """Edge-aware smoothness on the mean-normalised disparity (Monodepth2):
    ``|d_x d*| exp(-|d_x I|) + |d_y d*| exp(-|d_y I|)`` with ``d* = d / mean(d)``."""
    norm = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    gdx = (norm[..., :, :-1] - norm[..., :, 1:]).abs()
    gdy = (norm[..., :-1, :] - norm[..., 1:, :]).abs()
    gix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    giy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()
