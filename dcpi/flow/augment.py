"""Augmentation of a flow sample that keeps its ground truth exact.

A sample is a dict of tensors: ``img_t``, ``img_s`` (3,H,W) float in [0,1], ``flow_gt`` (2,H,W)
``F_{t->s}`` in pixels (``p_s = p_t + F(p_t)``), ``valid`` and ``dynamic`` (1,H,W) bool.

* **random crop** (the same window in every map): both frames move by the same offset, so every
  displacement is unchanged and the flow values are copied as they are;
* **horizontal flip**: under the pixel-centre convention (``dcpi.geometry``) a column ``u`` maps to
  ``W-1-u`` in both frames, so the flipped field at ``u`` is the field at ``W-1-u`` with ``u``
  negated: ``F'(u, v) = (-F_u(W-1-u, v), F_v(W-1-u, v))``; a **vertical flip** likewise negates v;
* **colour jitter** (brightness, contrast, saturation, hue; RAFT's ranges by default): photometric
  only, the flow and the masks are untouched. With probability ``asymmetric_prob`` each frame gets
  its own factors (RAFT's asymmetric jitter), otherwise both frames the same ones.

RAFT's random rescaling is not done: resampling a flow field is not exact at motion boundaries.
Randomness comes from torch's global generator (seeded per DataLoader worker by PyTorch).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from dcpi._checks import UNIT, check_field_types, check_ranges

__all__ = ["FlowAugmentation", "SPATIAL_KEYS", "crop", "random_crop", "hflip", "vflip", "color_jitter", "augment"]

#: the keys of a sample that are maps of the image plane
SPATIAL_KEYS = ("img_t", "img_s", "flow_gt", "valid", "dynamic")


@dataclass
class FlowAugmentation:
    """The augmentation of a training pair (defaults: RAFT's photometric ranges, flips at 0.5 / 0).

    Args:
        hflip_prob: probability of a horizontal flip.
        vflip_prob: probability of a vertical flip (RAFT: 0.1 on FlyingChairs / Things, 0 on KITTI).
        brightness, contrast, saturation: jitter factors drawn from ``[max(0, 1-x), 1+x]``.
        hue: hue shift drawn from ``[-hue, hue]`` (at most 0.5).
        asymmetric_prob: probability that the two frames get independent colour factors.
        enabled: False turns every augmentation off (the crop of the DataModule still applies).
    """

    hflip_prob: float = 0.5
    vflip_prob: float = 0.0
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    hue: float = 0.5 / math.pi
    asymmetric_prob: float = 0.2
    enabled: bool = True

    def __post_init__(self) -> None:
        check_field_types(self)
        check_ranges(self, {"hflip_prob": UNIT, "vflip_prob": UNIT, "brightness": (0.0, None, True, False),
                            "contrast": (0.0, None, True, False), "saturation": (0.0, None, True, False),
                            "hue": (0.0, 0.5, True, True), "asymmetric_prob": UNIT})


def _size(sample: dict) -> tuple[int, int]:
    h, w = sample["img_t"].shape[-2:]
    return int(h), int(w)


def crop(sample: dict, top: int, left: int, height: int, width: int) -> dict:
    """The window ``[top:top+height, left:left+width]`` of every map (flow values unchanged)."""
    out = dict(sample)
    for k in SPATIAL_KEYS:
        if k in out:
            out[k] = out[k][..., top:top + height, left:left + width]
    return out


def random_crop(sample: dict, size: Sequence[int]) -> dict:
    """A uniformly random window of ``size`` = (height, width)."""
    h, w = _size(sample)
    ch, cw = int(size[0]), int(size[1])
    if ch > h or cw > w:
        raise ValueError(f"crop {ch}x{cw} is larger than the sample {sample.get('name', '')!r} of {h}x{w}")
    top = int(torch.randint(0, h - ch + 1, ()).item())
    left = int(torch.randint(0, w - cw + 1, ()).item())
    return crop(sample, top, left, ch, cw)


def _flip(sample: dict, dim: int, channel: int) -> dict:
    out = dict(sample)
    for k in SPATIAL_KEYS:
        if k in out:
            out[k] = torch.flip(out[k], dims=[dim])
    flow = out["flow_gt"].clone()
    flow[channel] = -flow[channel]
    out["flow_gt"] = flow
    return out


def hflip(sample: dict) -> dict:
    """Mirror left-right: every map flipped along W, and u negated."""
    return _flip(sample, -1, 0)


def vflip(sample: dict) -> dict:
    """Mirror top-bottom: every map flipped along H, and v negated."""
    return _flip(sample, -2, 1)


def _jitter_params(aug: FlowAugmentation) -> tuple:
    from torchvision.transforms import ColorJitter

    def rng(x: float) -> list[float] | None:
        return [max(0.0, 1.0 - x), 1.0 + x] if x > 0 else None

    return ColorJitter.get_params(rng(aug.brightness), rng(aug.contrast), rng(aug.saturation),
                                  [-aug.hue, aug.hue] if aug.hue > 0 else None)


def _apply_jitter(img: Tensor, params: tuple) -> Tensor:
    from torchvision.transforms import functional as TF

    order, b, c, s, h = params
    ops = {0: (TF.adjust_brightness, b), 1: (TF.adjust_contrast, c), 2: (TF.adjust_saturation, s),
           3: (TF.adjust_hue, h)}
    for i in order.tolist():
        fn, factor = ops[i]
        if factor is not None:
            img = fn(img, factor)
    return img.clamp(0.0, 1.0)


def color_jitter(sample: dict, aug: FlowAugmentation) -> dict:
    """Photometric jitter of the two frames (the same factors, or independent ones with probability
    ``aug.asymmetric_prob``); the flow and the masks are left as they are."""
    out = dict(sample)
    p = _jitter_params(aug)
    out["img_t"] = _apply_jitter(sample["img_t"], p)
    if float(torch.rand(())) < aug.asymmetric_prob:
        p = _jitter_params(aug)
    out["img_s"] = _apply_jitter(sample["img_s"], p)
    return out


def augment(sample: dict, aug: FlowAugmentation | None, crop_size: Sequence[int] | None = None) -> dict:
    """Crop (when ``crop_size`` is given), flips, then colour jitter, as ``aug`` says."""
    if crop_size is not None:
        sample = random_crop(sample, crop_size)
    if aug is None or not aug.enabled:
        return sample
    if aug.hflip_prob > 0 and float(torch.rand(())) < aug.hflip_prob:
        sample = hflip(sample)
    if aug.vflip_prob > 0 and float(torch.rand(())) < aug.vflip_prob:
        sample = vflip(sample)
    if aug.brightness or aug.contrast or aug.saturation or aug.hue:
        sample = color_jitter(sample, aug)
    return sample
