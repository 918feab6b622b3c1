"""Optional pseudo-depth normal loss (SC-DepthV3), used by the official KITTI/DDAD recipes."""
from __future__ import annotations

import torch
from kornia.geometry.depth import depth_to_normals
from torch import Tensor

from dcpi.losses.common import masked_mean


def normal_loss(depth: Tensor, pseudo_depth: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """L1 between the surface normals of predicted and pseudo depth (kornia
    ``depth_to_normals``), over pixels where the pseudo depth is valid (> 0) and the normals are
    finite. Normals are scale-invariant, so the unknown scale of pseudo depth does not matter.
    Returns (loss, mask)."""
    n_pred = depth_to_normals(depth.float(), K.float())
    n_ref = depth_to_normals(pseudo_depth.float().clamp_min(1e-3), K.float())
    valid = (pseudo_depth > 0) & torch.isfinite(n_ref).all(1, keepdim=True) & torch.isfinite(n_pred).all(1, keepdim=True)
    err = (n_pred - torch.nan_to_num(n_ref)).abs().sum(1, keepdim=True)
    err = torch.nan_to_num(err)
    return masked_mean(err, valid), valid
