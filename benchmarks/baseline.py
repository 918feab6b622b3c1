"""Does the PCG-only baseline learn? Its learning curve on the synthetic test scenes (issue #14).

Trains the ``baseline`` row of ``configs/ablation/`` (the PCG stream only: Monodepth2's photometric
loss, auto-mask and smoothness) on top of the data set's config (``--config``, default
``configs/synthetic.yaml``) and a family's (``--family``, e.g.
``configs/ablation/family/pcg+normal.yaml``: the SC-DepthV3-style normal loss on the pseudo depth),
and every ``--every`` steps scores the test scenes (median scaling; full image, static and dynamic
regions) and probes the run: the predicted translation against the GT one (the scale the network
has chosen) and the spread of the disparity (a collapsed network predicts one depth). This is the
staged ablation's Stage A (:func:`dcpi.experiments.curves.train_curve`).

The levers of issue #14 are the configs' values, changed in the CLI's dotted syntax: resolution
(``data.init_args.height=64``), batch (``data.init_args.batch_size=8``), learning rate
(``model.init_args.optim.lr=3e-4``), gradient clipping (``trainer.gradient_clip_val=1``), the pose
initialisation (``model.init_args.pose_net.init_args.init_translation=[0,0,-0.05]``), the synthetic
set (``data.init_args.texture_contrast=3``), the frame stride (``data.init_args.stride=2``), the
seed (``seed_everything=1``).

Each curve point is appended to ``<out>/curve.jsonl`` at once, with a resumable checkpoint
(``<out>/last.ckpt``): a rerun of the same command continues from it, and ``--budget-minutes``
stops cleanly at the next curve point. At the end (and at every stop) ``curve.csv`` / ``curve.png``
are written::

    python benchmarks/baseline.py --out benchmarks/results/baseline/tc3
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from dcpi.experiments.claims import BASELINE
from dcpi.experiments.curves import train_curve
from dcpi.experiments.records import Budget
from dcpi.experiments.runs import plan_steps
from dcpi.experiments.staged import StagedProtocol, prepare_pseudo_depth, rows_in

PROTOCOL = {f.name: f.default for f in dataclasses.fields(StagedProtocol)}


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", nargs="+", default=["configs/synthetic.yaml"],
                    help="the data set's config file(s) (default: %(default)s)")
    ap.add_argument("--family", default=None, help="a family's config file, applied after --config")
    ap.add_argument("--rows-dir", default="configs/ablation", help=f"where the {BASELINE!r} row's config is")
    ap.add_argument("--steps", type=int, default=PROTOCOL["a_steps"], help="optimizer steps (default: %(default)s, "
                    "Stage A's)")
    ap.add_argument("--every", type=int, default=PROTOCOL["a_every"], help="a curve point every this many steps "
                    "(default: %(default)s, Stage A's)")
    ap.add_argument("--anneal", action=argparse.BooleanOptionalAction, default=PROTOCOL["a_anneal"],
                    help="one cosine cycle of the lr over the whole run (default: %(default)s, Stage A's)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="dotted overrides of the configs")
    ap.add_argument("--budget-minutes", type=float, default=None)
    ap.add_argument("--out", required=True, help="folder of curve.jsonl / .csv / .png, config.json and last.ckpt")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse(argv)
    configs = [*a.config, *([a.family] if a.family else []), rows_in(a.rows_dir)[BASELINE]]
    plan = plan_steps(configs, a.set, a.steps, anneal=a.anneal)
    prepare_pseudo_depth(plan.key_config)
    res = train_curve(plan, Path(a.out), a.every, Budget(a.budget_minutes))
    rows = res["rows"]
    if res["stopped"]:
        print(f"budget of {a.budget_minutes} min reached at step {rows[-1]['step']}; rerun to continue", flush=True)
    if rows:
        best = min(rows, key=lambda r: r["abs_rel_static"])
        print(f"best static Abs Rel {best['abs_rel_static']:.4f} (delta1 {best['a1_static']:.3f}) at step {best['step']}; "
              f"last {rows[-1]['abs_rel_static']:.4f} at step {rows[-1]['step']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
