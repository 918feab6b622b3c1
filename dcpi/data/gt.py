"""Ground-truth helpers shared by the datasets and the evaluation: rasterising point-list GT
(nuScenes, Waymo) into depth maps, and the protocol-free checks of a GT map. (They live in the
data layer because the datasets use them; the evaluation imports them from here.)"""

from __future__ import annotations

from typing import Any

import numpy as np


def to_numpy(x: Any, dtype=np.float64) -> np.ndarray:
    """numpy / torch / sequence -> numpy array (torch tensors are detached and moved to CPU)."""
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    return arr.astype(dtype, copy=False) if dtype is not None else arr


def points_to_depth_map(points: Any, height: int, width: int) -> np.ndarray:
    """Rasterise projected LiDAR points into a (height, width) float32 depth map, 0 = no point.

    Args:
        points: (N, 3) array/tensor of ``(x, y, depth)``; ``x`` = column, ``y`` = row, in pixels
            with pixel centres at integer coordinates (the ``dcpi.geometry`` convention).
        height, width: output size.

    Pixel coordinates are rounded half-up (``floor(x + 0.5)``). Points outside the image,
    with non-finite coordinates or with depth <= 0 / non-finite are dropped. Several points
    in one pixel keep the nearest (smallest) depth.

    Note: DCPI's official script instead truncates (``astype(int)``) and scores every point,
    duplicates included; see the report in docs/fidelity.md.
    """
    pts = to_numpy(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3) as (x, y, depth), got {tuple(pts.shape)}")
    height, width = int(height), int(width)
    out = np.full((height, width), np.inf, dtype=np.float64)
    if pts.shape[0]:
        x, y, d = pts[:, 0], pts[:, 1], pts[:, 2]
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(d) & (d > 0)
        xi = np.floor(x[ok] + 0.5).astype(np.int64)
        yi = np.floor(y[ok] + 0.5).astype(np.int64)
        d = d[ok]
        inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
        np.minimum.at(out, (yi[inside], xi[inside]), d[inside])
    out[np.isinf(out)] = 0.0
    return out.astype(np.float32)


def is_point_list(arr: np.ndarray, gt_resolution=None) -> bool:
    """Heuristic: an (N, 3) array is a point list unless it matches ``gt_resolution`` as a map."""
    if arr.ndim != 2 or arr.shape[1] != 3:
        return False
    return gt_resolution is None or tuple(arr.shape) != tuple(gt_resolution)


#: A GT map whose median valid depth exceeds this many metres is not in metres: a KITTI
#: ``proj_depth`` PNG read without the division by 256, or a map in millimetres.
MAX_PLAUSIBLE_MEDIAN_DEPTH = 1000.0


def nonfinite_fraction(depth: Any) -> float:
    """Fraction of NaN / +-inf entries of a depth map (0.0 for an empty or integer map)."""
    d = np.asarray(depth)
    if d.size == 0 or not np.issubdtype(d.dtype, np.floating):
        return 0.0
    return float(np.count_nonzero(~np.isfinite(d))) / d.size


def gt_problem(depth: Any) -> str | None:
    """Why a depth map cannot serve as test GT (None if it can).

    Protocol-free checks: at least one finite depth > 0, and a median of the valid depths that
    is plausible in metres (<= :data:`MAX_PLAUSIBLE_MEDIAN_DEPTH`).
    """
    d = np.asarray(depth)
    if not np.issubdtype(d.dtype, np.number):
        return f"depth values of dtype {d.dtype}, expected numbers"
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    n = int(np.count_nonzero(valid))
    if n == 0:
        return f"no valid depth: all {d.size} values are 0, negative, NaN or inf"
    med = float(np.median(d[valid]))
    if med > MAX_PLAUSIBLE_MEDIAN_DEPTH:
        return (f"implausible depths for metres: median {med:.6g}, max {float(d[valid].max()):.6g} (a map in "
                "millimetres, or a KITTI depth PNG (depth x 256) read without dividing by 256?)")
    return None
