"""CPG stream and BSCA losses: CGDC (eq. 7), DPC (eq. 15), BSCA (eq. 16).

Each loss is a relative error averaged over valid pixels only, with the outlier masks of the
official implementation (a pixel is left out when its relative error reaches the threshold:
2 for L_c, 0.2 for L_d, 0.5 for L_b). The outlier masks are computed on detached values, so
they select pixels but carry no gradient. Every loss returns its mask.
"""
from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import Tensor

from dcpi.losses.common import masked_mean

_EPS = 1e-6
BscaError = Literal["per_pixel", "per_component"]


class MaskedLoss(NamedTuple):
    loss: Tensor
    mask: Tensor  # (B,1,H,W) bool: pixels that entered the mean
    error: Tensor  # (B,1,H,W) per-pixel relative error (before masking)


def _outlier(err: Tensor, valid: Tensor, threshold: float | None) -> Tensor:
    mask = valid & torch.isfinite(err)
    if threshold is not None:
        mask = mask & (err.detach() < threshold)
    return mask


def cgdc_loss(depth_geo: Tensor, depth_ctx: Tensor, valid: Tensor, outlier: float | None = 2.0) -> MaskedLoss:
    """Eq. (7): ``|D^G - D^C| / D^C`` over valid pixels (D^G from ``triangulate_depth``)."""
    err = (depth_geo - depth_ctx).abs() / depth_ctx.clamp_min(_EPS)
    mask = _outlier(err, valid, outlier)
    return MaskedLoss(masked_mean(err, mask), mask, err)


def dpc_loss(c_f: Tensor, c_d: Tensor, valid: Tensor, outlier: float | None = 0.2) -> MaskedLoss:
    """Eq. (15): ``|C^D - C^F| / |C^D|`` over valid pixels (terms from ``dpc_terms``).

    Pixels with ``|C^D| < 1e-6`` (a locally flat depth, or a pixel at the focus of expansion)
    have an undefined relative error and are left out.
    """
    denom = c_d.abs()
    ok = denom > _EPS
    err = (c_d - c_f).abs() / torch.where(ok, denom, torch.ones_like(denom))
    mask = _outlier(err, valid & ok, outlier)
    return MaskedLoss(masked_mean(err, mask), mask, err)


def bsca_loss(flow_rigid: Tensor, flow_opt: Tensor, valid: Tensor, outlier: float | None = 0.5,
              error: BscaError = "per_pixel") -> MaskedLoss:
    """Eq. (16), the relative error between the rigid flow F^R (eq. 1) and F^O over valid pixels.

    ``error="per_pixel"`` (ours): ``||F^R - F^O||_1 / ||F^O||_1`` per pixel, the outlier mask on
    that; pixels with ``||F^O||_1 < 1e-6`` (no motion: the relative error is undefined) are left
    out. ``error="per_component"`` (the release): ``|F^R_c - F^O_c| / |F^O_c + 1e-5|`` for each
    component c (u and v) on its own, each component masked by the outlier threshold on its own,
    the loss the mean over the kept components; a component with ``|F^O_c + 1e-5| < 1e-6`` is left
    out. Then ``mask`` marks the pixels with at least one kept component and ``error`` is the mean
    of the two components' errors (for the maps).

    Both flows keep their gradients (BSCA adjusts both streams; the caller routes them).
    """
    if error == "per_component":
        denom = (flow_opt + 1e-5).abs()
        ok = denom.detach() > _EPS
        err_c = (flow_rigid - flow_opt).abs() / torch.where(ok, denom, torch.ones_like(denom))
        mask_c = _outlier(err_c, valid & ok, outlier)
        return MaskedLoss(masked_mean(err_c, mask_c), mask_c.any(1, keepdim=True), err_c.mean(1, keepdim=True))
    if error != "per_pixel":
        raise ValueError(f"bsca_loss: error must be 'per_pixel' or 'per_component', got {error!r}")
    num = (flow_rigid - flow_opt).abs().sum(1, keepdim=True)
    denom = flow_opt.abs().sum(1, keepdim=True)
    ok = denom.detach() > _EPS
    err = num / torch.where(ok, denom, torch.ones_like(denom))
    mask = _outlier(err, valid & ok, outlier)
    return MaskedLoss(masked_mean(err, mask), mask, err)
