"""Depth error metrics (Eigen et al. 2014 / Monodepth2 definitions).

All metrics are computed on 1-D arrays of *valid* pixels of one image; the protocol code
(:mod:`dcpi.eval.evaluate`) averages them over images.

Definitions (``g`` = GT depth, ``p`` = predicted depth, mean over the valid pixels):

=============  ==========================================================
``abs_rel``    mean(|g - p| / g)
``sq_rel``     mean((g - p)^2 / g)
``rmse``       sqrt(mean((g - p)^2))
``rmse_log``   sqrt(mean((ln g - ln p)^2))            (natural log, Monodepth2)
``a1/a2/a3``   mean(max(g/p, p/g) < 1.25^k), k = 1, 2, 3
``log10``      mean(|log10 g - log10 p|)               (textbook log10 error)
``rmse_log10`` sqrt(mean((log10 g - log10 p)^2))       (what Monodepth2's Make3D script
                                                         computes and what Monodepth2 /
                                                         Lite-Mono / DCPI tables print in
                                                         their Make3D "log10"/"RMSE log"
                                                         column)
=============  ==========================================================

Arithmetic is done in float64 (Monodepth2 computes in float32; differences are ~1e-7).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: Every key returned by :func:`compute_depth_metrics`, in report order.
METRIC_NAMES = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "a1",
    "a2",
    "a3",
    "log10",
    "rmse_log10",
)

#: Column labels used in the paper tables.
METRIC_LABELS = {
    "abs_rel": "Abs Rel",
    "sq_rel": "Sq Rel",
    "rmse": "RMSE",
    "rmse_log": "RMSE log",
    "a1": "δ<1.25",
    "a2": "δ<1.25²",
    "a3": "δ<1.25³",
    "log10": "log10",
    "rmse_log10": "RMSE log10",
}

#: Metrics where higher is better (the rest are errors).
HIGHER_IS_BETTER = frozenset({"a1", "a2", "a3"})


def to_numpy(x: Any, dtype: type[np.generic] | None = np.float64) -> np.ndarray:
    """numpy / torch / sequence -> numpy array (torch tensors are detached and moved to CPU)."""
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    return arr.astype(dtype, copy=False) if dtype is not None else arr


def compute_depth_metrics(gt: Any, pred: Any) -> dict[str, float]:
    """Metrics between GT and predicted depth of the valid pixels of one image.

    Args:
        gt: GT depths, any shape (flattened), numpy array or torch tensor, all > 0.
        pred: predicted depths, same number of elements, all > 0 (already scaled and clamped).

    Returns:
        dict keyed by :data:`METRIC_NAMES` with python floats.

    Raises:
        ValueError: empty input, mismatched sizes or non-positive depths.
    """
    g = to_numpy(gt).reshape(-1)
    p = to_numpy(pred).reshape(-1)
    if g.size != p.size:
        raise ValueError(f"gt and pred must have the same number of elements, got {g.size} and {p.size}")
    if g.size == 0:
        raise ValueError("compute_depth_metrics needs at least one valid pixel")
    if not (np.all(g > 0) and np.all(p > 0)):
        raise ValueError("compute_depth_metrics expects strictly positive depths (mask and clamp first)")

    thresh = np.maximum(g / p, p / g)
    diff = g - p
    dlog = np.log(g) - np.log(p)
    dlog10 = np.log10(g) - np.log10(p)
    return {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff**2 / g)),
        "rmse": float(math.sqrt(np.mean(diff**2))),
        "rmse_log": float(math.sqrt(np.mean(dlog**2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
        "log10": float(np.mean(np.abs(dlog10))),
        "rmse_log10": float(math.sqrt(np.mean(dlog10**2))),
    }
