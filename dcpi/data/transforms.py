"""Resizing, intrinsics, flip and colour jitter for the datasets (one implementation for all).

* Images are resized on uint8 with torch's antialiased bilinear filter
  (``F.interpolate(mode="bilinear", antialias=True)``, the same triangle filter as PIL's
  BILINEAR / torchvision's ``resize(antialias=True)``: its support widens with the shrink
  factor). It uses the half-pixel convention ``u' = (u + 0.5) s - 0.5`` of
  ``dcpi.geometry.scale_intrinsics`` and its uint8 channels-last path is several times faster
  than ``cv2.INTER_AREA`` at non-integer factors. Masks and sparse GT use
  ``cv2.INTER_NEAREST_EXACT`` (centre-aligned nearest neighbour; plain ``INTER_NEAREST`` is
  offset by half a pixel).
* Images are converted to float32 in [0, 1] once, after resizing.
* Colour jitter follows torchvision's ``ColorJitter`` (brightness, contrast, saturation factors,
  hue shift, random order); the hue step runs through OpenCV's float32 HSV conversion, which
  equals torchvision's ``adjust_hue`` to ~1e-6 and is ~20x faster.
* Augmentation parameters are drawn from torch's default RNG, which the training loader reseeds
  before each sample from (seed, epoch, sample index) (``dcpi/data/sampling.py``), so a
  sample's draw does not depend on the worker that loads it, and a resumed run repeats it.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.transforms.v2 import functional as TF

from dcpi.geometry import scale_intrinsics

__all__ = [
    "resize_image",
    "resize_nearest",
    "resize_flow",
    "images_to_tensor",
    "scale_K",
    "K_pyramid",
    "JitterParams",
    "sample_jitter",
    "apply_jitter",
    "adjust_hue",
    "AugParams",
    "sample_aug",
    "flip_pose",
    "JITTER_RANGES",
]

#: Monodepth2's colour jitter ranges: brightness, contrast, saturation factors and hue shift.
JITTER_RANGES = {"brightness": (0.8, 1.2), "contrast": (0.8, 1.2), "saturation": (0.8, 1.2), "hue": (-0.1, 0.1)}


def resize_image(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Antialiased resize of a uint8 (H,W,C) image to (height, width); no-op at the same size."""
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return img
    x = torch.from_numpy(np.ascontiguousarray(img))
    x = (x[..., None] if x.ndim == 2 else x).permute(2, 0, 1)[None]  # channels-last view, no copy
    y = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=True)
    out = y[0].permute(1, 2, 0).numpy()
    return out[..., 0] if img.ndim == 2 else out


def resize_nearest(arr: np.ndarray, height: int, width: int) -> np.ndarray:
    """Centre-aligned nearest-neighbour resize (depth maps with holes, masks, sparse data)."""
    h, w = arr.shape[:2]
    if (h, w) == (height, width):
        return arr
    src = arr.astype(np.uint8) if arr.dtype == bool else arr
    out = cv2.resize(src, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
    return out.astype(bool) if arr.dtype == bool else out


def resize_flow(flow: np.ndarray, height: int, width: int) -> np.ndarray:
    """(2,h,w) flow in pixels -> (2,height,width): nearest resampling, and the vectors scaled by
    the resize factors (``du' = du * W/w``, ``dv' = dv * H/h``, from ``u' = (u+0.5)s - 0.5``)."""
    _, h, w = flow.shape
    if (h, w) == (height, width):
        return flow
    out = np.stack([resize_nearest(np.ascontiguousarray(flow[c]), height, width) for c in range(2)])
    out[0] *= width / w
    out[1] *= height / h
    return out


def images_to_tensor(imgs: Sequence[np.ndarray], bgr: bool = False) -> Tensor:
    """List of equal-size uint8 (H,W,3) images -> (F,3,H,W) float32 in [0,1] (one conversion)."""
    arr = np.stack(imgs, 0)
    if bgr:
        arr = arr[..., ::-1]
    t = torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2)
    return t.float().div_(255.0).contiguous()


def scale_K(K: np.ndarray | Tensor, src_hw: Sequence[int], dst_hw: Sequence[int]) -> Tensor:
    """K of an image of size ``src_hw`` after resizing to ``dst_hw`` (pixel-centre convention)."""
    K = torch.as_tensor(np.asarray(K, dtype=np.float32)) if not isinstance(K, Tensor) else K.float()
    sy = dst_hw[0] / src_hw[0]
    sx = dst_hw[1] / src_hw[1]
    return scale_intrinsics(K, sx, sy)


def K_pyramid(K: Tensor, height: int, width: int, num_scales: int) -> Tensor:
    """(S,3,3): K at scale s, i.e. for an image of ``(height // 2**s, width // 2**s)``.

    ``K_pyramid(...)[0] == K``. Uses Monodepth2's integer sizes per scale with the pixel-centre
    scaling of :func:`dcpi.geometry.scale_intrinsics`.
    """
    Ks = [K]
    for s in range(1, num_scales):
        hs, ws = height // 2**s, width // 2**s
        Ks.append(scale_intrinsics(K, ws / width, hs / height))
    return torch.stack(Ks, 0)


@dataclass(frozen=True)
class JitterParams:
    """One colour-jitter draw: factors, hue shift and the order of the four operations
    (0 brightness, 1 contrast, 2 saturation, 3 hue), as torchvision's ``ColorJitter``."""

    brightness: float
    contrast: float
    saturation: float
    hue: float
    order: tuple[int, ...] = (0, 1, 2, 3)


def sample_jitter(generator: torch.Generator | None = None) -> JitterParams:
    """Draw jitter parameters uniformly in :data:`JITTER_RANGES` with a random order."""
    r = torch.rand(4, generator=generator).tolist()
    order = tuple(torch.randperm(4, generator=generator).tolist())
    vals = []
    for u, key in zip(r, ("brightness", "contrast", "saturation", "hue"), strict=True):
        lo, hi = JITTER_RANGES[key]
        vals.append(lo + (hi - lo) * u)
    return JitterParams(*vals, order=order)


def apply_jitter(frames: Tensor, p: JitterParams) -> Tensor:
    """Apply one parameter set to every frame of (F,3,H,W) (or (3,H,W)) float images in [0,1].

    Contrast uses each frame's own mean grey level, exactly as applying one fixed
    ``ColorJitter`` draw frame by frame would. Returns a new tensor.
    """
    out = frames
    for op in p.order:
        if op == 0:
            out = TF.adjust_brightness(out, p.brightness)
        elif op == 1:
            out = TF.adjust_contrast(out, p.contrast)
        elif op == 2:
            out = TF.adjust_saturation(out, p.saturation)
        else:
            out = adjust_hue(out, p.hue)
    return out.clamp_(0.0, 1.0) if out is not frames else out.clone()


def adjust_hue(images: Tensor, hue: float) -> Tensor:
    """torchvision's ``adjust_hue`` for float RGB in [0,1], (...,3,H,W): rotate the HSV hue by
    ``hue`` turns. Computed with OpenCV's float32 HSV conversion (same formulas)."""
    if hue == 0.0:
        return images.clone()
    shape = images.shape
    hwc = images.reshape(-1, 3, shape[-2], shape[-1]).permute(0, 2, 3, 1)
    arr = hwc.contiguous().numpy()
    if hwc.is_contiguous():  # channels-last input: .contiguous() was a view, do not write into it
        arr = arr.copy()
    shift = 360.0 * float(hue)
    for a in arr:
        hsv = cv2.cvtColor(a, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = np.mod(hsv[..., 0] + shift, 360.0)
        cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB, dst=a)
    return torch.from_numpy(arr).permute(0, 3, 1, 2).reshape(shape).contiguous()


@dataclass(frozen=True)
class AugParams:
    flip: bool
    jitter: JitterParams | None


def sample_aug(flip_p: float, jitter_p: float, generator: torch.Generator | None = None) -> AugParams:
    """Per-sample augmentation draw: flip with prob ``flip_p``, jitter with prob ``jitter_p``."""
    u = torch.rand(2, generator=generator).tolist()
    flip = u[0] < flip_p
    jitter = sample_jitter(generator) if u[1] < jitter_p else None
    return AugParams(flip, jitter)


_MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))


def flip_pose(T: Tensor) -> Tensor:
    """Relative pose of the horizontally flipped pair: the flipped images see the world mirrored
    in camera x (``X -> M X``, ``M = diag(-1,1,1)``), so ``T' = M T M``."""
    M = _MIRROR.to(T)
    return M @ T @ M
