"""PCG stream losses (paper eq. 2, Monodepth2 style): SSIM + L1, min-reprojection, auto-mask,
edge-aware smoothness.

Hand-written rather than taken from kornia: eq. (2) needs Monodepth2's exact SSIM (3x3 mean
filter, reflection padding, C1 = 0.01^2, C2 = 0.03^2, output (1-SSIM)/2 clamped to [0,1]);
kornia's SSIM uses a Gaussian window and different padding.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from dcpi.losses.common import masked_mean

C1 = 0.01**2
C2 = 0.03**2


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """(1 - SSIM(x, y)) / 2 per pixel, averaged over channels' statistics: (B,C,H,W)."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    n = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    d = (mu_x**2 + mu_y**2 + C1) * (sigma_x + sigma_y + C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error(pred: Tensor, target: Tensor, alpha: float = 0.85) -> Tensor:
    """Eq. (2) per pixel: ``alpha (1-SSIM)/2 + (1-alpha) |pred - target|_1`` -> (B,1,H,W)."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    ssim = ssim_dissimilarity(pred, target).mean(1, keepdim=True)
    return alpha * ssim + (1 - alpha) * l1


def min_reprojection_loss(
    reprojection: list[Tensor],
    identity: list[Tensor] | None = None,
    identity_bias: float = 1e-5,
    mean_over: str = "valid",
) -> tuple[Tensor, Tensor, Tensor]:
    """Monodepth2's per-pixel minimum over source frames, with auto-masking.

    Args:
        reprojection: per-source-frame errors of the warped sources, each (B,1,H,W).
        identity: per-source-frame errors of the *unwarped* sources (auto-masking), or None.
        identity_bias: added to the identity errors so that exact ties go to the reprojection
            (Monodepth2 adds random noise of 1e-5 instead; a constant keeps the loss
            deterministic and flip-invariant).

    Returns (loss, min_error (B,1,H,W), automask (B,1,H,W) bool). ``automask`` is True where a
    reprojection beats every identity error. ``mean_over="valid"``: the loss is the mean of
    ``min_error`` over those pixels (0 if there are none). ``mean_over="all"`` (Monodepth2 and the
    release): the mean over every pixel of the minimum over reprojection *and* identity errors,
    so an auto-masked pixel still counts, with its identity error (which has no gradient).
    """
    rep = torch.cat(reprojection, 1)
    min_rep, _ = rep.min(1, keepdim=True)
    if identity is None:
        mask = torch.ones_like(min_rep, dtype=torch.bool)
    else:
        idt = torch.cat(identity, 1) + identity_bias
        min_idt, _ = idt.min(1, keepdim=True)
        mask = min_rep < min_idt
        if mean_over == "all":
            return torch.minimum(min_rep, min_idt).mean(), min_rep, mask
    if mean_over not in ("valid", "all"):
        raise ValueError(f"mean_over must be 'valid' or 'all', got {mean_over!r}")
    return masked_mean(min_rep, mask), min_rep, mask


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """Edge-aware smoothness on the mean-normalised disparity (Monodepth2):
    ``|d_x d*| exp(-|d_x I|) + |d_y d*| exp(-|d_y I|)`` with ``d* = d / mean(d)``."""
    norm = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    gdx = (norm[..., :, :-1] - norm[..., :, 1:]).abs()
    gdy = (norm[..., :-1, :] - norm[..., 1:, :]).abs()
    gix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    giy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()
