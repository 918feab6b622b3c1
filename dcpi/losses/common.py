"""Masked reductions shared by every loss: mean over valid pixels only, finite when empty."""
from __future__ import annotations

import torch
from torch import Tensor


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` over pixels where ``mask`` is True; exactly 0 (with a zero, finite
    gradient) when no pixel is valid. ``mask`` broadcasts against ``x``."""
    mask = mask.expand_as(x)
    x = torch.where(mask, x, 0.0)  # a scalar, not a zero-filled tensor: the same values
    return x.sum() / mask.sum().clamp_min(1).to(x.dtype)


def valid_fraction(mask: Tensor) -> Tensor:
    return mask.float().mean()
