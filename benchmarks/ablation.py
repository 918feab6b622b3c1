"""The paper's Table V ablation, reproduced on the synthetic set.

Every row trains the same ResNet18 DepthNet + PoseNet (no ImageNet weights) with the OpenCV DIS
prior and its trainable refiner, from the same seed, at the same resolution and with the same
step budget; only the switches differ:

| row      | CGDC | DPC | BSCA |
|----------|------|-----|------|
| baseline |  -   |  -  |  -   |  (PCG only)
| +CGDC    |  x   |  -  |  x   |
| +DPC     |  -   |  x  |  x   |
| no BSCA  |  x   |  x  |  -   |
| full     |  x   |  x  |  x   |

Each row is evaluated on the synthetic test scenes (never seen in training) for the full image,
static and dynamic regions (median scaling, sky excluded), and a markdown table is printed and
written to ``--out``. Each row also records its loss schedule: per epoch, whether the CPG losses
and DPC were on and the epoch means of the loss terms and valid-mask fractions. Each finished row
is written at once to ``--results-dir`` (default ``<--out's stem>_rows/``) under a key of its whole
configuration (today's ``DCPIDepth`` defaults included), and a rerun skips it; ``--budget-minutes``
stops between rows (the table is written once every row has finished).

``--diagnose`` reports the quality of the CPG stream's inputs on the validation scenes: depth
triangulated from a flow (the DIS prior, and the GT flow as a control) and the GT pose, against
GT depth on static pixels (median and mean AbsRel, the fraction within 10%), with both
triangulation methods, and the valid fraction of the triangulation mask.

``--set key=value`` overrides a ``DCPIDepth`` argument in every row (e.g.
``--set derotation=homography``), for variants of the method. ``--prior gt`` replaces the DIS
prior by the synthetic set's GT flow (an oracle FlowNet, which BSCA cannot train): it separates
what the CPG losses can do from what a given prior lets them do.

    python benchmarks/ablation.py --steps 400 --diagnose --out benchmarks/results/ablation.md

``--protocol staged`` (issue #14) first trains the PCG-only baseline until it has learned
(Stage A: ``benchmarks/baseline.py``'s resumable run, with its levers -- resolution, batch, lr,
gradient clipping, pose prior, texture contrast -- as flags; cached under
``--cache-dir/stageA-<key>`` with ``key`` a hash of its whole configuration and of the data's
``meta.json``; ``--a-anneal``: one cosine cycle of the lr over the whole run, so it ends
annealed), then runs every row from Stage A's weights for exactly ``--b-steps`` with its own
switches (the baseline row continues PCG-only; a fresh AdamW at ``--b-lr``, annealed over Stage B
with ``--b-anneal``, the same for every row), per family (``pcg``; ``pcg+normal``, the
SC-DepthV3-style baseline with the normal loss on the synthetic pseudo depth) and seed (all of
``--seeds`` for ``--seeded-rows``; by default every seed starts from the one Stage A of
``--stage-a-seed``, ``--stage-a-per-seed`` trains one per seed). Each finished row is written to
``--results-dir`` at once and skipped by a rerun; ``--budget-minutes`` stops between rows, or at
Stage A's next curve point, from where a rerun resumes. The report (``--out``) holds every row,
Stage A's learning curve, the paired-bootstrap 95% intervals of each row against the baseline
and the paper's three claims judged by them. With ``--diagnose`` it also diagnoses Stage A's
weights (``diagnose_weights``: D^G from the DIS or the GT flow and the GT or the PoseNet's pose
against GT depth, the DepthNet's own error, the pose and flow errors), so that a failing claim can
be traced to the prior, the pose or the masks.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch

from dcpi.data import SyntheticDataModule
from dcpi.data.synthetic import DEFAULT_SCENES
from dcpi.eval.evaluate import DepthEvaluator
from dcpi.eval.stats import Interval, paired_bootstrap
from dcpi.geometry import disp_to_depth
from dcpi.losses import dpc_start_epoch
from dcpi.models import PoseNet, create_depth_net, create_flow_net
from dcpi.module import DCPIDepth

ROWS = {
    "baseline": dict(cgdc=False, dpc=False, bsca=False),
    "+CGDC": dict(cgdc=True, dpc=False, bsca=True),
    "+DPC": dict(cgdc=False, dpc=True, bsca=True),
    "no BSCA": dict(cgdc=True, dpc=True, bsca=False),
    "full": dict(cgdc=True, dpc=True, bsca=True),
}
METRICS = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1"]


class OracleFlow(torch.nn.Module):
    """The GT flow F_{t->t+1} of the current training batch as the FlowNet's output (no
    parameters). :class:`OracleFeed` hands it each batch's ``flow_gt`` before the step."""

    def __init__(self) -> None:
        super().__init__()
        self.flow: torch.Tensor | None = None

    def forward(self, img_t: torch.Tensor, img_s: torch.Tensor) -> torch.Tensor:
        f = self.flow
        if f is None or f.shape[0] != img_t.shape[0] or f.shape[-2:] != img_t.shape[-2:]:
            raise RuntimeError("OracleFlow: no GT flow for this batch (the batch needs 'flow_gt')")
        return f.to(img_t)


class OraclePose(torch.nn.Module):
    """The GT pose ``T_{t->s}`` of the current training batch in place of the PoseNet (no
    parameters), its translation times ``scale``: the DepthNet it trains with keeps the scale it
    learnt with the PoseNet (:func:`posenet_scale`), so the pose is the only thing that changes.
    :class:`OracleFeed` hands it each batch's ``poses_gt`` (in ``frame_ids`` order) before the step."""

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = float(scale)
        self.poses: torch.Tensor | None = None
        self.frame_ids: list[int] | None = None

    def pose(self, img_t: torch.Tensor, img_s: torch.Tensor, frame_id: int) -> torch.Tensor:
        P = self.poses
        if P is None or P.shape[0] != img_t.shape[0] or frame_id not in (self.frame_ids or []):
            raise RuntimeError(f"OraclePose: no GT pose of frame {frame_id} for this batch (the batch needs 'poses_gt')")
        T = P[:, self.frame_ids.index(frame_id)].to(img_t).clone()
        T[:, :3, 3] *= self.scale
        return T

    def feed(self, batch: dict, n: int | None = None) -> None:
        """Take the GT poses of ``batch`` (its first ``n`` samples)."""
        if "poses_gt" not in batch:
            raise RuntimeError("--pose gt: the batch has no 'poses_gt' (stride 1 and offsets -1/0/+1 only)")
        self.poses = batch["poses_gt"][:n]
        self.frame_ids = [int(i) for i in batch["frame_ids"][0].tolist()]


class OracleFeed(L.Callback):
    """Hands each training batch's ``flow_gt`` to an :class:`OracleFlow` and its ``poses_gt`` to an
    :class:`OraclePose`, and takes them back after the step, so that nothing can use a stale
    batch's GT (it raises instead)."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if isinstance(pl_module.flow_net, OracleFlow):
            pl_module.flow_net.flow = batch["flow_gt"]
        if isinstance(pl_module.pose_net, OraclePose):
            pl_module.pose_net.feed(batch)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if isinstance(pl_module.flow_net, OracleFlow):
            pl_module.flow_net.flow = None
        if isinstance(pl_module.pose_net, OraclePose):
            pl_module.pose_net.poses = None


@torch.no_grad()
def posenet_scale(pose_net: PoseNet, dm: SyntheticDataModule, max_batches: int = 10) -> float:
    """The scale a trained PoseNet has chosen: the median over the first ``max_batches``
    validation batches of ``|t| / |t_gt|`` for the pair (t, t+1)."""
    was = pose_net.training
    pose_net.eval()
    ratios = []
    for i, batch in enumerate(dm.val_dataloader()):
        if i >= max_batches:
            break
        ti, si = pair_indices(batch)
        T = pose_net.pose(batch["frames"][:, ti], batch["frames"][:, si], 1)
        ratios += pose_errors(T, batch["pose_gt"])["t_norm_ratio"]
    pose_net.train(was)
    if not ratios:
        raise ValueError("posenet_scale: no validation batch")
    return float(torch.tensor(ratios).median())


def build(switches: dict, seed: int, overrides: dict | None = None, prior: str = "dis",
          pose_kwargs: dict | None = None) -> DCPIDepth:
    L.seed_everything(seed, workers=True)
    # in this order (depth, pose, flow) the initial weights do not depend on the prior
    depth_net = create_depth_net("resnet18", pretrained=False)
    pose_net = PoseNet(pretrained=False, **(pose_kwargs or {}))
    flow_net = {"gt": OracleFlow, "none": lambda: None}.get(prior, lambda: create_flow_net("opencv_dis", refine=True))()
    return DCPIDepth(depth_net, pose_net, flow_net, log_images_every_n_steps=0, **switches, **(overrides or {}))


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
    keys = [k for k in ("photometric", "cgdc", "dpc", "bsca", "valid_triangulation", "valid_cgdc", "valid_dpc", "valid_bsca")
            if any(k in e for e in epochs)]
    head = "| epoch | CPG | DPC | " + " | ".join(keys) + " |\n|---|---|---|" + "---|" * len(keys) + "\n"
    rows = [f"| {e['epoch']} | {'on' if e['cpg_on'] else 'off'} | {'on' if e['dpc_on'] else 'off'} | "
            + " | ".join(f"{e[k]:.4f}" if k in e else "-" for k in keys) + " |" for e in epochs]
    return head + "\n".join(rows) + "\n"


def _parse_set(items: list[str]) -> dict:
    import inspect

    import yaml

    # DCPIDepth's own arguments and the flat names of its dataclass fields (loss/optim/schedule)
    params = set(inspect.signature(DCPIDepth.__init__).parameters) | DCPIDepth.legacy_arguments()
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or key not in params:
            raise SystemExit(f"--set {item!r}: expected key=value with key a DCPIDepth argument")
        try:  # JSON first: PyYAML reads 1e-4 (no dot, YAML 1.1) as the string '1e-4'
            out[key] = json.loads(val)
        except json.JSONDecodeError:
            out[key] = yaml.safe_load(val)
    return out


@torch.no_grad()
def evaluate(model: DCPIDepth, dm: SyntheticDataModule, per_image: bool = False) -> dict:
    """Test-scene scores (full image, static, dynamic). With ``per_image`` the result also has
    ``per_image`` {region: {metric: [score of each test image, NaN where the region is empty]}}
    in test-set order, for paired statistics."""
    was_training = model.training
    model.eval()
    ev = DepthEvaluator("synthetic", pred_kind="disp")
    for batch in dm.test_dataloader():
        disp = model.depth_net(batch["image"])[0]
        scaled, _ = disp_to_depth(disp, model.min_depth, model.max_depth)
        ev.update(scaled, batch)
    res = ev.compute()
    if per_image:
        recs = sorted(ev.records, key=lambda r: r.index)
        res["per_image"] = {region: {m: [float(r.metrics.get(region, {}).get(m, float("nan"))) for r in recs]
                                     for m in METRICS} for region in ("all", "static", "dynamic")}
    model.train(was_training)
    return res


@torch.no_grad()
def diagnose(dm: SyntheticDataModule, max_batches: int = 20) -> dict:
    """Quality of the CPG inputs: depth triangulated (eq. 6) from a flow and the GT pose, against
    GT depth on static pixels, for the DIS prior and the GT flow (a control: exact up to the
    dataset's rounding), with both triangulation methods."""
    from dcpi import geometry as geo

    flow_net = create_flow_net("opencv_dis", refine=False)
    acc: dict[str, list] = {}
    loader = dm.val_dataloader() or dm.train_dataloader()
    for i, batch in enumerate(loader):
        if i >= max_batches or "flow_gt" not in batch:
            break
        ti, si = 0, list(batch["frame_ids"][0].tolist()).index(1)
        gt = batch["depth_gt"]
        static = (~batch["dynamic_mask"].bool()) & (gt > 0) & (gt < 100)
        flows = {"dis": flow_net(batch["frames"][:, ti], batch["frames"][:, si]), "gt_flow": batch["flow_gt"]}
        acc.setdefault("dis_median_epe_static_px", []).append(
            (flows["dis"] - batch["flow_gt"]).norm(dim=1, keepdim=True)[static].median().item())
        acc.setdefault("gt_flow_median_magnitude_static_px", []).append(
            batch["flow_gt"].norm(dim=1, keepdim=True)[static].median().item())
        for fname, f in flows.items():
            for method in ("lsq", "paper"):
                d, valid = geo.triangulate_depth(f, batch["K"], batch["pose_gt"], method=method)
                m = valid & static
                rel = ((d - gt).abs() / gt)[m]
                tag = f"{fname}_{method}"
                acc.setdefault(f"{tag}_absrel_static_median", []).append(rel.median().item() if m.any() else float("nan"))
                acc.setdefault(f"{tag}_absrel_static_mean", []).append(rel.mean().item() if m.any() else float("nan"))
                within = (rel < 0.1).float().mean().item() if m.any() else float("nan")
                acc.setdefault(f"{tag}_within10pct_static", []).append(within)
                acc.setdefault(f"{tag}_valid_fraction_static", []).append(valid[static].float().mean().item())
    return {k: float(np.nanmean(v)) for k, v in acc.items()}


def masked_abs_rel(depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, median_scale: bool,
                   stat: str = "mean") -> list[float]:
    """Per image: the mean (or ``stat="median"``) Abs Rel of ``depth`` against ``gt`` over ``mask`` (B,1,H,W), with
    ``depth`` first scaled per image by median(gt) / median(depth) over the mask when
    ``median_scale`` (as the evaluation scores a monocular depth); NaN where the mask is empty."""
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


def pose_errors(T: torch.Tensor, T_gt: torch.Tensor) -> dict[str, list[float]]:
    """Per sample: the angle (degrees) between the predicted and the GT translation directions,
    the rotation error (the angle of R R_gt^T) and the GT rotation's own angle, and the ratio of
    the translation norms (the PoseNet's scale is free)."""
    def angle(R):  # rotation angle from the trace, clamped against rounding
        return torch.rad2deg(torch.acos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))

    t, t_gt = T[:, :3, 3], T_gt[:, :3, 3]
    cos = (t * t_gt).sum(-1) / (t.norm(dim=-1) * t_gt.norm(dim=-1)).clamp_min(1e-12)
    return {"t_dir_err_deg": torch.rad2deg(torch.acos(cos.clamp(-1, 1))).tolist(),
            "rot_err_deg": angle(T[:, :3, :3] @ T_gt[:, :3, :3].transpose(1, 2)).tolist(),
            "rot_gt_deg": angle(T_gt[:, :3, :3]).tolist(),
            "t_norm_ratio": (t.norm(dim=-1) / t_gt.norm(dim=-1).clamp_min(1e-12)).tolist()}


@torch.no_grad()
def diagnose_weights(model: DCPIDepth, dm: SyntheticDataModule, max_batches: int = 10) -> dict:
    """Which input of the CPG stream fails, on given weights (Stage A's): on the static pixels of
    the validation scenes (sky excluded), D^G (eq. 6, the least-squares triangulation the loss
    uses) from each combination of flow (the DIS prior before its refiner, or the GT flow) and
    pose (the GT pose, or the PoseNet's), scored against GT depth; next to it the DepthNet's own
    depth (the depth D^G is meant to teach), DIS's end-point error, the PoseNet's pose error, and
    the fraction of pixels the triangulation keeps. D^G from the PoseNet's pose and the DepthNet
    are median-scaled per image (their scale is free); D^G from the GT pose is metric and is
    reported both ways. Per image the mean and the median over its pixels (low-parallax pixels
    that pass the mask dominate the mean); then means over the images of the first
    ``max_batches`` validation batches (each image's values are kept under ``per_image``)."""
    from dcpi import geometry as geo

    was_training = model.training
    model.eval()
    dis = create_flow_net("opencv_dis", refine=False)
    acc: dict[str, list[float]] = {}
    add = lambda k, v: acc.setdefault(k, []).extend(v)  # noqa: E731
    loader = dm.val_dataloader() or dm.train_dataloader()
    n_batches = 0
    for i, batch in enumerate(loader):
        if i >= max_batches:
            break
        missing = [k for k in ("flow_gt", "pose_gt", "depth_gt", "dynamic_mask") if k not in batch]
        if missing:
            raise ValueError(f"the diagnosis needs the synthetic set's {missing} in each batch")
        n_batches += 1
        ti, si = pair_indices(batch)
        img_t, img_s, K, gt = batch["frames"][:, ti], batch["frames"][:, si], batch["K"], batch["depth_gt"]
        static = (~batch["dynamic_mask"].bool()) & (gt > 0) & (gt < 100)
        flows = {"gt_flow": batch["flow_gt"], "dis": dis(img_t, img_s)}
        poses = {"gt_pose": batch["pose_gt"], "posenet": model.pose_net.pose(img_t, img_s, 1)}
        epe = (flows["dis"] - flows["gt_flow"]).norm(dim=1, keepdim=True)
        add("dis_epe_static_px", [float(e[m].mean()) if m.any() else float("nan") for e, m in zip(epe, static, strict=True)])
        add("gt_flow_magnitude_static_px", [float(f.norm(dim=0, keepdim=True)[m].mean()) if m.any() else float("nan")
                                            for f, m in zip(flows["gt_flow"], static, strict=True)])
        depth = model(img_t)
        add("depthnet_abs_rel", masked_abs_rel(depth, gt, static, median_scale=True))
        add("depthnet_abs_rel_median", masked_abs_rel(depth, gt, static, median_scale=True, stat="median"))
        add("gt_pose_t_norm", batch["pose_gt"][:, :3, 3].norm(dim=-1).tolist())
        for k, v in pose_errors(poses["posenet"], poses["gt_pose"]).items():
            add(f"posenet_{k}", v)
        for fname, f in flows.items():
            for pname, T in poses.items():
                d, valid = geo.triangulate_depth(f, K, T)
                m = valid & static
                tag = f"dg_{fname}_{pname}"
                for stat, suffix in (("mean", ""), ("median", "_median")):
                    add(f"{tag}_abs_rel{suffix}", masked_abs_rel(d, gt, m, median_scale=True, stat=stat))
                    if pname == "gt_pose":
                        add(f"{tag}_abs_rel_metric{suffix}", masked_abs_rel(d, gt, m, median_scale=False, stat=stat))
                add(f"{tag}_valid_static", [float(v[s].float().mean()) if s.any() else float("nan")
                                            for v, s in zip(valid, static, strict=True)])
    model.train(was_training)
    if not n_batches:
        raise ValueError("the diagnosis found no validation batch")
    out = {k: float(np.nanmean(v)) for k, v in acc.items()}
    out["n_images"] = len(acc["depthnet_abs_rel"])
    out["per_image"] = acc
    return out


def diagnosis_table(diag: dict) -> str:
    """The diagnosis as a markdown table: D^G from each (flow, pose) and the DepthNet."""
    lines = ["| D^G from | mean Abs Rel | median Abs Rel | metric: mean | metric: median | valid (static) |",
             "|---|---|---|---|---|---|"]
    f3 = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for fname, flabel in (("gt_flow", "GT flow"), ("dis", "DIS flow")):
        for pname, plabel in (("gt_pose", "GT pose"), ("posenet", "PoseNet pose")):
            tag = f"dg_{fname}_{pname}"
            lines.append(f"| {flabel} + {plabel} | {f3(diag[tag + '_abs_rel'])} | {f3(diag[tag + '_abs_rel_median'])} | "
                         f"{f3(diag.get(tag + '_abs_rel_metric'))} | {f3(diag.get(tag + '_abs_rel_metric_median'))} | "
                         f"{diag[tag + '_valid_static']:.0%} |")
    lines.append(f"| the DepthNet itself (not D^G) | {f3(diag['depthnet_abs_rel'])} | "
                 f"{f3(diag['depthnet_abs_rel_median'])} | - | - | |")
    lines.append("")
    lines.append(f"DIS end-point error {diag['dis_epe_static_px']:.2f} px (GT flow {diag['gt_flow_magnitude_static_px']:.2f} "
                 f"px); PoseNet translation direction {diag['posenet_t_dir_err_deg']:.2f} deg off, rotation error "
                 f"{diag['posenet_rot_err_deg']:.3f} deg (GT rotation {diag['posenet_rot_gt_deg']:.3f} deg); "
                 f"{diag['n_images']} validation images, static pixels.")
    return "\n".join(lines) + "\n"


# ============================================================================================
# The staged protocol: Stage A (PCG only, shared by every row, cached), then Stage B per row
# ============================================================================================
FAMILIES = {
    "pcg": {},  # Monodepth2-style PCG stream only
    "pcg+normal": {"normal_weight": 0.01},  # SC-DepthV3-style: + normal loss on pseudo depth (the paper's Table V)
}
STAGE_A_VERSION = 2  # bump when Stage A's training code changes meaning (invalidates the cache)
# v2: Stage A is benchmarks/baseline.py's resumable run (step budget, curve every a_every steps,
# resolution, gradient clipping, pose initialisation, texture contrast in the key)


def _data_fingerprint(root: str | Path) -> str:
    meta = Path(root) / "meta.json"
    if not meta.exists():
        raise SystemExit(f"{meta} not found: generate the synthetic set first (python -m dcpi.data.synthetic --out {root})")
    return hashlib.sha1(meta.read_bytes()).hexdigest()[:12]


def config_key(cfg: dict) -> str:
    """A short stable hash of a JSON-able configuration (key order does not matter)."""
    return hashlib.sha1(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _a_every(args) -> int:
    return int(args.a_every) if args.a_every else max(1, args.a_steps // args.a_epochs)


def _baseline():
    """benchmarks/baseline.py as a module (it imports this one, so it is imported on first use)."""
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    import baseline

    return baseline


def _add_workers_argument(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--workers", type=int, default=0,
                    help="data-loading worker processes (0: in the main process; each new loader starts its "
                         "workers afresh, which costs seconds per row and per evaluation on a small set)")


#: The defaults of ``DCPIDepth``'s settings (its dataclasses' fields, by their flat names) when the
#: committed records were made. A default that has changed since then enters the keys of Stage A
#: and of the rows (``changed_defaults``), so a record made under the old default is not taken for
#: a finished unit of the new one; values given by the family, ``--set`` or ``--cpg-set`` are in
#: the keys already. Keys of runs under these defaults carry no such entry, and stay as they were.
LEGACY_DEFAULTS = {
    "ssim_alpha": 0.85, "automask": True, "photometric_mean": "valid", "smoothness_weight": 0.001,
    "mask_out_of_bounds": False, "min_depth": 0.1, "max_depth": 100.0, "cgdc": True, "dpc": True, "bsca": True,
    "cpg_weight": 0.01, "dpc_weight": 0.2, "bsca_weight": 0.2, "cgdc_outlier": 2.0, "dpc_outlier": 0.2,
    "bsca_outlier": 0.5, "triangulation": "lsq", "derotation": "homography", "min_parallax": 0.1,
    "normal_weight": 0.0, "cgdc_grad": ["depth", "pose"], "dpc_grad": ["depth", "pose"],
    "bsca_grad": ["depth", "pose", "flow"],
    "lr": 0.0001, "pose_lr": None, "flow_lr": None, "weight_decay": 0.01, "lr_min": 5e-06, "pose_lr_min": None,
    "lr_cycle_epochs": 31, "lr_cycle_decay": 0.9,
    "cpg_warmup_epochs": 1, "dpc_start_fraction": 2.0 / 3.0, "dpc_start_epoch": None,
}
#: settings that only the CPG stream reads: a PCG-only unit (Stage A, the baseline row) ignores them
CPG_ONLY = {"cgdc", "dpc", "bsca", "cpg_weight", "dpc_weight", "bsca_weight", "cgdc_outlier", "dpc_outlier",
            "bsca_outlier", "triangulation", "derotation", "min_parallax", "cgdc_grad", "dpc_grad", "bsca_grad",
            "flow_lr", "cpg_warmup_epochs", "dpc_start_fraction", "dpc_start_epoch"}


def changed_defaults(explicit, pcg_only: bool) -> dict:
    """The defaults that differ from :data:`LEGACY_DEFAULTS` and that the unit takes as defaults
    (not in ``explicit``, the names it sets itself); without the CPG-only ones for a PCG-only unit."""
    now = DCPIDepth.setting_defaults()
    return {k: now[k] for k, old in LEGACY_DEFAULTS.items()
            if k in now and k not in explicit and now[k] != old and not (pcg_only and k in CPG_ONLY)}


def stage_a_config(args, family: str, seed: int, data_fp: str, per_epoch: int | None = None) -> dict:
    """Everything Stage A's weights depend on (its cache key is a hash of this). With ``--a-anneal``
    (and no ``lr_cycle_epochs`` in ``--set``) the cosine cycle spans Stage A's epochs of ``per_epoch``
    batches: ``lr_cycle_epochs`` goes into its overrides, so the key equals that of the same value
    given by ``--set``."""
    overrides = _parse_set(args.set)
    if getattr(args, "a_anneal", False) and "lr_cycle_epochs" not in overrides:
        if per_epoch is None:
            raise ValueError("--a-anneal needs the batches per epoch")
        overrides["lr_cycle_epochs"] = _epochs_for(args.a_steps, per_epoch)
    cfg = {"version": STAGE_A_VERSION, "family": family, "family_args": FAMILIES[family], "seed": seed,
           "steps": args.a_steps, "every": _a_every(args), "batch_size": args.batch_size, "lr": args.lr,
           "height": args.height, "width": args.width, "clip": args.clip, "pose_init_tz": args.pose_init_tz,
           "texture_contrast": args.texture_contrast,
           "overrides": overrides, "data": data_fp, **_stride_entry(args), **_train_scenes_entry(args)}
    changed = changed_defaults({*overrides, *FAMILIES[family], "lr"}, pcg_only=True)
    if changed:
        cfg["changed_defaults"] = changed
    return cfg


def pair_indices(batch: dict) -> tuple[int, int]:
    """The positions of the target and of the CPG pair's source (t + stride) in a batch's frames
    (its ``frame_ids`` are the offsets: the model's ids times the stride)."""
    ids = [int(i) for i in batch["frame_ids"][0].tolist()]
    return ids.index(0), ids.index(min(i for i in ids if i > 0))


def _stride_entry(args) -> dict:
    """``{"stride": n}`` for a frame stride other than 1 (absent at 1, so that the keys of the
    runs made before the option existed are unchanged)."""
    stride = int(getattr(args, "stride", 1) or 1)
    return {} if stride == 1 else {"stride": stride}


def _train_scenes_entry(args) -> dict:
    """``{"train_scenes": n}`` for a generated set of other than the default 8 training scenes
    (absent at the default, for the same reason as :func:`_stride_entry`; the data fingerprint
    differs anyway)."""
    n = _baseline().train_scenes(args)
    return {} if n == DEFAULT_SCENES else {"train_scenes": n}


def row_config(args, family: str, row: str, seed: int, a_key: str) -> dict:
    """Everything a Stage B row depends on (its record's key is a hash of this; ``b_anneal`` enters
    only when set). Stage B runs exactly ``b_steps`` steps over the data's own epochs, so the epoch
    count follows from the data and the batch, which Stage A's key covers."""
    pcg_only = not any(ROWS[row].values())
    # the PCG-only baseline runs without a prior whatever --prior says (run_row), so its key keeps
    # the default's value: one record serves the DIS and the oracle tables
    cfg = {"stage_a": a_key, "row": row, "switches": ROWS[row], "steps": args.b_steps, "batch_size": args.batch_size,
           "lr": _b_lr(args), "seed": seed, "overrides": _parse_set(args.set),
           "height": args.height, "width": args.width, "clip": args.clip, "prior": "dis" if pcg_only else args.prior}
    if getattr(args, "b_anneal", False):
        cfg["anneal"] = True
    if getattr(args, "pose", "net") == "gt":  # absent otherwise: the keys of the PoseNet's rows are unchanged
        cfg["pose"] = "gt"
    cpg = _parse_set(getattr(args, "cpg_set", None) or [])
    if cpg and not pcg_only:  # the PCG-only baseline is untouched: its record is reused
        cfg["cpg_overrides"] = cpg
    explicit = {*cfg["overrides"], *FAMILIES[family], *(cpg if not pcg_only else {}), *ROWS[row],
                *_b_overrides(cfg, 1)}  # Stage B sets lr, the CPG schedule (and the cycle) itself
    changed = changed_defaults(explicit, pcg_only)
    if changed:
        cfg["changed_defaults"] = changed
    return cfg


def _b_lr(args) -> float:
    """Stage B's learning rate: ``--b-lr``, or Stage A's ``--lr`` when it is not given."""
    b_lr = getattr(args, "b_lr", None)
    return args.lr if not b_lr else b_lr


def _b_overrides(cfg: dict, epochs: int) -> dict:
    """The ``DCPIDepth`` arguments that Stage B sets on top of the family's and ``--set``'s: its
    lr, the CPG stream (and DPC) on from the first step (Stage A was the warm-up), and with
    ``--b-anneal`` one cosine cycle over Stage B's ``epochs`` (from ``--b-lr`` towards ``lr_min``)."""
    out = {"lr": cfg["lr"], "cpg_warmup_epochs": 0, "dpc_start_epoch": 0}
    if cfg.get("anneal"):
        out["lr_cycle_epochs"] = epochs
    return out


class Budget:
    """Wall-clock budget: ``exhausted()`` is checked between units of work, never inside one."""

    def __init__(self, minutes: float | None) -> None:
        self.minutes, self.t0 = minutes, time.perf_counter()

    def exhausted(self) -> bool:
        return self.minutes is not None and (time.perf_counter() - self.t0) / 60.0 >= self.minutes

    def remaining(self) -> float | None:
        """Minutes left (``None``: no budget)."""
        return None if self.minutes is None else max(0.0, self.minutes - (time.perf_counter() - self.t0) / 60.0)


def _write_json(path: Path, obj: dict) -> None:
    """Write atomically (a run killed mid-write leaves no half file that would count as done)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=float))
    os.replace(tmp, path)


def _load_done(path: Path, key: str) -> dict | None:
    """A finished unit's record, if it was written under the same configuration key."""
    if not path.exists():
        return None
    rec = json.loads(path.read_text())
    return rec if rec.get("key") == key else None


def _epochs_for(steps: int, per_epoch: int) -> int:
    """The epochs that ``steps`` steps span when an epoch is ``per_epoch`` batches."""
    return -(-steps // max(1, per_epoch))


def _trainer(steps: int, per_epoch: int, callbacks: list, clip: float | None = None) -> L.Trainer:
    """Stage B's trainer: exactly ``steps`` optimizer steps over whole epochs of ``per_epoch``
    batches (the last one cut short)."""
    return L.Trainer(accelerator="cpu", devices=1, max_steps=steps, max_epochs=_epochs_for(steps, per_epoch),
                     limit_val_batches=0, logger=False, enable_checkpointing=False, callbacks=callbacks,
                     enable_progress_bar=False, enable_model_summary=False, deterministic=False,
                     gradient_clip_val=clip)


def run_stage_a(args, family: str, seed: int, cfg: dict, key: str, cache_dir: Path, budget: Budget) -> dict | None:
    """Train (or load from the cache) the PCG-only weights that every row of (family, seed) starts
    from. Stage A is :func:`baseline.train_curve`'s run in ``cache_dir/stageA-<key>/``: a curve
    point and a resumable checkpoint every ``every`` steps, so an interrupted Stage A continues
    where it stopped. Returns ``None`` when the budget stopped it before ``a_steps``."""
    ckpt, rec_path = cache_dir / f"stageA-{key}.pt", cache_dir / f"stageA-{key}.json"
    rec = _load_done(rec_path, key)
    if rec is not None and ckpt.exists():
        print(f"[stage A {family} seed {seed}] cached ({ckpt})", flush=True)
        return rec
    given = _parse_set(args.set)  # --set as typed; what --a-anneal added goes after it
    a = argparse.Namespace(
        data_root=str(args.data_root), texture_contrast=cfg["texture_contrast"], family=family, height=cfg["height"],
        width=cfg["width"], batch_size=cfg["batch_size"], lr=cfg["lr"], clip=cfg["clip"],
        pose_init_tz=cfg["pose_init_tz"], steps=cfg["steps"], every=cfg["every"], seed=seed, threads=None,
        stride=cfg.get("stride", 1), train_scenes=cfg.get("train_scenes", getattr(args, "train_scenes", None)),
        set=list(args.set) + [f"{k}={json.dumps(v)}" for k, v in cfg["overrides"].items() if k not in given],
        budget_minutes=budget.remaining(), out=str(cache_dir / f"stageA-{key}"))
    if getattr(args, "stage_a_from", None) and not (Path(a.out) / "last.ckpt").exists():
        adopt_run(Path(args.stage_a_from), a)
    res = _baseline().train_curve(a)
    if res["stopped"]:
        return None
    state = torch.load(Path(a.out) / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    nets = {n: {k.removeprefix(n + "."): v for k, v in state.items() if k.startswith(n + ".")}
            for n in ("depth_net", "pose_net")}
    torch.save({**nets, "config": cfg}, ckpt.with_suffix(".tmp"))
    os.replace(ckpt.with_suffix(".tmp"), ckpt)
    rec = {"key": key, "config": cfg, "curve": res["rows"], "wall_s": res["rows"][-1]["wall_s"] if res["rows"] else 0.0}
    _write_json(rec_path, rec)
    return rec


def adopt_run(src: Path, a: argparse.Namespace) -> None:
    """Start Stage A ``a`` from a ``benchmarks/baseline.py`` run in ``src`` with the same
    configuration (Stage A is that script's run): its checkpoint and curve are copied into Stage
    A's folder, which then continues (or, at ``a.steps``, just finishes) as if it had made them.
    A run of another configuration is refused, with the fields that differ."""
    bl = _baseline()
    cfg_path = src / "config.json"
    if not cfg_path.is_file() or not (src / "last.ckpt").is_file():
        raise SystemExit(f"--stage-a-from {src}: not a benchmarks/baseline.py run (no config.json and last.ckpt)")
    recorded, want = bl.normalised(json.loads(cfg_path.read_text())), bl.run_config(a)
    if recorded != want:
        diff = sorted(k for k in set(recorded) | set(want) if recorded.get(k) != want.get(k))
        raise SystemExit(f"--stage-a-from {src}: its configuration differs from Stage A's in "
                         + ", ".join(f"{k} ({recorded.get(k)!r} vs {want.get(k)!r})" for k in diff))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "curve.jsonl", out / "curve.jsonl")
    shutil.copyfile(src / "last.ckpt", out / "last.ckpt.tmp")
    os.replace(out / "last.ckpt.tmp", out / "last.ckpt")
    (out / "config.json").write_text(json.dumps(want, indent=1))
    print(f"[stage A] adopted the run in {src} (same configuration) into {out}", flush=True)


def load_stage_a(model: DCPIDepth, path: Path) -> None:
    """Stage A's DepthNet and PoseNet weights into ``model`` (strict: every tensor must match)."""
    state = torch.load(path, weights_only=True)
    model.depth_net.load_state_dict(state["depth_net"])
    model.pose_net.load_state_dict(state["pose_net"])


def run_row(args, dm, family: str, row: str, seed: int, a_key: str, cache_dir: Path) -> dict:
    """Stage B of one row: Stage A's weights, then ``b_steps`` with the row's switches."""
    cfg = row_config(args, family, row, seed, a_key)
    t0 = time.perf_counter()
    sw = ROWS[row]
    prior = "none" if not any(sw.values()) else args.prior
    per_epoch = len(dm.train_dataloader())
    epochs = _epochs_for(args.b_steps, per_epoch)
    model = build(sw, seed, {**FAMILIES[family], **cfg["overrides"], **cfg.get("cpg_overrides", {}),
                             **_b_overrides(cfg, epochs)}, prior=prior)
    load_stage_a(model, cache_dir / f"stageA-{a_key}.pt")
    scale = None
    if cfg.get("pose") == "gt":  # the oracle pose at the scale Stage A's PoseNet chose
        scale = posenet_scale(model.pose_net, dm)
        model.pose_net = OraclePose(scale)
    log = ScheduleLog()
    callbacks = [log, OracleFeed()] if prior == "gt" or scale is not None else [log]
    trainer = _trainer(args.b_steps, per_epoch, callbacks, args.clip)
    trainer.fit(model, datamodule=dm)
    if trainer.global_step != args.b_steps:
        raise RuntimeError(f"Stage B of {family} / {row} / seed {seed} ran {trainer.global_step} steps, "
                           f"not --b-steps {args.b_steps}")
    res = evaluate(model, dm, per_image=True)
    grid = None
    if args.grids:
        grid = str(save_row_grid(model, dm, Path(args.results_dir) / family / f"{row.replace(' ', '_')}-seed{seed}.png"))
    out = {"key": config_key(cfg), "config": cfg, "regions": res["regions"], "per_image": res["per_image"],
           "schedule": log.epochs, "wall_s": time.perf_counter() - t0, "grid": grid}
    if scale is not None:
        out["oracle_pose_scale"] = scale
    return out


@torch.no_grad()
def save_row_grid(model: DCPIDepth, dm: SyntheticDataModule, path: Path, n: int = 3) -> Path:
    """For ``n`` validation frames: image | predicted depth | D^G (triangulated from the row's
    flow, or the DIS prior for PCG-only rows, and the PoseNet's pose, or with ``--pose gt`` the
    frames' own scaled GT pose) | |D - D_gt| / D_gt."""
    import cv2

    from dcpi import geometry as geo
    from dcpi.eval.report import colorize

    model.eval()
    flow_net = model.flow_net if model.flow_net is not None else create_flow_net("opencv_dis", refine=False)
    batch = next(iter(dm.val_dataloader()))
    frames, K, gt = batch["frames"][:n], batch["K"][:n], batch["depth_gt"][:n]
    if isinstance(flow_net, OracleFlow):  # the oracle rows: these frames' own GT flow
        flow_net.flow = batch["flow_gt"][:n]
    if isinstance(model.pose_net, OraclePose):  # and their own GT pose
        model.pose_net.feed(batch, n)
    ti, si = pair_indices(batch)
    depth = model(frames[:, ti])
    T = model.pose_net.pose(frames[:, ti], frames[:, si], 1)
    dg, dg_valid = geo.triangulate_depth(flow_net(frames[:, ti], frames[:, si]), K, T)
    rows = []
    for b in range(frames.shape[0]):
        g = gt[b, 0].numpy()
        ok = g < 100
        scale = float(np.median(g[ok]) / np.median(depth[b, 0].numpy()[ok]))
        d, dgb = depth[b, 0].numpy() * scale, dg[b, 0].numpy() * scale
        lo, hi = 1.0 / 100.0, 1.0 / max(float(np.percentile(g[ok], 2)), 0.1)
        err = np.abs(d - g) / g
        img = (frames[b, ti].permute(1, 2, 0).numpy()[:, :, ::-1] * 255).clip(0, 255).astype(np.uint8)
        rows.append(np.concatenate([img, colorize(1 / d, None, lo, hi),
                                    colorize(1 / np.maximum(dgb, 1e-3), dg_valid[b, 0].numpy(), lo, hi),
                                    colorize(err, ok, 0.0, 0.5)], 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.concatenate(rows, 0)):
        raise OSError(f"could not write {path}")
    return path


def _common_seeds(rows: dict, a: str, b: str, seeds: list[int]) -> list[int]:
    """The seeds of ``seeds`` that rows ``a`` and ``b`` both have, in order."""
    return [s for s in seeds if s in rows.get(a, {}) and s in rows.get(b, {})]


def _diff(rows: dict, a: str, b: str, region: str, metric: str, seeds: list[int]) -> Interval | None:
    """Paired bootstrap of row a minus row b over test images (per image: the mean over the
    seeds both rows have)."""
    common = _common_seeds(rows, a, b, seeds)
    if not common:
        return None
    da = np.mean([rows[a][s]["per_image"][region][metric] for s in common], 0)
    db = np.mean([rows[b][s]["per_image"][region][metric] for s in common], 0)
    try:
        return paired_bootstrap(da, db)
    except ValueError:
        return None


def _iv(iv: Interval | None) -> dict | None:
    return None if iv is None else {"mean": iv.mean, "lo": iv.lo, "hi": iv.hi, "n": iv.n, "excludes_zero": iv.excludes_zero}


def claims(rows: dict, seeds: list[int]) -> dict:
    """The paper's three Table V claims, each judged by paired 95 % intervals (lower Abs Rel,
    SqRel, RMSE, RMSE log and higher delta1 are better). ``holds`` is None (not False) where the
    table lacks the rows that a claim needs (e.g. a table of baseline and full only)."""
    out: dict = {}
    per_metric = {m: _diff(rows, "full", "baseline", "all", m, seeds) for m in METRICS}
    better = {m: iv is not None and (iv.hi < 0 if m != "a1" else iv.lo > 0) for m, iv in per_metric.items()}
    holds1 = None if any(iv is None for iv in per_metric.values()) else all(better.values())
    out["full_beats_baseline_on_every_metric"] = {"holds": holds1,
                                                  "intervals": {m: _iv(v) for m, v in per_metric.items()}}
    cg = _diff(rows, "+CGDC", "+DPC", "all", "abs_rel", seeds)  # negative: CGDC's gain is the larger
    cb = _diff(rows, "+CGDC", "baseline", "all", "abs_rel", seeds)
    # a gain at all, and the larger one: +CGDC merely losing less than +DPC is not "the largest gain"
    out["cgdc_largest_single_gain"] = {"holds": None if cg is None or cb is None else bool(cg.hi < 0 and cb.hi < 0),
                                       "cgdc_minus_dpc": _iv(cg), "cgdc_vs_baseline": _iv(cb),
                                       "dpc_vs_baseline": _iv(_diff(rows, "+DPC", "baseline", "all", "abs_rel", seeds))}
    dyn = _diff(rows, "no BSCA", "full", "dynamic", "abs_rel", seeds)
    sta = _diff(rows, "no BSCA", "full", "static", "abs_rel", seeds)
    holds = None if dyn is None or sta is None else bool(dyn.lo > 0 and dyn.mean > sta.mean)
    out["removing_bsca_hurts_dynamic_most"] = {"holds": holds, "dynamic": _iv(dyn), "static": _iv(sta),
                                               "same_scores": _same_scores(rows, "no BSCA", "full", seeds)}
    return out


def claims_lines(c: dict) -> str:
    """:func:`claims` as a markdown list: each claim's verdict (holds / fails / not judged where a row is
    missing) and the intervals that decided it."""
    def ivs(iv: dict | None) -> str:
        return "-" if iv is None else f"{iv['mean']:+.4f} [{iv['lo']:+.4f}, {iv['hi']:+.4f}]"

    def verdict(holds) -> str:
        return "not judged (a row is missing)" if holds is None else ("holds" if holds else "fails")

    c1, c2, c3 = (c["full_beats_baseline_on_every_metric"], c["cgdc_largest_single_gain"],
                  c["removing_bsca_hurts_dynamic_most"])
    return "\n".join([
        f"1. full beats the baseline on every metric: **{verdict(c1['holds'])}** (full - baseline, full image: "
        + ", ".join(f"{m} {ivs(iv)}" for m, iv in c1["intervals"].items()) + ")",
        f"2. CGDC gives the largest single gain: **{verdict(c2['holds'])}** (+CGDC - +DPC {ivs(c2['cgdc_minus_dpc'])}; "
        f"+CGDC - baseline {ivs(c2['cgdc_vs_baseline'])}; +DPC - baseline {ivs(c2['dpc_vs_baseline'])})",
        f"3. removing BSCA hurts the dynamic regions most: **{verdict(c3['holds'])}** (no BSCA - full, dynamic "
        f"{ivs(c3['dynamic'])}, static {ivs(c3['static'])}" + ("; the two rows score every image alike"
                                                            if c3["same_scores"] else "") + ")",
    ]) + "\n"


def _same_scores(rows: dict, a: str, b: str, seeds: list[int]) -> bool | None:
    """True where rows ``a`` and ``b`` score every test image alike in every region and metric, for
    every seed both have: the two switch sets trained the same model (e.g. no BSCA and full with an
    oracle prior when L_b reaches only the FlowNet, which the oracle does not have). None where a row
    is missing."""
    common = _common_seeds(rows, a, b, seeds)
    if not common:
        return None
    return all(np.array_equal(np.asarray(rows[a][s]["per_image"][r][m]), np.asarray(rows[b][s]["per_image"][r][m]),
                              equal_nan=True)
               for s in common for r in rows[a][s]["per_image"] for m in rows[a][s]["per_image"][r])


def write_curve(curve: list[dict], path: Path) -> None:
    """The learning curve as CSV and as a PNG plot (OpenCV: no plotting dependency)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    keys = ["step", "abs_rel_all", "abs_rel_static", "a1_static"]
    keys += sorted({k for r in curve for k in r} - set(keys))  # extra columns (probes) after those
    path.with_suffix(".csv").write_text(",".join(keys) + "\n" + "".join(
        ",".join(f"{r.get(k, '')}" for k in keys) + "\n" for r in curve))
    W, H, m = 640, 360, 50
    img = np.full((H, W, 3), 255, np.uint8)
    steps = [r["step"] for r in curve] or [0]
    smax, ymax = max(max(steps), 1), 1.0
    cv2.rectangle(img, (m, m // 2), (W - m // 2, H - m), (0, 0, 0), 1)
    for y in (0.2, 0.4, 0.6, 0.8):
        py = int(H - m - y / ymax * (H - 1.5 * m))
        cv2.line(img, (m, py), (W - m // 2, py), (220, 220, 220), 1)
        cv2.putText(img, f"{y:.1f}", (8, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for key, colour in (("abs_rel_static", (200, 60, 0)), ("abs_rel_all", (0, 120, 220))):
        pts = np.array([[int(m + r["step"] / smax * (W - 1.5 * m)), int(H - m - min(r[key], ymax) / ymax * (H - 1.5 * m))]
                        for r in curve if np.isfinite(r.get(key, np.nan))], np.int32)
        if len(pts):
            cv2.polylines(img, [pts], False, colour, 2)
    cv2.putText(img, f"Abs Rel vs step (0..{smax}); blue: static, orange: full image", (m, H - 15),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    if not cv2.imwrite(str(path.with_suffix(".png")), img):
        raise OSError(f"could not write {path.with_suffix('.png')}")


def staged_table(family: str, rows: dict, seeds: list[int]) -> str:
    head = f"| {family}: row | seeds | region | " + " | ".join(METRICS) + " | Abs Rel vs baseline (95% CI) |\n"
    head += "|---|---|---|" + "---|" * (len(METRICS) + 1) + "\n"
    lines = []
    for row, by_seed in rows.items():
        ss = sorted(by_seed)
        for region in ("all", "static", "dynamic"):
            vals = {m: [by_seed[s]["regions"][region][m] for s in ss if region in by_seed[s]["regions"]] for m in METRICS}
            if not vals["abs_rel"]:
                continue
            cell = lambda v: f"{np.mean(v):.4f}" + (f" ±{np.std(v):.4f}" if len(v) > 1 else "")  # noqa: E731
            iv = _diff(rows, row, "baseline", region, "abs_rel", seeds) if row != "baseline" else None
            ci = "-" if iv is None else f"{iv.mean:+.4f} [{iv.lo:+.4f}, {iv.hi:+.4f}]"
            lines.append(f"| {row} | {','.join(map(str, ss))} | {region} | " + " | ".join(cell(vals[m]) for m in METRICS)
                         + f" | {ci} |")
    return head + "\n".join(lines) + "\n"


def main_staged(argv) -> int:
    ap = argparse.ArgumentParser(description="Staged Table V ablation (see the module docstring)")
    ap.add_argument("--protocol", choices=["staged"], default="staged")
    ap.add_argument("--data-root", default=None,
                    help="default: data_cache/synthetic, or data_cache/synthetic-tc<c> (generated if missing)")
    ap.add_argument("--texture-contrast", type=float, default=3.0,
                    help="the synthetic set's texture contrast (3: the measured baseline, docs/results.md section 3)")
    ap.add_argument("--families", nargs="+", choices=list(FAMILIES), default=["pcg"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--seeded-rows", nargs="*", default=["baseline", "full"],
                    help="rows run with every seed; the other rows use the first seed only")
    ap.add_argument("--rows", nargs="*", default=list(ROWS))
    ap.add_argument("--a-steps", type=int, default=2000)
    ap.add_argument("--a-epochs", type=int, default=8,
                    help="with --a-every 0: a Stage A curve point (and checkpoint) every a_steps / a_epochs steps")
    ap.add_argument("--a-every", type=int, default=100, help="a Stage A curve point every this many steps")
    ap.add_argument("--a-anneal", action=argparse.BooleanOptionalAction, default=False,
                    help="one cosine cycle of the lr over Stage A's whole run (lr_cycle_epochs = its epochs), so it "
                         "ends annealed; off: the 31-epoch cycles with warm restarts of OptimConfig")
    ap.add_argument("--stage-a-from", default=None, metavar="DIR",
                    help="a benchmarks/baseline.py run (its --out) of Stage A's exact configuration to start Stage A "
                         "from instead of from scratch (refused, with the differing fields, if it is another one)")
    ap.add_argument("--stage-a-seed", type=int, default=0,
                    help="the seed of the one Stage A that every seed's rows start from (the seeds then differ in "
                         "Stage B only)")
    ap.add_argument("--stage-a-per-seed", action="store_true",
                    help="one Stage A per seed instead (the spread then covers Stage A too; 3x Stage A's time)")
    ap.add_argument("--b-steps", type=int, default=200)
    ap.add_argument("--b-lr", type=float, default=1e-4,
                    help="Stage B's learning rate (the paper's 1e-4; every row gets the same; 0: --lr)")
    ap.add_argument("--b-anneal", action=argparse.BooleanOptionalAction, default=True,
                    help="Stage B's lr falls along one cosine cycle over its epochs (towards lr_min), as Stage "
                         "A's does with --a-anneal; off: Stage B starts a cycle it does not finish")
    # defaults: the baseline that learned (docs/results.md section 3)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--height", type=int, default=64, help="training/test resolution (0: the set's stored size)")
    ap.add_argument("--width", type=int, default=224)
    ap.add_argument("--clip", type=float, default=1.0, help="gradient-norm clipping in both stages")
    ap.add_argument("--pose-init-tz", type=float, default=-0.05,
                    help="Stage A's PoseNet(init_translation=[0, 0, tz])")
    ap.add_argument("--smoothness-weight", type=float, default=None,
                    help="the edge-aware smoothness weight of both stages (DCPIDepth's smoothness_weight; default: "
                         "the model's 1e-3); the same as --set smoothness_weight=W, which wins when both are given")
    ap.add_argument("--stride", type=int, default=1,
                    help="frame stride of both stages: the sources are t-stride and t+stride (and the CPG pair t, t+stride)")
    ap.add_argument("--train-scenes", type=int, default=None,
                    help=f"training scenes of the generated set (default {DEFAULT_SCENES}; its validation and test "
                         "scenes do not depend on it); with --data-root: the count that set must have")
    ap.add_argument("--prior", choices=["dis", "gt"], default="dis")
    ap.add_argument("--pose", choices=["net", "gt"], default="net",
                    help="gt: Stage B of every row (the baseline's too) uses the synthetic set's GT pose, at the scale "
                         "Stage A's PoseNet chose, instead of the PoseNet (a diagnostic: how far the PoseNet holds the "
                         "depth back); give it its own --results-dir")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--cpg-set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="DCPIDepth arguments for Stage B of the rows with the CPG stream only (e.g. the release's "
                         "routing: cgdc_grad=[depth,pose_tz] bsca_grad=[flow]); Stage A's key and the baseline row's "
                         "are unchanged, so a baseline record of the same Stage A can be reused. The other rows' "
                         "records get other keys: give them their own --results-dir")
    ap.add_argument("--budget-minutes", type=float, default=None,
                    help="stop cleanly before the next row, or at Stage A's next curve point, once this much time "
                         "has passed")
    ap.add_argument("--grids", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--diagnose", action="store_true",
                    help="also diagnose the CPG stream's inputs on Stage A's weights: D^G from the DIS or the GT "
                         "flow and the GT or the PoseNet's pose against GT depth, the pose error, DIS's error "
                         "(stageA-diagnosis-seed<n>.json beside the rows)")
    _add_workers_argument(ap)
    ap.add_argument("--cache-dir", default="data_cache/ablation", help="Stage A weights (large; not committed)")
    ap.add_argument("--results-dir", default="benchmarks/results/ablation_staged", help="one JSON per finished row")
    ap.add_argument("--out", default="benchmarks/results/ablation_staged.json")
    args = ap.parse_args(argv)
    args.height, args.width = args.height or None, args.width or None
    for r in args.rows:
        if r not in ROWS:
            raise SystemExit(f"--rows: unknown row {r!r}; choose from {list(ROWS)}")
    if "baseline" not in args.rows:
        raise SystemExit("--rows must include baseline (every interval is against it)")
    if args.stride < 1:
        raise SystemExit(f"--stride must be >= 1, got {args.stride}")
    if args.stride != 1 and args.prior == "gt":  # the stored GT flow is of the pair (t, t+1) only
        raise SystemExit(f"--prior gt needs --stride 1: the synthetic set stores the GT flow of (t, t+1), "
                         f"not of (t, t+{args.stride})")
    if args.stride != 1 and args.pose == "gt":  # poses_gt: offsets -1, 0, +1 only
        raise SystemExit(f"--pose gt needs --stride 1: the synthetic set's poses_gt are of the frames t-1 and t+1, "
                         f"not t-{args.stride} and t+{args.stride}")
    given = _parse_set(args.set)  # validates --set before anything runs
    _parse_set(args.cpg_set)
    if args.smoothness_weight is not None and "smoothness_weight" not in given:
        # through --set, so that both stages' keys are those of the --set form
        args.set = [*args.set, f"smoothness_weight={json.dumps(args.smoothness_weight)}"]
    budget, t0 = Budget(args.budget_minutes), time.perf_counter()
    args.data_root = str(_baseline().ensure_data(argparse.Namespace(data_root=args.data_root, family="pcg",
                                                                     texture_contrast=args.texture_contrast,
                                                                     train_scenes=args.train_scenes)))
    data_fp = _data_fingerprint(args.data_root)
    cache_dir, results_dir = Path(args.cache_dir), Path(args.results_dir)
    report: dict = {"args": vars(args), "families": {}, "complete": True}
    stopped = None
    for family in args.families:
        dm = SyntheticDataModule(args.data_root, batch_size=args.batch_size, num_workers=args.workers, height=args.height,
                                 width=args.width, stride=args.stride,
                                 pseudo_depth="leres_depth" if FAMILIES[family].get("normal_weight") else None)
        # the family's inputs (pcg+normal: the pseudo depth), as its Stage A prepares them
        _baseline().ensure_data(argparse.Namespace(data_root=args.data_root, family=family,
                                                   texture_contrast=args.texture_contrast,
                                                   train_scenes=args.train_scenes))
        dm.prepare_data()
        dm.setup("fit")
        dm.setup("test")
        fam: dict = {"stage_a": {}, "rows": {}}
        report["families"][family] = fam
        for seed in args.seeds:
            a_seed = seed if args.stage_a_per_seed else args.stage_a_seed
            a_cfg = stage_a_config(args, family, a_seed, data_fp, per_epoch=len(dm.train_dataloader()))
            a_key = config_key(a_cfg)
            for row in args.rows:
                if seed != args.seeds[0] and row not in args.seeded_rows:
                    continue
                path = results_dir / family / f"{row.replace(' ', '_')}-seed{seed}.json"
                done = _load_done(path, config_key(row_config(args, family, row, seed, a_key)))
                if done is None:
                    if budget.exhausted():
                        stopped = f"{family} / {row} / seed {seed}"
                        break
                    if a_seed not in fam["stage_a"]:
                        stopped = _ensure_stage_a(args, fam, family, a_seed, a_cfg, a_key, cache_dir, budget)
                        if stopped:
                            break
                        if budget.exhausted():
                            stopped = f"{family} / {row} / seed {seed}"
                            break
                    done = run_row(args, dm, family, row, seed, a_key, cache_dir)
                    _write_json(path, done)  # at once: a rerun skips it
                    a = done["regions"]["static"]["abs_rel"]
                    print(f"[{family} {row} seed {seed}] {done['wall_s']:.0f}s static Abs Rel {a:.4f}", flush=True)
                else:
                    print(f"[{family} {row} seed {seed}] done earlier ({path})", flush=True)
                fam["rows"].setdefault(row, {})[seed] = done
            if not stopped:
                stopped = _stage_a_diagnosis(args, dm, fam, family, a_seed, a_cfg, a_key, cache_dir, results_dir, budget)
            if a_seed not in fam["stage_a"] and a_seed not in fam.get("stage_a_partial", {}):
                # the cache (weights, not committed) may be gone while the rows are done: the
                # record kept beside the rows still gives the report Stage A's curve and wall time
                # (also when the budget stopped this seed's rows: its Stage A has finished)
                rec = (_load_done(cache_dir / f"stageA-{a_key}.json", a_key)
                       or _load_done(results_dir / family / f"stageA-seed{a_seed}.json", a_key))
                if rec is not None:
                    fam["stage_a"][a_seed] = rec
            if stopped:
                break
        for seed, rec in fam["stage_a"].items():
            _write_json(results_dir / family / f"stageA-seed{seed}.json", rec)
            write_curve(rec["curve"], results_dir / family / f"stageA-curve-seed{seed}")
        for seed, curve in fam.get("stage_a_partial", {}).items():
            if curve:
                write_curve(curve, results_dir / family / f"stageA-curve-seed{seed}-partial")
        # what the family's table cost, whichever run made each part (a rerun that skips finished
        # rows still reports the whole): Stage A's training and every finished row's Stage B
        a_wall = sum(float(rec.get("wall_s", 0.0)) for rec in fam["stage_a"].values())
        b_wall = sum(float(rec["wall_s"]) for by_seed in fam["rows"].values() for rec in by_seed.values())
        fam["wall_s"] = {"stage_a": a_wall, "rows": b_wall, "total": a_wall + b_wall,
                         "n_rows": sum(len(by_seed) for by_seed in fam["rows"].values())}
        fam["claims"] = claims(fam["rows"], args.seeds)
        fam["table"] = staged_table(family, fam["rows"], args.seeds) + "\n" + claims_lines(fam["claims"])
        fam["args"] = dict(vars(args))  # each family's own command (a report may merge several runs)
        fam["complete"] = not stopped
        print(fam["table"], flush=True)
        if stopped:
            break
    if stopped:
        report["complete"] = False
        report["stopped_before"] = stopped
        print(f"budget of {args.budget_minutes} min reached: stopped before {stopped}. Finished rows are in "
              f"{results_dir}; rerun the same command to continue.", flush=True)
    report["wall_s_this_run"] = time.perf_counter() - t0
    slim = json.loads(json.dumps(report, default=float))
    for fam in slim["families"].values():  # per-image scores stay in the per-row files
        for by_seed in fam["rows"].values():
            for rec in by_seed.values():
                rec.pop("per_image", None)
    _merge_earlier_families(slim, Path(args.out))
    _write_json(Path(args.out), slim)
    return 0


def _ensure_stage_a(args, fam: dict, family: str, a_seed: int, a_cfg: dict, a_key: str, cache_dir: Path,
                    budget: Budget) -> str | None:
    """Stage A of ``a_seed`` (cached or trained) into ``fam["stage_a"]``. When the budget stopped it
    at a curve point (a rerun resumes it), its curve so far goes into ``fam["stage_a_partial"]``, for
    the report and beside the rows (the cache is not kept), and what stopped is returned."""
    rec = run_stage_a(args, family, a_seed, a_cfg, a_key, cache_dir, budget)
    if rec is None:
        fam["stage_a_partial"] = {a_seed: _baseline().read_curve(cache_dir / f"stageA-{a_key}")}
        return f"{family} / stage A / seed {a_seed}"
    fam["stage_a"][a_seed] = rec
    return None


def _stage_a_diagnosis(args, dm, fam: dict, family: str, a_seed: int, a_cfg: dict, a_key: str, cache_dir: Path,
                       results_dir: Path, budget: Budget) -> str | None:
    """With ``--diagnose``: :func:`diagnose_weights` on Stage A's weights (trained first if the
    cache lacks them), written beside the rows at once; without it, an earlier diagnosis of the
    same Stage A is only read back into the report. Returns what the budget stopped, if anything."""
    if a_seed in fam.get("stage_a_diagnosis", {}):
        return None
    path = results_dir / family / f"stageA-diagnosis-seed{a_seed}.json"
    done = _load_done(path, a_key)
    if done is None and getattr(args, "diagnose", False):
        if budget.exhausted():
            return f"{family} / stage A diagnosis / seed {a_seed}"
        if a_seed not in fam["stage_a"]:
            stopped = _ensure_stage_a(args, fam, family, a_seed, a_cfg, a_key, cache_dir, budget)
            if stopped:
                return stopped
        t0 = time.perf_counter()
        model = build(ROWS["baseline"], a_seed, {**FAMILIES[family], **_parse_set(args.set)}, prior="none")
        load_stage_a(model, cache_dir / f"stageA-{a_key}.pt")
        diag = diagnose_weights(model, dm)
        done = {"key": a_key, "diagnosis": diag, "table": diagnosis_table(diag), "wall_s": time.perf_counter() - t0}
        _write_json(path, done)
        print(f"[{family} stage A seed {a_seed}] diagnosis ({done['wall_s']:.0f}s):\n{done['table']}", flush=True)
    if done is not None:
        fam.setdefault("stage_a_diagnosis", {})[a_seed] = done
    return None


def _merge_earlier_families(report: dict, out: Path) -> None:
    """Keep the families of an earlier report at ``out`` that this run did not touch (each with
    the ``args`` of the run that made it), so that families run by separate commands, e.g. with
    different Stage A budgets, share one report. A family this run finished replaces its old
    entry. One the budget stopped does not replace a complete earlier entry (a partial table would
    hide a finished one): the earlier entry stays in ``families`` and this run's partial one goes
    to ``in_progress``, until a run finishes it."""
    if not out.exists():
        return
    try:
        old = json.loads(out.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"{out}: not a JSON report ({e}); move it away or give another --out") from e
    old_families = old.get("families", {})
    in_progress = {name: fam for name, fam in old.get("in_progress", {}).items() if name not in report["families"]}
    for name in list(report["families"]):
        prev = old_families.get(name)
        if not report["families"][name]["complete"] and prev is not None and prev.get("complete", False):
            in_progress[name] = report["families"].pop(name)
    kept = []
    for name, fam in old_families.items():
        if name in report["families"]:
            continue
        fam.setdefault("args", old.get("args"))
        fam.setdefault("complete", bool(old.get("complete", False)))
        report["families"][name] = fam
        kept.append(name)
    if in_progress:
        report["in_progress"] = in_progress
    if kept:
        report["kept_from_earlier_runs"] = kept
        report["complete"] = (bool(report["complete"]) and not in_progress
                              and all(report["families"][n]["complete"] for n in kept))


def scratch_row_config(args, row: str, overrides: dict, data_fp: str) -> dict:
    """Everything a from-scratch row depends on (its record's key is a hash of this): the row's
    switches, the budget, the prior, ``--set`` and the data, and every ``DCPIDepth`` setting's
    current default, so that a record made before a default changed is not taken for a finished
    row of today's defaults."""
    return {"protocol": "scratch", "row": row, "switches": ROWS[row], "seed": args.seed, "steps": args.steps,
            "epochs": args.epochs, "batch_size": args.batch_size, "prior": args.prior, "overrides": overrides,
            "data": data_fp, "defaults": DCPIDepth.setting_defaults()}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--protocol", choices=["scratch", "staged"], default="scratch")
    if pre.parse_known_args(argv)[0].protocol == "staged":  # also --protocol=staged
        return main_staged(argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--protocol", choices=["scratch", "staged"], default="scratch",
                    help="scratch: every row from random weights; staged: see main_staged")
    ap.add_argument("--data-root", default="data_cache/synthetic")
    ap.add_argument("--steps", type=int, default=400, help="training steps per row")
    ap.add_argument("--epochs", type=int, default=8, help="the step budget is split into this many epochs "
                    "(warm-up = first epoch, DPC from 2/3 of them)")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", nargs="*", default=list(ROWS))
    ap.add_argument("--diagnose", action="store_true")
    _add_workers_argument(ap)
    ap.add_argument("--prior", choices=["dis", "gt"], default="dis",
                    help="the CPG prior: the DIS flow with its refiner, or the GT flow (oracle)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="DCPIDepth arguments for every row, e.g. derotation=homography")
    ap.add_argument("--out", default="benchmarks/results/ablation.md")
    ap.add_argument("--results-dir", default=None,
                    help="one JSON per finished row, skipped by a rerun of the same configuration "
                         "(default: beside --out, <its stem>_rows/)")
    ap.add_argument("--budget-minutes", type=float, default=None,
                    help="stop cleanly between rows once this wall time is spent (a rerun goes on)")
    args = ap.parse_args(argv)
    if args.results_dir is None:
        args.results_dir = str(Path(args.out).with_name(Path(args.out).stem + "_rows"))
    overrides = _parse_set(args.set)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    dm = SyntheticDataModule(args.data_root, batch_size=args.batch_size, num_workers=args.workers)
    dm.prepare_data()
    dm.setup("fit")
    dm.setup("test")
    per_epoch = max(1, args.steps // args.epochs)
    available = len(dm.train_dataloader())
    if per_epoch > available:  # Lightning would cut each epoch at the data's end: fewer steps, silently
        raise SystemExit(f"--steps {args.steps} / --epochs {args.epochs} = {per_epoch} batches per epoch, but the "
                         f"training split of {args.data_root} has {available} batches of {args.batch_size}; "
                         f"raise --epochs to at least {_epochs_for(args.steps, available)}")
    by_row: dict = {}  # row -> {seed: its record}; the tables, timings and schedules come from it
    budget, data_fp, kept = Budget(args.budget_minutes), _data_fingerprint(args.data_root), []
    for row in args.rows:
        cfg = scratch_row_config(args, row, overrides, data_fp)
        path = Path(args.results_dir) / f"{row.replace(' ', '_')}-seed{args.seed}.json"
        rec = _load_done(path, config_key(cfg))
        if rec is not None:
            kept.append(row)
            print(f"[{row}] kept from {path} ({rec['wall_s']:.0f}s when it ran)", flush=True)
        elif budget.exhausted():
            print(f"[{row}] not run: --budget-minutes {args.budget_minutes:g} spent; rerun to go on", flush=True)
            continue
        else:
            t0 = time.perf_counter()
            model = build(ROWS[row], args.seed, overrides, args.prior)
            log = ScheduleLog()
            callbacks = [log, OracleFeed()] if args.prior == "gt" else [log]
            trainer = L.Trainer(accelerator="cpu", devices=1, max_epochs=args.epochs, limit_train_batches=per_epoch,
                                limit_val_batches=0, logger=False, enable_checkpointing=False, callbacks=callbacks,
                                enable_progress_bar=False, enable_model_summary=False, deterministic=False)
            trainer.fit(model, datamodule=dm)
            rec = {"key": config_key(cfg), "config": cfg, **evaluate(model, dm, per_image=True), "schedule": log.epochs,
                   "wall_s": time.perf_counter() - t0}
            _write_json(path, rec)  # at once: an interrupted run keeps its finished rows
        by_row[row] = {args.seed: rec}
        print(f"[{row}] {rec['wall_s']:.0f}s  abs_rel {rec['regions']['all']['abs_rel']:.4f}", flush=True)
    missing = [r for r in args.rows if r not in by_row]
    if missing:  # the budget stopped the run: no partial table under --out
        print(f"not finished: {', '.join(missing)}; the finished rows are in {args.results_dir}", flush=True)
        return 0
    results = {row: {"regions": by_seed[args.seed]["regions"]} for row, by_seed in by_row.items()}
    timings = {row: by_seed[args.seed]["wall_s"] for row, by_seed in by_row.items()}
    schedules = {row: by_seed[args.seed]["schedule"] for row, by_seed in by_row.items()}
    prior = "GT flow as the prior (oracle)" if args.prior == "gt" else "DIS prior + refiner"
    md = (f"Synthetic ablation (Table V style): ResNet18 + PoseNet from scratch, {prior}, "
          f"{per_epoch * args.epochs} steps x batch {args.batch_size}, {args.epochs} epochs "
          f"(CPG off in epoch 0, DPC from epoch {dpc_start_epoch(args.epochs)}), seed {args.seed}"
          + (f", overrides {overrides}" if overrides else "") + ".\n\n")
    judged = claims(by_row, [args.seed])
    md += ("Each row, and its Abs Rel against the baseline paired over the test images (95% bootstrap interval of "
           "the difference), and the paper's three claims judged on them:\n\n" + staged_table("scratch", by_row, [args.seed])
           + "\n" + claims_lines(judged))
    if args.diagnose:
        diag = diagnose(dm)
        md += "\nCPG input diagnostics (validation scenes, GT pose, static pixels):\n\n" + "\n".join(
            f"- {k}: {v:.4f}" for k, v in diag.items()) + "\n"
    for row, epochs in schedules.items():
        md += f"\nLoss schedule, {row} (epoch means of the training losses):\n\n" + schedule_table(epochs)
    md += "\nWall time per row (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()) + (
        f" (kept from earlier runs: {', '.join(kept)})" if kept else "") + "\n"
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    (out.with_suffix(".json")).write_text(json.dumps({"results": results, "timings": timings, "schedules": schedules,
                                                     "kept_from_earlier_runs": kept, "claims": judged,
                                                     "diagnostics": diag if args.diagnose else None, "args": vars(args)},
                                                     indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
