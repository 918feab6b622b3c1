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
and DPC were on and the epoch means of the loss terms and valid-mask fractions.

``--diagnose`` reports the quality of the CPG stream's inputs on the validation scenes: depth
triangulated from a flow (the DIS prior, and the GT flow as a control) and the GT pose, against
GT depth on static pixels (median and mean AbsRel, the fraction within 10%), with both
triangulation methods, and the valid fraction of the triangulation mask.

``--set key=value`` overrides a ``DCPIDepth`` argument in every row (e.g.
``--set derotation=homography``), for variants of the method. ``--prior gt`` replaces the DIS
prior by the synthetic set's GT flow (an oracle FlowNet, which BSCA cannot train): it separates
what the CPG losses can do from what a given prior lets them do.

    python benchmarks/ablation.py --steps 400 --diagnose --out benchmarks/results/ablation.md
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch

from dcpi.data import SyntheticDataModule
from dcpi.eval.evaluate import DepthEvaluator
from dcpi.models import PoseNet, create_depth_net, create_flow_net
from dcpi.models.common import disp_to_depth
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


class OracleFeed(L.Callback):
    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        pl_module.flow_net.flow = batch["flow_gt"]


def build(switches: dict, seed: int, overrides: dict | None = None, prior: str = "dis") -> DCPIDepth:
    L.seed_everything(seed, workers=True)
    # in this order (depth, pose, flow) the initial weights do not depend on the prior
    depth_net, pose_net = create_depth_net("resnet18", pretrained=False), PoseNet(pretrained=False)
    flow_net = OracleFlow() if prior == "gt" else create_flow_net("opencv_dis", refine=True)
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

    params = inspect.signature(DCPIDepth.__init__).parameters
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or key not in params:
            raise SystemExit(f"--set {item!r}: expected key=value with key a DCPIDepth argument")
        out[key] = yaml.safe_load(val)
    return out


@torch.no_grad()
def evaluate(model: DCPIDepth, dm: SyntheticDataModule) -> dict:
    model.eval()
    ev = DepthEvaluator("synthetic", pred_kind="disp")
    for batch in dm.test_dataloader():
        disp = model.depth_net(batch["image"])[0]
        scaled, _ = disp_to_depth(disp, model.hparams.min_depth, model.hparams.max_depth)
        ev.update(scaled, batch)
    return ev.compute()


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
                acc.setdefault(f"{tag}_within10pct_static", []).append((rel < 0.1).float().mean().item() if m.any() else float("nan"))
                acc.setdefault(f"{tag}_valid_fraction_static", []).append(valid[static].float().mean().item())
    return {k: float(np.nanmean(v)) for k, v in acc.items()}


def table(results: dict) -> str:
    head = "| row | region | " + " | ".join(METRICS) + " |\n|---|---|" + "---|" * len(METRICS) + "\n"
    lines = []
    for row, res in results.items():
        for region in ("all", "static", "dynamic"):
            r = res["regions"].get(region)
            if r:
                lines.append(f"| {row} | {region} | " + " | ".join(f"{r[m]:.4f}" for m in METRICS) + " |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default="data_cache/synthetic")
    ap.add_argument("--steps", type=int, default=400, help="training steps per row")
    ap.add_argument("--epochs", type=int, default=8, help="the step budget is split into this many epochs "
                    "(warm-up = first epoch, DPC from 2/3 of them)")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", nargs="*", default=list(ROWS))
    ap.add_argument("--diagnose", action="store_true")
    ap.add_argument("--prior", choices=["dis", "gt"], default="dis",
                    help="the CPG prior: the DIS flow with its refiner, or the GT flow (oracle)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="DCPIDepth arguments for every row, e.g. derotation=homography")
    ap.add_argument("--out", default="benchmarks/results/ablation.md")
    args = ap.parse_args(argv)
    overrides = _parse_set(args.set)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    dm = SyntheticDataModule(args.data_root, batch_size=args.batch_size, num_workers=1)
    dm.prepare_data()
    dm.setup("fit")
    dm.setup("test")
    per_epoch = max(1, args.steps // args.epochs)
    results, timings, schedules = {}, {}, {}
    for row in args.rows:
        t0 = time.perf_counter()
        model = build(ROWS[row], args.seed, overrides, args.prior)
        log = ScheduleLog()
        callbacks = [log, OracleFeed()] if args.prior == "gt" else [log]
        trainer = L.Trainer(accelerator="cpu", devices=1, max_epochs=args.epochs, limit_train_batches=per_epoch,
                            limit_val_batches=0, logger=False, enable_checkpointing=False, callbacks=callbacks,
                            enable_progress_bar=False, enable_model_summary=False, deterministic=False)
        trainer.fit(model, datamodule=dm)
        results[row] = evaluate(model, dm)
        timings[row] = time.perf_counter() - t0
        schedules[row] = log.epochs
        a = results[row]["regions"]["all"]
        print(f"[{row}] {timings[row]:.0f}s  abs_rel {a['abs_rel']:.4f}", flush=True)
    prior = "GT flow as the prior (oracle)" if args.prior == "gt" else "DIS prior + refiner"
    md = (f"Synthetic ablation (Table V style): ResNet18 + PoseNet from scratch, {prior}, "
          f"{per_epoch * args.epochs} steps x batch {args.batch_size}, {args.epochs} epochs "
          f"(CPG off in epoch 0, DPC from epoch {int(2 / 3 * args.epochs)}), seed {args.seed}"
          + (f", overrides {overrides}" if overrides else "") + ".\n\n" + table(results))
    if args.diagnose:
        diag = diagnose(dm)
        md += "\nCPG input diagnostics (validation scenes, GT pose, static pixels):\n\n" + "\n".join(
            f"- {k}: {v:.4f}" for k, v in diag.items()) + "\n"
    for row, epochs in schedules.items():
        md += f"\nLoss schedule, {row} (epoch means of the training losses):\n\n" + schedule_table(epochs)
    md += "\nWall time per row (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()) + "\n"
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    (out.with_suffix(".json")).write_text(json.dumps({"results": results, "timings": timings, "schedules": schedules,
                                                     "diagnostics": diag if args.diagnose else None, "args": vars(args)},
                                                     indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
