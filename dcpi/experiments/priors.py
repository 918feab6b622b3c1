"""How good a correspondence prior is for the CPG stream (issue #36, item 4), on the synthetic set's
exact GT: its end-point error, and the depth D^G that eq. (6) triangulates from it and the GT pose.

:func:`prior_quality` runs each prior on the validation batches of a depth set (the pair the CPG
stream uses: the target frame and the next one, ``F_{t->t+1}``) and scores, per prior:

* **EPE** (px), pooled over pixels: on static pixels (not dynamic, GT depth < 100 m, so the sky's
  150 m is left out) mean, median and Fl (KITTI's outliers, > 3 px and > 5 %); on dynamic pixels
  the mean; on both the mean;
* **D^G** (:func:`dcpi.geometry.triangulate_depth`, least squares, as the CGDC loss uses it) from
  the prior's flow and the GT pose, against the GT depth on static pixels where D^G is valid: per
  image the median Abs Rel, median-scaled (as a monocular depth is scored) and metric (the GT
  pose's scale), then the mean over images (the keys of :func:`dcpi.experiments.diagnostics.diagnose`'s
  ``dg_*_abs_rel_median``), and the valid fraction of the static pixels;
* **D^G by GT depth band** (metric): per band its share of the valid static pixels and the median
  and mean Abs Rel pooled over them.

``gt_flow`` (the batch's GT flow) is the control: its D^G is the GT depth up to rounding.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

import numpy as np
import torch
from torch import Tensor

from dcpi.experiments.bands import DEFAULT_BANDS, check_bands
from dcpi.experiments.diagnostics import masked_abs_rel
from dcpi.experiments.oracles import pair_indices
from dcpi.flow.metrics import endpoint_error, outliers, region_masks

__all__ = ["prior_quality", "quality_table", "bands_table"]

Prior = Callable[[Tensor, Tensor], Tensor]
GT_FLOW = "gt_flow"


def _median(a: np.ndarray) -> float:
    return float(np.median(a)) if a.size else float("nan")


def _mean(a: np.ndarray) -> float:
    return float(a.mean()) if a.size else float("nan")


@torch.no_grad()
def prior_quality(batches: Iterable[dict], priors: Mapping[str, Prior], bands: tuple = DEFAULT_BANDS,
                  max_batches: int | None = None) -> dict[str, dict]:
    """``{name: scores}`` for ``gt_flow`` and each of ``priors`` (``prior(img_t, img_s) -> F_{t->s}``
    (B,2,H,W) in pixels) on ``batches`` of the synthetic set (``frames``, ``frame_ids``, ``K``,
    ``flow_gt``, ``pose_gt``, ``depth_gt``, ``dynamic_mask``). Scores: ``epe_static_mean``,
    ``epe_static_median``, ``fl_static`` (%), ``epe_dynamic_mean``, ``epe_all_mean``,
    ``dg_abs_rel_median`` (median-scaled), ``dg_abs_rel_metric_median``, ``dg_valid_static``,
    ``pixels_static``, ``pixels_dynamic``, ``n_images``, ``per_image`` (the two D^G scores and the GT
    translation's norm of each image) and ``bands`` (one dict per band: ``lo``,
    ``hi``, ``share``, ``abs_rel_median``, ``abs_rel_mean``, ``pixels``)."""
    from dcpi.geometry import triangulate_depth

    if GT_FLOW in priors:
        raise ValueError(f"prior_quality: {GT_FLOW!r} is the control's name; give the prior another")
    check_bands(bands)
    names = [GT_FLOW, *priors]
    acc: dict[str, dict[str, list]] = {n: {} for n in names}

    def add(name: str, key: str, value) -> None:
        acc[name].setdefault(key, []).append(value)

    n_images, t_norms = 0, []
    for i, batch in enumerate(batches):
        if max_batches is not None and i >= max_batches:
            break
        missing = [k for k in ("frames", "frame_ids", "K", "flow_gt", "pose_gt", "depth_gt", "dynamic_mask") if k not in batch]
        if missing:
            raise ValueError(f"prior_quality: the batch lacks {missing} (the synthetic set's validation batches have them)")
        ti, si = pair_indices(batch)
        img_t, img_s, K, gt = batch["frames"][:, ti], batch["frames"][:, si], batch["K"], batch["depth_gt"]
        flow_gt, T = batch["flow_gt"].float(), batch["pose_gt"].float()
        regions = region_masks((gt > 0) & (gt < 100), batch["dynamic_mask"])
        static, dynamic = regions["static"], regions["dynamic"]
        n_images += img_t.shape[0]
        t_norms.extend(T[:, :3, 3].norm(dim=-1).tolist())
        for name in names:
            flow = flow_gt if name == GT_FLOW else priors[name](img_t, img_s).float()
            if flow.shape != flow_gt.shape:
                raise ValueError(f"prior_quality: prior {name!r} returned a flow of shape {tuple(flow.shape)}, "
                                 f"the GT flow is {tuple(flow_gt.shape)}")
            epe = endpoint_error(flow, flow_gt)
            add(name, "epe_static", epe[static].numpy())
            add(name, "epe_dynamic", epe[dynamic].numpy())
            add(name, "out_static", outliers(epe, flow_gt)[static].numpy())
            d, valid = triangulate_depth(flow, K.float(), T, method="lsq")
            m = valid & static
            acc[name].setdefault("dg_scaled", []).extend(masked_abs_rel(d, gt, m, median_scale=True, stat="median"))
            acc[name].setdefault("dg_metric", []).extend(masked_abs_rel(d, gt, m, median_scale=False, stat="median"))
            add(name, "valid", m.sum().item())
            add(name, "static", static.sum().item())
            rel = ((d - gt).abs() / gt.clamp_min(1e-6))
            for b in range(len(bands) - 1):
                mb = m & (gt >= bands[b]) & (gt < bands[b + 1])
                acc[name].setdefault(f"band{b}", []).append(rel[mb].numpy())
    if not n_images:
        raise ValueError("prior_quality: no batch")
    res = {}
    for name in names:
        a = acc[name]
        valid_total = sum(a["valid"])
        band_rows = []
        for b in range(len(bands) - 1):
            e = np.concatenate(a[f"band{b}"])
            n = int(e.size)
            band_rows.append({"lo": bands[b], "hi": bands[b + 1], "pixels": n,
                              "share": n / valid_total if valid_total else float("nan"),
                              "abs_rel_median": _median(e), "abs_rel_mean": _mean(e)})
        e_static, e_dynamic = np.concatenate(a["epe_static"]), np.concatenate(a["epe_dynamic"])
        res[name] = {
            "epe_static_mean": _mean(e_static), "epe_static_median": _median(e_static),
            "fl_static": _mean(np.concatenate(a["out_static"]).astype(np.float64)) * 100,
            "epe_dynamic_mean": _mean(e_dynamic), "epe_all_mean": _mean(np.concatenate([e_static, e_dynamic])),
            "dg_abs_rel_median": float(np.nanmean(a["dg_scaled"])) if np.isfinite(a["dg_scaled"]).any() else float("nan"),
            "dg_abs_rel_metric_median": (float(np.nanmean(a["dg_metric"])) if np.isfinite(a["dg_metric"]).any()
                                         else float("nan")),
            "dg_valid_static": valid_total / max(sum(a["static"]), 1),
            "pixels_static": int(e_static.size), "pixels_dynamic": int(e_dynamic.size),
            "n_images": n_images, "bands": band_rows,
            "per_image": {"dg_abs_rel_median": a["dg_scaled"], "dg_abs_rel_metric_median": a["dg_metric"],
                          "gt_pose_t_norm": t_norms}}
    return res


def _f(v: float, fmt: str = ".3f") -> str:
    return "-" if v is None or not np.isfinite(v) else format(v, fmt)


def quality_table(res: Mapping[str, dict]) -> str:
    """:func:`prior_quality`'s scores as a markdown table, one row per prior."""
    lines = ["| prior | static EPE mean | static EPE median | static Fl % | dynamic EPE mean | all EPE mean | "
             "D^G median Abs Rel (scaled) | D^G median Abs Rel (metric) | D^G valid (static) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in res.items():
        lines.append(f"| {name} | {_f(r['epe_static_mean'])} | {_f(r['epe_static_median'])} | {_f(r['fl_static'], '.1f')} | "
                     f"{_f(r['epe_dynamic_mean'])} | {_f(r['epe_all_mean'])} | {_f(r['dg_abs_rel_median'])} | "
                     f"{_f(r['dg_abs_rel_metric_median'])} | {_f(r['dg_valid_static'] * 100, '.0f')} % |")
    return "\n".join(lines)


def bands_table(res: Mapping[str, dict]) -> str:
    """D^G's metric Abs Rel by GT depth band, median / mean, a column per prior."""
    names = list(res)
    first = res[names[0]]["bands"]
    lines = ["| GT depth | share of valid static pixels | " + " | ".join(f"{n}: median / mean" for n in names) + " |",
             "|---|---|" + "---|" * len(names)]
    for b, row in enumerate(first):
        cells = [f"{_f(res[n]['bands'][b]['abs_rel_median'])} / {_f(res[n]['bands'][b]['abs_rel_mean'])}" for n in names]
        lines.append(f"| {row['lo']:g}-{row['hi']:g} m | {_f(row['share'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
