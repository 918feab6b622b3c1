"""How good a correspondence prior is for the CPG stream, and what it costs (issue #36, item 4).

On the validation scenes of the depth set (``--config``, default ``configs/synthetic.yaml``: the
staged regime's 64x224, texture contrast 3; dotted ``--set`` overrides), for the GT flow (the
control) and each ``--prior``: static / dynamic EPE, Fl, and the depth D^G triangulated from the
prior and the GT pose (eq. 6) against the GT depth, overall and by GT depth band
(:mod:`dcpi.experiments.priors`). A prior is

* ``dis``: OpenCV DIS (medium preset) without the refiner, the untrained CPU prior;
* ``NAME=RUN.ckpt``: the flow net of a ``FlowTraining`` checkpoint (``python cli.py fit --config
  configs/flow/synthetic.yaml``), e.g. ``r1=logs/flow_r1/version_0/checkpoints/epoch=18-step=1083.ckpt``;
* ``NAME=NET.yaml``: a flow net config (``class_path`` / ``init_args``), e.g. one whose
  ``weights_path`` is a shipped weights file.

``--cost`` also times, interleaved in rounds (``dcpi.experiments.timing``), each prior's forward
(no gradient) on a batch of 8 targets with both sources (16 pairs) at the data's size against the
networks-only training step of the config's DepthNet and PoseNet at batch 8 (``dcpi.experiments.steps``;
the goal: <= 0.5), paired per round with a 95 % bootstrap interval. Run it on an idle machine::

    python benchmarks/flow_prior.py --prior dis r1=logs/flow_r1/version_0/checkpoints/best.ckpt \\
        --cost --iters 10 --out benchmarks/results/flow_prior.md
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from dcpi.experiments.bands import DEFAULT_BANDS


def load_prior(spec: str) -> tuple[str, torch.nn.Module]:
    """``dis``, ``NAME=RUN.ckpt`` or ``NAME=NET.yaml`` (the module docstring) -> (name, net in eval mode)."""
    import yaml

    from dcpi.flow import FlowTraining
    from dcpi.flow.nets import build_flow_net
    from dcpi.models import create_flow_net

    if spec == "dis":
        return "dis", create_flow_net("opencv_dis", refine=False).eval()
    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
        raise SystemExit(f"--prior {spec!r}: expected 'dis', NAME=RUN.ckpt or NAME=NET.yaml")
    p = Path(path)
    if not p.is_file():
        raise SystemExit(f"--prior {name}: no file {p}")
    if p.suffix == ".ckpt":
        return name, FlowTraining.load_from_checkpoint(str(p), map_location="cpu", weights_only=True).flow_net.eval()
    if p.suffix in (".yaml", ".yml"):
        spec_ = yaml.safe_load(p.read_text())
        if not isinstance(spec_, dict) or "class_path" not in spec_:
            raise SystemExit(f"--prior {name}: {p} is not a flow net config (class_path / init_args)")
        return name, build_flow_net(spec_).eval()
    raise SystemExit(f"--prior {name}: {p} is neither a FlowTraining checkpoint (.ckpt) nor a flow net config (.yaml)")


def cost_lines(priors: dict, backbone: str, H: int, W: int, iters: int) -> list[str]:
    """Each prior's no-gradient forward (8 targets x 2 sources) against the networks-only step (batch 8)."""
    from dcpi.experiments.steps import build_model, make_batch, networks_only_fn
    from dcpi.experiments.timing import interleaved, paired_ratio, verdict

    model = build_model(backbone)
    batch = make_batch(8, H, W)
    img_t = torch.cat([batch["frames"][:, 0]] * 2)
    img_s = torch.cat([batch["frames"][:, 1], batch["frames"][:, 2]])

    def forward(net):
        def run():
            with torch.no_grad():
                net(img_t, img_s)
        return run

    fns = {"nets": networks_only_fn(model, batch), **{n: forward(net) for n, net in priors.items()}}
    rounds: dict = {}
    med = interleaved(fns, iters, rounds=rounds)
    lines = [f"Cost at {H}x{W}, {iters} rounds (+2 warm-up), {torch.get_num_threads()} threads: the prior's forward on "
             f"8 targets x 2 sources against the networks-only training step ({backbone} + PoseNet, batch 8; "
             f"{med['nets'] * 1000:.0f} ms).", "",
             "| prior | forward ms | / networks-only step | 95 % interval | goal <= 0.5 |", "|---|---|---|---|---|"]
    for n in priors:
        r, lo, hi = paired_ratio(rounds[n], rounds["nets"])
        lines.append(f"| {n} | {med[n] * 1000:.0f} | {r:.3f} | [{lo:.3f}, {hi:.3f}] | {verdict(lo, hi, 0.5)} |")
    return lines


def main(argv=None) -> int:
    from dcpi.experiments.priors import bands_table, prior_quality, quality_table
    from dcpi.experiments.runs import build

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--prior", nargs="+", default=["dis"], help="dis, NAME=RUN.ckpt or NAME=NET.yaml (default: dis)")
    ap.add_argument("--config", nargs="+", default=["configs/synthetic.yaml"], help="the depth set's config file(s)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="dotted overrides of the configs")
    ap.add_argument("--bands", type=float, nargs="+", default=list(DEFAULT_BANDS), help="GT depth band edges (m)")
    ap.add_argument("--cost", action="store_true", help="also time each prior's forward against the networks-only step")
    ap.add_argument("--iters", type=int, default=10, help="timed rounds of --cost")
    ap.add_argument("--backbone", default="resnet18", help="the DepthNet of --cost's networks-only step (default: "
                    "%(default)s, configs/synthetic.yaml's)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out", help="write the report (markdown) here too")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    priors = dict(load_prior(s) for s in args.prior)
    if len(priors) != len(args.prior):
        raise SystemExit(f"--prior: names must differ, got {args.prior}")
    unit = build(args.config, args.set)
    dm = unit.datamodule
    dm.prepare_data()
    dm.setup("fit")
    command = " ".join(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    res = prior_quality(dm.val_dataloader(), priors, tuple(args.bands))
    n = res["gt_flow"]
    lines = [f"Correspondence priors on the validation scenes of {dm.data_root} ({n['n_images']} pairs t -> t+1, "
             f"{n['pixels_static']} static and {n['pixels_dynamic']} dynamic pixels; EPE pooled over pixels, D^G from "
             f"the prior and the GT pose, least squares, per-image median Abs Rel averaged over images; "
             f"{time.perf_counter() - t0:.0f} s). `python benchmarks/flow_prior.py {command}`".rstrip(),
             "", quality_table(res), "", "D^G (metric, GT pose) Abs Rel by GT depth band, static pixels where D^G is valid:",
             "", bands_table(res)]
    if args.cost:
        H, W = dm.input_size()
        lines += ["", *cost_lines(priors, args.backbone, H, W, args.iters)]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
