"""Crop boxes of the test protocols (Garg for KITTI, the 2:1 centre crop of Make3D), used by the
datasets (Make3D crops its input images) and by ``dcpi.eval.protocols``, which re-exports them."""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

# Garg et al. (ECCV 2016) crop as fractions of the GT size (Monodepth2 evaluate_depth.py).
GARG_CROP_FRACTIONS = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


def garg_crop_box(height: int, width: int) -> tuple[int, int, int, int]:
    """Garg crop ``(top, bottom, left, right)`` for slicing ``[top:bottom, left:right]``.

    Same arithmetic as Monodepth2 (fractions times size, truncated with ``astype(int32)``):
    375 x 1242 gives ``(153, 371, 44, 1197)``.
    """
    f = GARG_CROP_FRACTIONS
    box = np.array([f[0] * height, f[1] * height, f[2] * width, f[3] * width]).astype(np.int32)
    return tuple(int(v) for v in box)  # type: ignore[return-value]


def make3d_crop_box(
    height: int, width: int, image_hw: Sequence[int] | None = None
) -> tuple[int, int, int, int]:
    """Centre crop to a 2:1 (W:H) frame, as ``(top, bottom, left, right)``.

    The GT grid (``height x width``) is assumed to span a physical image of ``image_hw``
    (``None``: the GT grid itself, i.e. square pixels). For a frame taller than 2:1 a centred
    band of ``round(height * (W_img / 2) / H_img)`` rows is kept (all columns); for a wider frame
    a band of columns. This reproduces the Monodepth2 (issue #392) / DCPI Make3D crop: the image
    1704 x 2272 -> rows 710:1562, the raw 55 x 305 laser grid -> rows 17:38.
    """
    img_h, img_w = (height, width) if image_hw is None else (float(image_hw[0]), float(image_hw[1]))
    if img_w / img_h <= 2.0:
        n = int(math.floor(height * (img_w / 2.0) / img_h + 0.5))
        n = max(1, min(height, n))
        top = (height - n) // 2
        return top, top + n, 0, width
    n = int(math.floor(width * (2.0 * img_h) / img_w + 0.5))
    n = max(1, min(width, n))
    left = (width - n) // 2
    return 0, height, left, left + n
