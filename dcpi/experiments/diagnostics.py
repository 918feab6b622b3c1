"""Scores and diagnoses of a trained DCPIDepth on the synthetic set's exact GT.

* :func:`evaluate`: the test scenes (median scaling; full image, static and dynamic regions),
  with per-image scores for paired statistics.
* :func:`diagnose`: which input of the CPG stream fails. D^G (eq. 6, triangulated from a flow and
  a pose, eqs. 3-5) from each flow (the GT flow, the DIS prior before its refiner) and pose (the GT
  pose; with a model also the PoseNet's) against GT depth on static pixels, next to the
  DepthNet's own error, DIS's end-point error and the PoseNet's pose error.
* :class:`ScheduleLog` / :func:`schedule_table`: per epoch, the CPG schedule and the loss terms.
"""
from __future__ import annotations

from collections.abc import Sequence

import lightning as L
import numpy as np
import torch

from dcpi.experiments.oracles import pair_indices

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")
REGIONS = ("all", "static", "dynamic")


@torch.no_grad()
def evaluate(model, loader, per_image: bool = False) -> dict:
    """``{"regions": {region: {metric: score}}}`` of ``model``'s DepthNet on the synthetic test
    ``loader`` (:class:`dcpi.eval.evaluate.DepthEvaluator`, the synthetic protocol). With
    ``per_image`` also ``per_image`` {region: {metric: [score of each image, NaN where the region
    is empty]}} in test-set order."""
    from dcpi.eval.evaluate import DepthEvaluator
    from dcpi.geometry import disp_to_depth

    was = model.training
    model.eval()
    ev = DepthEvaluator("synthetic", pred_kind="disp")
    for batch in loader:
        disp = model.depth_net(batch["image"])[0]
        ev.update(disp_to_depth(disp, model.min_depth, model.max_depth)[0], batch)
    res = ev.compute()
    if per_image:
        recs = sorted(ev.records, key=lambda r: r.index)
        res["per_image"] = {region: {m: [float(r.metrics.get(region, {}).get(m, float("nan"))) for r in recs]
                                     for m in METRICS} for region in REGIONS}
    model.train(was)
    return res


def masked_abs_rel(depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, median_scale: bool,
                   stat: str = "mean") -> list[float]:
    """Per image: the mean (or ``stat="median"``) Abs Rel of ``depth`` against ``gt`` over ``mask``
    (B,1,H,W), ``depth`` first scaled per image by median(gt) / median(depth) over the mask when
    ``median_scale`` (as the evaluation scores a monocular depth); NaN where the mask is empty."""
    if stat not in ("mean", "median"):
        raise ValueError(f"masked_abs_rel: stat must be 'mean' or 'median', got {stat!r}")
    out = []
    for d, g, m in zip(depth, gt, mask, strict=True):
        if not bool(m.any()):
            out.append(float("nan"))
            continue
        d, g = d[m], g[m]
        if median_scale:
            d = d * (g.median() / d.median().clamp_min(1e-12))
        rel = (d - g).abs() / g
        out.append(float(rel.median() if stat == "median" else rel.mean()))
    return out


def rotation_angle_deg(R: torch.Tensor) -> torch.Tensor:
    """The angle (degrees) of rotation matrices (..., 3, 3), from the trace (clamped against rounding)."""
    return torch.rad2deg(torch.acos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))


def pose_errors(T: torch.Tensor, T_gt: torch.Tensor) -> dict[str, list[float]]:
    """Per sample: the angle (degrees) between the predicted and the GT translation directions,
    the rotation error (the angle of R R_gt^T), the GT rotation's own angle, and the ratio of the
    translation norms (a monocular PoseNet's scale is free)."""
    t, t_gt = T[:, :3, 3], T_gt[:, :3, 3]
    cos = (t * t_gt).sum(-1) / (t.norm(dim=-1) * t_gt.norm(dim=-1)).clamp_min(1e-12)
    return {"t_dir_err_deg": torch.rad2deg(torch.acos(cos.clamp(-1, 1))).tolist(),
            "rot_err_deg": rotation_angle_deg(T[:, :3, :3] @ T_gt[:, :3, :3].transpose(1, 2)).tolist(),
            "rot_gt_deg": rotation_angle_deg(T_gt[:, :3, :3]).tolist(),
            "t_norm_ratio": (t.norm(dim=-1) / t_gt.norm(dim=-1).clamp_min(1e-12)).tolist()}


def _per_image_mean(x: torch.Tensor, mask: torch.Tensor) -> list[float]:
    return [float(v[m].float().mean()) if m.any() else float("nan") for v, m in zip(x, mask, strict=True)]


@torch.no_grad()
def diagnose(loader, model=None, max_batches: int = 10, methods: Sequence[str] = ("lsq",)) -> dict:
    """The quality of the CPG stream's inputs on the first ``max_batches`` batches of ``loader``
    (the synthetic set's validation scenes; static pixels, sky excluded).

    For each flow (``gt_flow``; ``dis``: OpenCV DIS without the refiner), pose (``gt_pose``; with
    ``model`` also ``posenet``) and triangulation method (``methods``, :func:`dcpi.geometry.triangulate_depth`;
    ``lsq`` is the one the loss uses), key ``dg_<flow>_<pose>[_<method> unless lsq]``: D^G's
    median-scaled per-image mean and median Abs Rel (``_abs_rel``, ``_abs_rel_median``), for the GT
    pose also metric (``_abs_rel_metric``, ``_abs_rel_metric_median``), the fraction of pixels within
    10 % (metric for the GT pose), and the valid fraction (``_valid_static``). With ``model``: the
    DepthNet's own error (``depthnet_abs_rel[_median]``) and the PoseNet's pose errors
    (``posenet_*``, :func:`pose_errors`). Means over the images; each image's values under
    ``per_image``. The GT flow with the GT pose is the control: exact up to float rounding."""
    from dcpi import geometry as geo
    from dcpi.models import create_flow_net

    was = model.training if model is not None else False
    if model is not None:
        model.eval()
    dis = create_flow_net("opencv_dis", refine=False)
    acc: dict[str, list[float]] = {}

    def add(k: str, v: list[float]) -> None:
        acc.setdefault(k, []).extend(v)

    n_batches = 0
    for i, batch in enumerate(loader):
        if i >= max_batches:
            break
        missing = [k for k in ("flow_gt", "pose_gt", "depth_gt", "dynamic_mask") if k not in batch]
        if missing:
            raise ValueError(f"diagnose: the batch lacks {missing} (the synthetic set's training/validation batches have them)")
        n_batches += 1
        ti, si = pair_indices(batch)
        img_t, img_s, K, gt = batch["frames"][:, ti], batch["frames"][:, si], batch["K"], batch["depth_gt"]
        static = (~batch["dynamic_mask"].bool()) & (gt > 0) & (gt < 100)
        flows = {"gt_flow": batch["flow_gt"], "dis": dis(img_t, img_s)}
        poses = {"gt_pose": batch["pose_gt"]}
        add("dis_epe_static_px", _per_image_mean((flows["dis"] - flows["gt_flow"]).norm(dim=1, keepdim=True), static))
        add("gt_flow_magnitude_static_px", _per_image_mean(flows["gt_flow"].norm(dim=1, keepdim=True), static))
        add("gt_pose_t_norm", batch["pose_gt"][:, :3, 3].norm(dim=-1).tolist())
        if model is not None:
            poses["posenet"] = model.pose_net.pose(img_t, img_s, 1)
            depth = model(img_t)
            add("depthnet_abs_rel", masked_abs_rel(depth, gt, static, median_scale=True))
            add("depthnet_abs_rel_median", masked_abs_rel(depth, gt, static, median_scale=True, stat="median"))
            for k, v in pose_errors(poses["posenet"], poses["gt_pose"]).items():
                add(f"posenet_{k}", v)
        for fname, f in flows.items():
            for pname, T in poses.items():
                for method in methods:
                    d, valid = geo.triangulate_depth(f, K, T, method=method)
                    m = valid & static
                    tag = f"dg_{fname}_{pname}" + ("" if method == "lsq" else f"_{method}")
                    for stat, suffix in (("mean", ""), ("median", "_median")):
                        add(f"{tag}_abs_rel{suffix}", masked_abs_rel(d, gt, m, median_scale=True, stat=stat))
                        if pname == "gt_pose":
                            add(f"{tag}_abs_rel_metric{suffix}", masked_abs_rel(d, gt, m, median_scale=False, stat=stat))
                    rel = (d - gt).abs() / gt if pname == "gt_pose" else None
                    if rel is not None:
                        add(f"{tag}_within10pct", _per_image_mean(rel < 0.1, m))
                    add(f"{tag}_valid_static", _per_image_mean(valid, static))
    if model is not None:
        model.train(was)
    if not n_batches:
        raise ValueError("diagnose: the loader has no batch")
    out: dict = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in acc.items()}
    out["n_images"] = len(acc["gt_pose_t_norm"])
    out["per_image"] = acc
    return out


def diagnosis_table(diag: dict) -> str:
    """:func:`diagnose`'s means (least-squares triangulation) as a markdown table."""
    def f3(v) -> str:
        return "-" if v is None or not np.isfinite(v) else f"{v:.3f}"

    lines = ["| D^G from | mean Abs Rel | median Abs Rel | metric: mean | metric: median | valid (static) |",
             "|---|---|---|---|---|---|"]
    for fname, flabel in (("gt_flow", "GT flow"), ("dis", "DIS flow")):
        for pname, plabel in (("gt_pose", "GT pose"), ("posenet", "PoseNet pose")):
            tag = f"dg_{fname}_{pname}"
            if tag + "_abs_rel" not in diag:
                continue
            lines.append(f"| {flabel} + {plabel} | {f3(diag[tag + '_abs_rel'])} | {f3(diag[tag + '_abs_rel_median'])} | "
                         f"{f3(diag.get(tag + '_abs_rel_metric'))} | {f3(diag.get(tag + '_abs_rel_metric_median'))} | "
                         f"{diag[tag + '_valid_static']:.0%} |")
    if "depthnet_abs_rel" in diag:
        lines.append(f"| the DepthNet itself (not D^G) | {f3(diag['depthnet_abs_rel'])} | "
                     f"{f3(diag['depthnet_abs_rel_median'])} | - | - | |")
    lines += ["", f"DIS end-point error {diag['dis_epe_static_px']:.2f} px (GT flow {diag['gt_flow_magnitude_static_px']:.2f} px)"
              + (f"; PoseNet translation direction {diag['posenet_t_dir_err_deg']:.2f} deg off, rotation error "
                 f"{diag['posenet_rot_err_deg']:.3f} deg (GT rotation {diag['posenet_rot_gt_deg']:.3f} deg)"
                 if "posenet_t_dir_err_deg" in diag else "")
              + f"; {diag['n_images']} images, static pixels."]
    return "\n".join(lines) + "\n"


class ScheduleLog(L.Callback):
    """Per epoch: the (cpg_on, dpc_on) schedule and the epoch means of the training losses."""

    def __init__(self) -> None:
        self.epochs: list[dict] = []

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        cpg_on, dpc_on = pl_module.schedule()
        rec = {"epoch": trainer.current_epoch, "cpg_on": bool(cpg_on), "dpc_on": bool(dpc_on)}
        for k, v in trainer.callback_metrics.items():
            if k.startswith("train/") and not k.endswith("_step") and not k.endswith("_on"):
                rec[k.removeprefix("train/").removesuffix("_epoch")] = float(v)
        self.epochs.append(rec)


def schedule_table(epochs: list[dict]) -> str:
    """:class:`ScheduleLog`'s epochs as a markdown table."""
    keys = [k for k in ("photometric", "cgdc", "dpc", "bsca", "normal", "valid_triangulation", "valid_cgdc", "valid_dpc",
                        "valid_bsca") if any(k in e for e in epochs)]
    head = "| epoch | CPG | DPC | " + " | ".join(keys) + " |\n|---|---|---|" + "---|" * len(keys) + "\n"
    rows = [f"| {e['epoch']} | {'on' if e['cpg_on'] else 'off'} | {'on' if e['dpc_on'] else 'off'} | "
            + " | ".join(f"{e[k]:.4f}" if k in e else "-" for k in keys) + " |" for e in epochs]
    return head + "\n".join(rows) + "\n"
