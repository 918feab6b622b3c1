"""Learning curves of resumable runs, and the pictures of a run.

:func:`train_curve` trains a unit (:mod:`dcpi.experiments.runs`) for a number of steps and every
``every`` steps scores the test scenes, probes the run (the predicted translation's norm against
the GT one, the disparity's spread: a collapsed network predicts one depth), appends the point to
``<out>/curve.jsonl`` and saves a resumable ``<out>/last.ckpt``: a rerun continues from it, and a
budget stops it cleanly at a curve point.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import lightning as L
import numpy as np
import torch

from dcpi.experiments.diagnostics import evaluate
from dcpi.experiments.oracles import OracleFeed, pair_indices, uses_oracle
from dcpi.experiments.records import Budget, write_json
from dcpi.experiments.runs import Plan, key_config
from dcpi.vis import write_curve


class CurvePoints(L.Callback):
    """Every ``every`` steps (and at the last): score the test scenes, probe the run, save
    ``last.ckpt`` and append the point (in that order: a point on disk always has its checkpoint)."""

    def __init__(self, test_loader, every: int, out: Path, budget: Budget, t_before: float = 0.0) -> None:
        self.test_loader, self.every, self.out, self.budget, self.t_before = test_loader, every, Path(out), budget, t_before
        self.t0 = time.perf_counter()
        self.stopped = False

    @torch.no_grad()
    def probe(self, pm, batch) -> dict:
        ti, si = pair_indices(batch)
        was = pm.training
        pm.eval()
        T = pm.pose_net.pose(batch["frames"][:, ti], batch["frames"][:, si], 1)
        disp = pm.depth_net(batch["frames"][:, ti])[0]
        pm.train(was)
        rec = {"t_pred": T[:, :3, 3].norm(dim=1).mean().item(), "disp_cv": (disp.std() / disp.mean().clamp_min(1e-12)).item()}
        if "pose_gt" in batch:
            rec["t_gt"] = batch["pose_gt"][:, :3, 3].norm(dim=1).mean().item()
        return rec

    def on_train_batch_end(self, trainer, pm, outputs, batch, batch_idx) -> None:
        step = int(trainer.global_step)
        if step % self.every and step != trainer.max_steps:
            return
        r = evaluate(pm, self.test_loader)["regions"]
        rec = {"step": step, "abs_rel_all": r["all"]["abs_rel"], "abs_rel_static": r["static"]["abs_rel"],
               "a1_static": r["static"]["a1"], "abs_rel_dynamic": r.get("dynamic", {}).get("abs_rel", float("nan")),
               "loss": float(outputs["loss"]) if isinstance(outputs, dict) else float(outputs),
               "wall_s": self.t_before + time.perf_counter() - self.t0, **self.probe(pm, batch)}
        trainer.save_checkpoint(self.out / "last.ckpt.tmp")
        (self.out / "last.ckpt.tmp").replace(self.out / "last.ckpt")
        with open(self.out / "curve.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(f"step {step}: static Abs Rel {rec['abs_rel_static']:.4f} delta1 {rec['a1_static']:.3f} "
              f"(t {rec['t_pred']:.4f}, disp cv {rec['disp_cv']:.2f}, {rec['wall_s']:.0f} s)", flush=True)
        if self.budget.exhausted() and step < trainer.max_steps:
            self.stopped = True
            trainer.should_stop = True


def read_curve(out: Path, upto: int | None = None) -> list[dict]:
    """The points of ``<out>/curve.jsonl`` (up to step ``upto``)."""
    path = Path(out) / "curve.jsonl"
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if upto is None or r["step"] <= upto]


def train_curve(plan: Plan, out: Path, every: int, budget: Budget | None = None) -> dict:
    """Train (or resume) the planned unit (:func:`dcpi.experiments.runs.plan_steps`) with a curve
    point every ``every`` steps in ``out``. ``out/config.json`` records the unit's resolved config
    but for its length (``trainer.max_steps`` / ``max_epochs``: a rerun with more steps continues
    the run); a folder of another config is refused (naming it). Returns ``{"rows": curve points, "stopped":
    whether the budget stopped it, "config": the resolved config}``; the weights are ``out/last.ckpt``."""
    out = Path(out)
    unit = plan.build()
    steps = int(unit.trainer.max_steps)
    cfg = key_config(unit.config)
    if cfg != plan.key_config:
        raise RuntimeError("train_curve: the unit built differs from its plan's key config")
    # the folder's run: its config but for how far it goes (a rerun with more steps continues it)
    run_cfg = json.loads(json.dumps(cfg))
    for k in ("max_steps", "max_epochs"):
        run_cfg["trainer"].pop(k, None)
    cfg_path = out / "config.json"
    if cfg_path.exists() and json.loads(cfg_path.read_text()) != run_cfg:
        raise ValueError(f"{cfg_path} records another configuration; use another output folder (or remove it)")
    write_json(cfg_path, run_cfg)
    ckpt = out / "last.ckpt"
    resume = str(ckpt) if ckpt.exists() else None
    # mmap: only the step is read here (the Trainer loads the checkpoint itself)
    done = torch.load(ckpt, map_location="cpu", weights_only=True, mmap=True)["global_step"] if resume else 0
    rows = read_curve(out, upto=done)
    (out / "curve.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))  # drop points past the checkpoint
    stopped = False
    if done >= steps:
        print(f"{out}: already at step {done} >= {steps}", flush=True)
    else:
        if resume:
            print(f"resuming from {ckpt} (step {done})", flush=True)
        dm = unit.datamodule
        dm.setup("test")
        points = CurvePoints(dm.test_dataloader(), every, out, budget or Budget(None), rows[-1]["wall_s"] if rows else 0.0)
        unit.trainer.callbacks.append(points)
        if uses_oracle(unit.model):
            unit.trainer.callbacks.append(OracleFeed())
        unit.trainer.fit(unit.model, datamodule=dm, ckpt_path=resume)
        stopped = points.stopped
        rows = read_curve(out)
    write_curve(rows, out / "curve")
    return {"rows": rows, "stopped": stopped, "config": cfg}


@torch.no_grad()
def save_row_grid(model, loader, path: Path, n: int = 3) -> Path:
    """For ``n`` frames of ``loader``'s first batch: image | predicted depth | D^G (eq. 6, from the
    model's flow, or DIS for a model without one, and its pose) | |D - D_gt| / D_gt."""
    import cv2

    from dcpi import geometry as geo
    from dcpi.eval.report import colorize
    from dcpi.experiments.oracles import OracleFlow, OraclePose
    from dcpi.models import create_flow_net

    was = model.training
    model.eval()
    flow_net = model.flow_net if model.flow_net is not None else create_flow_net("opencv_dis", refine=False)
    batch = next(iter(loader))
    frames, K, gt = batch["frames"][:n], batch["K"][:n], batch["depth_gt"][:n]
    if isinstance(flow_net, OracleFlow):
        flow_net.flow = batch["flow_gt"][:n]
    if isinstance(model.pose_net, OraclePose):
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
        img = (frames[b, ti].permute(1, 2, 0).numpy()[:, :, ::-1] * 255).clip(0, 255).astype(np.uint8)
        rows.append(np.concatenate([img, colorize(1 / d, None, lo, hi),
                                    colorize(1 / np.maximum(dgb, 1e-3), dg_valid[b, 0].numpy(), lo, hi),
                                    colorize(np.abs(d - g) / g, ok, 0.0, 0.5)], 1))
    model.train(was)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.concatenate(rows, 0)):
        raise OSError(f"could not write {path}")
    return path
