"""Statistics for comparing two models on the same test images."""
from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np


class Interval(NamedTuple):
    mean: float  # mean of the per-image differences (a - b)
    lo: float  # 95 % (default) percentile-bootstrap bounds
    hi: float
    n: int  # number of paired images

    @property
    def excludes_zero(self) -> bool:
        return self.lo > 0 or self.hi < 0


def paired_bootstrap(a: Sequence[float], b: Sequence[float], n_boot: int = 10_000, level: float = 0.95,
                     seed: int = 0) -> Interval:
    """Percentile-bootstrap interval of ``mean(a - b)`` over paired per-image scores.

    ``a[i]`` and ``b[i]`` are the same test image scored by two models; images are resampled
    with replacement, keeping the pairs. Non-finite pairs (an image without pixels of a region)
    are dropped; fewer than 2 pairs is an error.
    """
    xa, xb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if xa.shape != xb.shape or xa.ndim != 1:
        raise ValueError(f"paired_bootstrap: need two 1-D arrays of equal length, got {xa.shape} and {xb.shape}")
    d = xa - xb
    d = d[np.isfinite(d)]
    if d.size < 2:
        raise ValueError(f"paired_bootstrap: {d.size} finite pair(s); need at least 2")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(n_boot, d.size))
    means = d[idx].mean(1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return Interval(float(d.mean()), float(lo), float(hi), int(d.size))
