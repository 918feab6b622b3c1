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
written to ``--out``. ``--diagnose`` also reports the quality of the CPG stream's inputs:
the AbsRel of depth triangulated from the DIS prior and the GT pose against GT depth, on static
pixels, and the valid fractions of the triangulation mask.

    python benchmarks/ablation.py --steps 400 --out benchmarks/results/ablation.md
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


def build(switches: dict, seed: int) -> DCPIDepth:
    L.seed_everything(seed, workers=True)
    return DCPIDepth(create_depth_net("resnet18", pretrained=False), PoseNet(pretrained=False),
                     create_flow_net("opencv_dis", refine=True), log_images_every_n_steps=0, **switches)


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
    """Quality of the CPG inputs on the training scenes, from the DIS prior and GT pose."""
    from dcpi import geometry as geo

    flow_net = create_flow_net("opencv_dis", refine=False)
    rel_static, frac_valid, epe = [], [], []
    loader = dm.val_dataloader() or dm.train_dataloader()
    for i, batch in enumerate(loader):
        if i >= max_batches or "flow_gt" not in batch:
            break
        ti, si = 0, list(batch["frame_ids"][0].tolist()).index(1)
        f = flow_net(batch["frames"][:, ti], batch["frames"][:, si])
        d, valid = geo.triangulate_depth(f, batch["K"], batch["pose_gt"])
        gt = batch["depth_gt"]
        static = (~batch["dynamic_mask"].bool()) & (gt < 100)
        m = valid & static
        rel_static.append(((d - gt).abs() / gt)[m].median().item() if m.any() else float("nan"))
        frac_valid.append(valid[static].float().mean().item())
        epe.append((f - batch["flow_gt"]).norm(dim=1, keepdim=True)[static].median().item())
    return {"triangulated_absrel_static_median": float(np.nanmean(rel_static)),
            "triangulation_valid_fraction_static": float(np.mean(frac_valid)),
            "dis_median_epe_static_px": float(np.mean(epe))}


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
    ap.add_argument("--out", default="benchmarks/results/ablation.md")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    dm = SyntheticDataModule(args.data_root, batch_size=args.batch_size, num_workers=1)
    dm.prepare_data()
    dm.setup("fit")
    dm.setup("test")
    per_epoch = max(1, args.steps // args.epochs)
    results, timings = {}, {}
    for row in args.rows:
        t0 = time.perf_counter()
        model = build(ROWS[row], args.seed)
        trainer = L.Trainer(accelerator="cpu", devices=1, max_epochs=args.epochs, limit_train_batches=per_epoch,
                            limit_val_batches=0, logger=False, enable_checkpointing=False,
                            enable_progress_bar=False, enable_model_summary=False, deterministic=False)
        trainer.fit(model, datamodule=dm)
        results[row] = evaluate(model, dm)
        timings[row] = time.perf_counter() - t0
        a = results[row]["regions"]["all"]
        print(f"[{row}] {timings[row]:.0f}s  abs_rel {a['abs_rel']:.4f}", flush=True)
    md = (f"Synthetic ablation (Table V style): ResNet18 + PoseNet from scratch, DIS prior + refiner, "
          f"{per_epoch * args.epochs} steps x batch {args.batch_size}, {args.epochs} epochs "
          f"(CPG off in epoch 0, DPC from epoch {int(2 / 3 * args.epochs)}), seed {args.seed}.\n\n" + table(results))
    if args.diagnose:
        diag = diagnose(dm)
        md += "\nCPG input diagnostics (DIS prior, GT pose, static pixels):\n\n" + "\n".join(
            f"- {k}: {v:.4f}" for k, v in diag.items()) + "\n"
    md += "\nWall time per row (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()) + "\n"
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    (out.with_suffix(".json")).write_text(json.dumps({"results": results, "timings": timings, "args": vars(args)},
                                                     indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
