"""Does the PCG-only baseline learn? Its learning curve on the synthetic test scenes (issue #14).

Trains the ResNet18 DepthNet + PoseNet without ImageNet weights on the PCG stream only (the
``pcg`` family: Monodepth2's photometric loss, auto-mask and smoothness; ``pcg+normal`` adds the
SC-DepthV3-style normal loss on the synthetic pseudo depth, the paper's Table V baseline), and
every ``--every`` steps scores the test scenes (median scaling; full image, static and dynamic
regions) and probes the run: the predicted translation against the GT one (the scale the network
has chosen) and the spread of the disparity (a collapsed network predicts one depth).

The levers of issue #14 are flags: resolution, batch, learning rate, gradient clipping, the pose
initialisation (``--pose-init-tz``: ``PoseNet(init_translation=[0, 0, tz])``) and the synthetic
set itself (``--texture-contrast``: a set generated with stronger textures, under
``data_cache/synthetic-tc<c>`` unless ``--data-root`` is given).

Each curve point is appended to ``<out>/curve.jsonl`` at once, with a resumable checkpoint
(``<out>/last.ckpt``, optimizer and loop state included): a rerun of the same command continues
from it, and ``--budget-minutes`` stops cleanly at the next curve point. At the end (and at every
stop) ``curve.csv`` / ``curve.png`` are written.

    python benchmarks/baseline.py --texture-contrast 3 --height 64 --width 224 --batch-size 8 \\
        --lr 3e-4 --clip 1 --pose-init-tz -0.05 --steps 2000 --every 100 --out benchmarks/results/baseline/tc3
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import lightning as L
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ablation as ab  # noqa: E402  (the benchmark's build / evaluate / write_curve)

from dcpi.data import SyntheticDataModule  # noqa: E402
from dcpi.data.synthetic import DEFAULT_SCENES  # noqa: E402


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default=None, help="default: data_cache/synthetic (or -tc<c>)")
    ap.add_argument("--texture-contrast", type=float, default=1.0)
    ap.add_argument("--train-scenes", type=int, default=None,
                    help=f"training scenes of the generated set (default {DEFAULT_SCENES}; its validation and test "
                         "scenes do not depend on it); with --data-root: the count that set must have")
    ap.add_argument("--family", choices=list(ab.FAMILIES), default="pcg")
    ap.add_argument("--height", type=int, default=None, help="training/test resolution (default: stored)")
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--clip", type=float, default=None, help="gradient-norm clipping (Lightning's gradient_clip_val)")
    ap.add_argument("--pose-init-tz", type=float, default=None, help="PoseNet(init_translation=[0, 0, tz])")
    ap.add_argument("--stride", type=int, default=1,
                    help="frame stride: the sources are t-stride and t+stride (the parallax of far points grows with it)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--every", type=int, default=50, help="a curve point every this many steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="DCPIDepth arguments")
    ap.add_argument("--budget-minutes", type=float, default=None)
    ap.add_argument("--out", required=True, help="folder of curve.jsonl / .csv / .png and last.ckpt")
    return ap.parse_args(argv)


def train_scenes(a: argparse.Namespace) -> int:
    """The run's training scene count (``DEFAULT_SCENES`` for namespaces and records made before
    ``--train-scenes`` existed)."""
    n = getattr(a, "train_scenes", None)
    n = DEFAULT_SCENES if n is None else int(n)
    if n < 1:
        raise SystemExit(f"--train-scenes must be >= 1, got {n}")
    return n


def data_root(a: argparse.Namespace) -> Path:
    if a.data_root:
        return Path(a.data_root)
    name = "data_cache/synthetic" if a.texture_contrast == 1.0 else f"data_cache/synthetic-tc{a.texture_contrast:g}"
    return Path(name if train_scenes(a) == DEFAULT_SCENES else f"{name}-s{train_scenes(a)}")


def ensure_data(a: argparse.Namespace) -> Path:
    """The set to train on: generated (or regenerated) under the default root; a set the user
    points at is used as it is, but must have the asked texture contrast (it is never replaced)."""
    from dcpi.data import synthetic

    root = data_root(a)
    meta = root / "meta.json"
    if a.data_root and meta.exists():
        recorded = json.loads(meta.read_text())
        contrast = recorded.get("texture_contrast", 1.0)
        if contrast != a.texture_contrast:
            raise SystemExit(f"{meta}: texture_contrast {contrast}, not --texture-contrast {a.texture_contrast}")
        if getattr(a, "train_scenes", None) is not None and recorded.get("scenes") != train_scenes(a):
            raise SystemExit(f"{meta}: {recorded.get('scenes')} training scenes, not --train-scenes {train_scenes(a)}")
    else:
        synthetic.ensure_generated(root, scenes=train_scenes(a), workers=2, texture_contrast=a.texture_contrast)
    if ab.FAMILIES[a.family].get("normal_weight"):
        from dcpi.data.pseudo_depth import write_pseudo_depth

        write_pseudo_depth(root)
    return root


class CurvePoints(L.Callback):
    """Every ``every`` steps: score the test scenes, probe the run, append the point and save
    ``last.ckpt`` (in that order: a point on disk always has its checkpoint)."""

    def __init__(self, dm, every: int, out: Path, budget: ab.Budget, t_before: float) -> None:
        self.dm, self.every, self.out, self.budget, self.t_before = dm, every, out, budget, t_before
        self.t0 = time.perf_counter()
        self.stopped = False

    @torch.no_grad()
    def probe(self, pm, batch) -> dict:
        ti, si = ab.pair_indices(batch)
        was = pm.training
        pm.eval()
        T = pm.pose_net.pose(batch["frames"][:, ti], batch["frames"][:, si], 1)
        disp = pm.depth_net(batch["frames"][:, ti])[0]
        pm.train(was)
        rec = {"t_pred": T[:, :3, 3].norm(dim=1).mean().item(),
               "disp_cv": (disp.std() / disp.mean().clamp_min(1e-12)).item()}
        if "pose_gt" in batch:
            rec["t_gt"] = batch["pose_gt"][:, :3, 3].norm(dim=1).mean().item()
        return rec

    def on_train_batch_end(self, trainer, pm, outputs, batch, batch_idx) -> None:
        step = int(trainer.global_step)
        if step % self.every and step != trainer.max_steps:
            return
        r = ab.evaluate(pm, self.dm)["regions"]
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
    path = out / "curve.jsonl"
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if upto is None or r["step"] <= upto]


def main(argv=None) -> int:
    a = parse(argv)
    threads = torch.get_num_threads()
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        return run(a)
    finally:
        torch.set_num_threads(threads)  # callable from Python: leave the process as it was


def run_config(a: argparse.Namespace) -> dict:
    """What ``<out>/config.json`` records of the run ``a``: everything its weights depend on, with
    the data root resolved (a rerun of the same command, or the same run started by the staged
    ablation's Stage A, records the same)."""
    cfg = {k: v for k, v in vars(a).items()
           if k not in ("out", "budget_minutes", "threads", "steps", "stride", "train_scenes")}
    # absent at their defaults: the configurations recorded before --stride / --train-scenes stay valid
    cfg.update(ab._stride_entry(a))
    cfg.update(ab._train_scenes_entry(a))
    cfg["data_root"] = str(data_root(a))
    return json.loads(json.dumps(cfg))


def normalised(recorded: dict) -> dict:
    """A recorded ``config.json`` with its data root resolved (records written before it was
    resolved hold ``null`` for the default root)."""
    if recorded.get("data_root") is not None:
        return recorded
    return {**recorded, "data_root": str(data_root(argparse.Namespace(**recorded)))}


def same_run(recorded: dict, cfg: dict) -> bool:
    """Whether a recorded ``config.json`` is that of ``cfg``."""
    return normalised(recorded) == cfg


def train_curve(a: argparse.Namespace) -> dict:
    """Train (or resume) the run of ``a`` up to ``a.steps`` and return ``{"rows": curve points,
    "stopped": whether the budget stopped it}`` (the checkpoint is ``a.out/last.ckpt``). ``a``
    holds :func:`parse`'s fields; the ablation's Stage A calls this with its own configuration."""
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = run_config(a)
    cfg_path = out / "config.json"
    if cfg_path.exists() and not same_run(json.loads(cfg_path.read_text()), cfg):
        raise SystemExit(f"{cfg_path} records another configuration; use another --out (or remove the folder)")
    cfg_path.write_text(json.dumps(cfg, indent=1))
    root = ensure_data(a)
    dm = SyntheticDataModule(str(root), batch_size=a.batch_size, num_workers=0, height=a.height, width=a.width,
                             stride=getattr(a, "stride", 1),
                             pseudo_depth="leres_depth" if ab.FAMILIES[a.family].get("normal_weight") else None)
    dm.prepare_data()
    dm.setup("fit")
    dm.setup("test")
    pose_kwargs = {} if a.pose_init_tz is None else {"init_translation": [0.0, 0.0, a.pose_init_tz]}
    model = ab.build(dict(cgdc=False, dpc=False, bsca=False), a.seed,
                     {**ab.FAMILIES[a.family], **ab._parse_set(a.set), "lr": a.lr}, prior="none", pose_kwargs=pose_kwargs)
    ckpt = out / "last.ckpt"
    resume = str(ckpt) if ckpt.exists() else None
    # mmap: only the step is read here (the Trainer loads the checkpoint itself)
    done_step = torch.load(ckpt, map_location="cpu", weights_only=False, mmap=True)["global_step"] if resume else 0
    rows = read_curve(out, upto=done_step)
    (out / "curve.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))  # drop points past the ckpt
    stopped = False
    if done_step >= a.steps:
        print(f"{out}: already at step {done_step} >= --steps {a.steps}", flush=True)
    else:
        if resume:
            print(f"resuming from {ckpt} (step {done_step})", flush=True)
        per_epoch = len(dm.train_dataloader())
        points = CurvePoints(dm, a.every, out, ab.Budget(a.budget_minutes), rows[-1]["wall_s"] if rows else 0.0)
        trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=a.steps, max_epochs=ab._epochs_for(a.steps, per_epoch),
                            limit_val_batches=0, logger=False, enable_checkpointing=False, callbacks=[points],
                            enable_progress_bar=False, enable_model_summary=False, gradient_clip_val=a.clip)
        trainer.fit(model, datamodule=dm, ckpt_path=resume)
        stopped = points.stopped
        if stopped:
            print(f"budget of {a.budget_minutes} min reached at step {trainer.global_step}; rerun to continue", flush=True)
        rows = read_curve(out)
    ab.write_curve(rows, out / "curve")
    return {"rows": rows, "stopped": stopped}


def run(a: argparse.Namespace) -> int:
    rows = train_curve(a)["rows"]
    best = min(rows, key=lambda r: r["abs_rel_static"]) if rows else None
    if best:
        print(f"best static Abs Rel {best['abs_rel_static']:.4f} (delta1 {best['a1_static']:.3f}) at step {best['step']}; "
              f"last {rows[-1]['abs_rel_static']:.4f} at step {rows[-1]['step']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
