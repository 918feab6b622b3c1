"""Optional pseudo-depth normal loss (SC-DepthV3), used by the official KITTI/DDAD recipes."""
from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from kornia.geometry.depth import depth_to_normals
from torch import Tensor

from dcpi.losses.common import masked_mean

NormalReduction = Literal["sum", "mean"]
PseudoResize = Literal["nearest", "bilinear"]


def resize_pseudo_depth(pseudo_depth: Tensor, size: tuple[int, int], mode: PseudoResize = "nearest") -> Tensor:
    """A pseudo depth (B,1,h,w) at ``size`` (H, W); unchanged when it already has that size.

    ``nearest``: centre-aligned nearest (``nearest-exact``, the data pipeline's rule). ``bilinear``
    (``align_corners=False``): the release's resize of its pseudo depth in the trainer; a pixel
    whose bilinear neighbours include an invalid one (``<= 0``) is set to 0 (invalid) instead of
    being blended with it (the release's LeReS maps are dense, so this does not arise there)."""
    if tuple(pseudo_depth.shape[-2:]) == tuple(size):
        return pseudo_depth
    if mode == "nearest":
        return F.interpolate(pseudo_depth, size=size, mode="nearest-exact")
    if mode != "bilinear":
        raise ValueError(f"resize_pseudo_depth: mode must be 'nearest' or 'bilinear', got {mode!r}")
    valid = (pseudo_depth > 0).to(pseudo_depth.dtype)
    out = F.interpolate(pseudo_depth * valid, size=size, mode="bilinear", align_corners=False)
    keep = F.interpolate(valid, size=size, mode="bilinear", align_corners=False) > 1 - 1e-6
    return torch.where(keep, out, torch.zeros_like(out))


def normal_loss(depth: Tensor, pseudo_depth: Tensor, K: Tensor, reduction: NormalReduction = "sum",
                resize: PseudoResize = "nearest") -> tuple[Tensor, Tensor]:
    """L1 between the surface normals of predicted and pseudo depth (kornia
    ``depth_to_normals``), over pixels where the pseudo depth is valid (> 0) and the normals are
    finite. Normals are scale-invariant, so the unknown scale of pseudo depth does not matter.

    ``reduction`` over the 3 normal channels: ``"sum"`` (ours: ``|n - n^|_1`` per pixel) or
    ``"mean"`` (the release's and SC-DepthV3's ``(n - n^).abs().mean()``: a third of ``sum``). A
    pseudo depth of another size than ``depth`` is resized first (:func:`resize_pseudo_depth`,
    ``resize``). Returns (loss, mask)."""
    H, W = depth.shape[-2:]
    pseudo_depth = resize_pseudo_depth(pseudo_depth.float(), (H, W), resize)
    n_pred = depth_to_normals(depth.float(), K.float())
    n_ref = depth_to_normals(pseudo_depth.clamp_min(1e-3), K.float())
    valid = (pseudo_depth > 0) & torch.isfinite(n_ref).all(1, keepdim=True) & torch.isfinite(n_pred).all(1, keepdim=True)
    diff = (n_pred - torch.nan_to_num(n_ref)).abs()
    if reduction == "sum":
        err = diff.sum(1, keepdim=True)
    elif reduction == "mean":
        err = diff.mean(1, keepdim=True)
    else:
        raise ValueError(f"normal_loss: reduction must be 'sum' or 'mean', got {reduction!r}")
    err = torch.nan_to_num(err)
    return masked_mean(err, valid), valid
