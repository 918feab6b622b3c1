"""Reports: paper-ordered tables, metrics.json / metrics.csv / LaTeX row, qualitative grid."""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from .metrics import HIGHER_IS_BETTER, METRIC_LABELS

REGION_ORDER = ("all", "static", "dynamic")
REGION_LABELS = {"all": "full image", "static": "static", "dynamic": "dynamic"}


def _regions(results: dict[str, Any]) -> list[str]:
    regs = results.get("regions", {})
    return [r for r in REGION_ORDER if r in regs] + [r for r in regs if r not in REGION_ORDER]


def _metrics(results: dict[str, Any], metrics: Sequence[str] | None) -> list[str]:
    return list(metrics) if metrics is not None else list(results["metrics"])


def format_scaling(results: dict[str, Any]) -> str:
    """Monodepth2-style scaling line, e.g. ``Scaling ratios | med: 31.742 | std: 0.080``."""
    s = results.get("scaling", {})
    if s.get("mode") == "median":
        return " Scaling ratios | med: {:0.3f} | std: {:0.3f}".format(s["median"], s["std"])
    if s.get("mode") == "fixed":
        return " Fixed scale factor: {:g}".format(s["fixed_scale"])
    return " No scaling (metric depth)"


def format_table(
    results: dict[str, Any], metrics: Sequence[str] | None = None, fmt: str = "markdown", digits: int = 3
) -> str:
    """Table with one row per region, columns in the paper's order.

    Columns are ``results["metrics"]`` (the protocol's list: Abs Rel, Sq Rel, RMSE, RMSE log,
    δ1, δ2, δ3; Make3D: Abs Rel, Sq Rel, RMSE, log10) unless ``metrics`` is given.
    ``fmt`` is ``"markdown"`` or ``"plain"``.
    """
    if fmt not in ("markdown", "plain"):
        raise ValueError(f"fmt must be 'markdown' or 'plain', got {fmt!r}")
    names = _metrics(results, metrics)
    header = ["Region", "#img"] + [
        METRIC_LABELS[m] + (" ↑" if m in HIGHER_IS_BETTER else " ↓") for m in names
    ]
    rows = []
    for region in _regions(results):
        vals = results["regions"][region]
        rows.append([REGION_LABELS.get(region, region), str(results.get("num_images", {}).get(region, ""))]
                    + [f"{vals[m]:.{digits}f}" for m in names])
    widths = [max(len(header[i]), *(len(r[i]) for r in rows)) if rows else len(header[i]) for i in range(len(header))]
    markdown = fmt == "markdown"

    def line(cells: list[str]) -> str:
        padded = [c.rjust(w) for c, w in zip(cells, widths, strict=True)]
        return "| " + " | ".join(padded) + " |" if markdown else "  ".join(padded)

    if markdown:
        sep = "|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|"
        return "\n".join([line(header), sep] + [line(r) for r in rows])
    return "\n".join([line(header), "-" * len(line(header))] + [line(r) for r in rows])


def format_report(results: dict[str, Any], fmt: str = "markdown") -> str:
    """Protocol name, scaling line and table."""
    n = results.get("num_images", {}).get("all", "?")
    head = f"Protocol {results['protocol']} ({n} images, predictions as {results.get('pred_kind', '?')})"
    parts = [head, format_scaling(results), "", format_table(results, fmt=fmt)]
    ref = format_constant_reference(results)
    if ref:
        parts.append(ref)
    if results.get("num_skipped"):
        parts.append(f"({results['num_skipped']} images skipped: no valid GT pixel)")
    return "\n".join(parts)


def format_constant_reference(results: dict[str, Any], digits: int = 3) -> str:
    """One line with a constant depth's Abs Rel and δ1 on the same images, e.g. ``A constant depth
    (median-scaled; what a network that learned nothing scores): full image Abs Rel 0.770, δ1
    0.203; ...``; empty when the results have no such reference (no median scaling)."""
    const = results.get("reference", {}).get("constant", {})
    cells = [f"{REGION_LABELS.get(r, r)} Abs Rel {const[r]['abs_rel']:.{digits}f}, "
             f"{METRIC_LABELS['a1']} {const[r]['a1']:.{digits}f}" for r in _regions(results) if r in const]
    if not cells:
        return ""
    return "A constant depth (median-scaled; what a network that learned nothing scores): " + "; ".join(cells)


def latex_row(values: Sequence[float], digits: int = 3) -> str:
    """``0.097 & 0.666 & ... \\\\`` (Monodepth2's LaTeX-ready print, without the leading ``&``)."""
    return " & ".join(f"{v:.{digits}f}" for v in values) + r" \\"


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_reports(
    results: dict[str, Any],
    out_dir: str,
    vis_samples: Sequence[dict[str, Any]] | None = None,
    prefix: str = "metrics",
) -> dict[str, str]:
    """Write ``metrics.json``, ``metrics.csv``, ``metrics_latex.txt`` and ``metrics.md`` (and
    ``qualitative.png`` when ``vis_samples`` is given) into ``out_dir``; returns the paths.

    * json: the whole results dict (non-finite numbers as ``null``).
    * csv: header ``region,num_images,<metrics>``, one row per region, reported metrics only.
    * latex: one line per region, ``v1 & v2 & ... \\\\ % region``, 3 decimals, reported metrics
      in column order (the first line is the full image).
    """
    os.makedirs(out_dir, exist_ok=True)
    names = list(results["metrics"])
    paths = {
        "json": os.path.join(out_dir, f"{prefix}.json"),
        "csv": os.path.join(out_dir, f"{prefix}.csv"),
        "latex": os.path.join(out_dir, f"{prefix}_latex.txt"),
        "markdown": os.path.join(out_dir, f"{prefix}.md"),
    }
    with open(paths["json"], "w") as f:
        json.dump(_json_safe(results), f, indent=2, allow_nan=False)
    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["region", "num_images"] + names)
        for region in _regions(results):
            vals = results["regions"][region]
            w.writerow([region, results.get("num_images", {}).get(region, "")] + [f"{vals[m]:.6f}" for m in names])
    with open(paths["latex"], "w") as f:
        for region in _regions(results):
            vals = results["regions"][region]
            f.write(latex_row([vals[m] for m in names]) + f" % {region}\n")
    with open(paths["markdown"], "w") as f:
        f.write(format_report(results) + "\n")
    if vis_samples:
        paths["qualitative"] = os.path.join(out_dir, "qualitative.png")
        save_qualitative_grid(vis_samples, paths["qualitative"], max_depth=results.get("protocol_config", {}).get("max_depth"))
    return paths


# --------------------------------------------------------------------------------------------
# Qualitative grid
# --------------------------------------------------------------------------------------------
def colorize(values: np.ndarray, valid: np.ndarray | None, vmin: float, vmax: float) -> np.ndarray:
    """Map ``values`` to magma (BGR uint8); pixels outside ``valid`` are black."""
    v = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=vmin, posinf=vmax, neginf=vmin)
    span = max(vmax - vmin, 1e-12)
    u8 = (np.clip((v - vmin) / span, 0.0, 1.0) * 255.0).astype(np.uint8)
    out = cv2.applyColorMap(u8, cv2.COLORMAP_MAGMA)
    if valid is not None:
        out[~valid] = 0
    return out


def _dilate_sparse(values: np.ndarray, valid: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Grow sparse GT points so they survive downscaling (max filter on ``values``)."""
    if valid.mean() > 0.3:
        return values, valid
    k = max(3, 2 * int(math.ceil(scale)) + 1)
    kernel = np.ones((k, k), np.uint8)
    vals = np.where(valid, values, 0.0).astype(np.float32)
    return cv2.dilate(vals, kernel), cv2.dilate(valid.astype(np.uint8), kernel).astype(bool)


def _label(panel: np.ndarray, text: str) -> None:
    cv2.putText(panel, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)


def save_qualitative_grid(
    samples: Sequence[dict[str, Any]],
    path: str,
    max_depth: float | None = None,
    panel_width: int = 640,
    max_abs_rel: float = 0.5,
) -> str:
    """Save a PNG grid, one row per sample: image | predicted depth | GT | error map.

    Each sample dict has ``pred_depth`` (H,W) scaled prediction at GT resolution, ``gt`` (H,W)
    with 0 = invalid, ``valid`` (H,W) bool and optionally ``image`` (3,h,w) in [0,1] (RGB).
    Depths are shown as inverse depth with the magma colormap (bright = near), normalised per
    row from the prediction's min to its 95th percentile (Monodepth2's visualisation) and the
    GT (every pixel with GT > 0, also outside the crop) uses the same normalisation. The error
    map is abs rel |pred-gt|/gt on the scored pixels only, in
    [0, ``max_abs_rel``]. Sparse GT and error maps are dilated for visibility.
    """
    rows: list[np.ndarray] = []
    for s in samples:
        pred = np.asarray(s["pred_depth"], dtype=np.float64)
        gt = np.asarray(s["gt"], dtype=np.float64)
        valid = np.asarray(s["valid"], dtype=bool)
        hg, wg = gt.shape
        img = s.get("image")
        if img is not None:
            ih, iw = img.shape[1:]
            width = min(panel_width, iw)
            height = max(1, int(round(width * ih / iw)))
        else:
            width = min(panel_width, wg)
            height = max(1, int(round(width * hg / wg)))
        inv_pred = 1.0 / np.maximum(pred, 1e-6)
        vmin, vmax = float(inv_pred.min()), float(np.percentile(inv_pred, 95))
        if max_depth:
            vmin = min(vmin, 1.0 / max_depth)
        has_gt = np.isfinite(gt) & (gt > 0)  # GT panel shows every GT point, error map only scored ones
        inv_gt = np.where(has_gt, 1.0 / np.where(has_gt, gt, 1.0), 0.0)
        err = np.where(valid, np.abs(pred - gt) / np.maximum(gt, 1e-6), 0.0)
        scale = hg / height
        inv_gt_d, gt_valid = _dilate_sparse(inv_gt, has_gt, scale)
        err_d, err_valid = _dilate_sparse(err, valid, scale)

        def fit(a: np.ndarray, interp: int, width: int = width, height: int = height) -> np.ndarray:
            return cv2.resize(a, (width, height), interpolation=interp)

        if img is not None:
            rgb = np.clip(np.transpose(img if img.shape[0] == 3 else np.repeat(img, 3, 0), (1, 2, 0)), 0, 1)
            p_img = fit((rgb[..., ::-1] * 255).astype(np.uint8), cv2.INTER_AREA)
        else:
            p_img = np.zeros((height, width, 3), np.uint8)
        p_pred = fit(colorize(inv_pred, None, vmin, vmax), cv2.INTER_AREA)
        p_gt = fit(colorize(inv_gt_d, gt_valid, vmin, vmax), cv2.INTER_NEAREST)
        p_err = fit(colorize(err_d, err_valid, 0.0, max_abs_rel), cv2.INTER_NEAREST)
        if not rows:
            titles = ("image", "pred depth", "GT", f"abs rel 0-{max_abs_rel:g}")
            for p, t in zip((p_img, p_pred, p_gt, p_err), titles, strict=True):
                _label(p, t)
        rows.append(np.concatenate([p_img, p_pred, p_gt, p_err], axis=1))
    if not rows:
        raise ValueError("save_qualitative_grid: no samples")
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    grid = np.concatenate(rows, axis=0)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, grid):
        raise OSError(f"could not write {path}")
    return path
