"""Where a trained DepthNet's error is: the test scenes' static-region scores by GT depth band.

Every test image is scored as the protocol scores it (:func:`dcpi.eval.evaluate.evaluate_sample`:
for the synthetic set GT in (1e-3, 80) m, sky left out, the per-image median ratio of the whole
valid image, the prediction clamped), and its static pixels are then split by GT depth. Per band:
its share of the static pixels, Abs Rel and δ1 over its pixels (pooled over the images, so a band
is weighted by its pixels, unlike the protocol's mean over images) and the mean of pred / GT
(below 1: too near). The last row pools every band; its Abs Rel is the pixel-weighted one, which
differs from the protocol's per-image mean.
"""
from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable

import numpy as np
import torch

from dcpi.eval.evaluate import evaluate_sample

DEFAULT_BANDS = (0.0, 5.0, 10.0, 20.0, 40.0, 60.0, 80.0)


def check_bands(bands: tuple | list) -> None:
    """Raise ``ValueError`` unless ``bands`` are at least two strictly increasing edges (m)."""
    if len(bands) < 2 or any(hi <= lo for lo, hi in itertools.pairwise(bands)):
        raise ValueError(f"bands must be at least two increasing edges, got {list(bands)}")


def band_stats(predict: Callable[[torch.Tensor], torch.Tensor], batches: Iterable[dict],
               bands: tuple = DEFAULT_BANDS, protocol: str = "synthetic") -> list[dict]:
    """``predict(images) -> depth (B,1,h,w)``; ``batches`` of the test sample contract (with
    ``dynamic_mask``). One dict per band (``lo``, ``hi``, ``share``, ``abs_rel``, ``a1``,
    ``pred_over_gt``, ``pixels``), then the pooled row (``lo`` = ``hi`` = None)."""
    err: dict[int, list] = {i: [] for i in range(len(bands) - 1)}
    ratio: dict[int, list] = {i: [] for i in range(len(bands) - 1)}
    for batch in batches:
        depth = predict(batch["image"])
        for j in range(depth.shape[0]):
            masks = {k: batch[k][j, 0] for k in ("eval_mask", "dynamic_mask") if k in batch}
            if "dynamic_mask" not in masks:
                raise ValueError("band_stats needs the test set's dynamic_mask (the static regions)")
            r = evaluate_sample(depth[j, 0], batch["depth_gt"][j, 0], protocol, kind="depth", keep_maps=True,
                                **masks)
            if r.skipped:
                continue
            gt, pred = r.maps["gt"], r.maps["pred_depth"]
            static = r.maps["valid"] & ~masks["dynamic_mask"].numpy().astype(bool)
            for i in range(len(bands) - 1):
                m = static & (gt >= bands[i]) & (gt < bands[i + 1])
                err[i].append(np.abs(pred[m] - gt[m]) / gt[m])
                ratio[i].append(pred[m] / gt[m])
    rows, pooled_e, pooled_r = [], [], []
    total = sum(sum(len(e) for e in err[i]) for i in err)
    for i in err:
        e, q = np.concatenate(err[i] or [np.zeros(0)]), np.concatenate(ratio[i] or [np.zeros(0)])
        pooled_e.append(e), pooled_r.append(q)
        rows.append(_row(bands[i], bands[i + 1], e, q, total))
    rows.append(_row(None, None, np.concatenate(pooled_e), np.concatenate(pooled_r), total))
    return rows


def _row(lo, hi, e: np.ndarray, q: np.ndarray, total: int) -> dict:
    n = int(e.size)
    nan = float("nan")
    return {"lo": lo, "hi": hi, "pixels": n, "share": n / total if total else nan,
            "abs_rel": float(e.mean()) if n else nan,
            "a1": float((np.maximum(q, 1 / np.maximum(q, 1e-12)) < 1.25).mean()) if n else nan,
            "pred_over_gt": float(q.mean()) if n else nan}


def table(rows: list[dict]) -> str:
    """:func:`band_stats` as a markdown table."""
    out = ["| GT depth | share of static pixels | Abs Rel | δ1 | mean pred / GT |", "|---|---|---|---|---|"]
    for r in rows:
        name = "all (pooled)" if r["lo"] is None else f"{r['lo']:g}-{r['hi']:g} m"
        out.append(f"| {name} | {r['share']:.3f} | {r['abs_rel']:.3f} | {r['a1']:.3f} | {r['pred_over_gt']:.3f} |")
    return "\n".join(out)
