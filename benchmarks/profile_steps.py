"""Profile one PCG step and one full DCPI step on the CPU with ``torch.profiler``.

The step is the one ``DCPIDepth.compute_losses`` runs (networks, then ``dcpi_objective``),
followed by backward and an AdamW step, with ``record_function`` regions around its phases so
that the table separates the networks' forward, the loss code's forward, the backward and the
optimizer. Writes the top operators (by self CPU time) of each step to a Markdown file.

    python benchmarks/profile_steps.py [--backbone resnet18 --height 96 --width 320 --batch 2 --top 25
                                  --out benchmarks/results/profile.md]

(Not named ``profile.py``: ``python benchmarks/profile.py`` would put its folder first on the
import path, and that name would shadow the standard library's ``profile``, which
``torch._dynamo`` imports through ``cProfile``.)
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from dcpi.experiments.steps import build_model, make_batch, networks_only_fn
from dcpi.losses import dcpi_objective


def step(model, opt, batch, cpg: bool, regions: bool = True):
    """One training step of ``model`` (a DCPIDepth) split into named regions."""
    rf = record_function if regions else (lambda name: _Null())
    frames, aug, K = batch["frames"], batch["frames_aug"], batch["K"]
    ids = model.frame_ids
    ti = ids.index(0)
    with rf("1 networks forward"):
        disps = model.depth_net(aug[:, ti])
        poses = {fid: model.pose_net.pose(aug[:, ti], aug[:, i], fid) for i, fid in enumerate(ids) if fid != 0}
        flow = model.flow_net(frames[:, ti], frames[:, ids.index(1)]) if cpg else None
    with rf("2 loss forward"):
        out = dcpi_objective(frames, ids, disps, poses, K, model.loss_cfg, flow=flow, cpg_on=cpg, dpc_on=cpg)
    with rf("3 backward"):
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
    with rf("4 optimizer"):
        opt.step()
    return out


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _table(prof, top: int, sort: str = "self_cpu_time_total") -> str:
    rows = [e for e in prof.key_averages() if not e.key.startswith(("1 ", "2 ", "3 ", "4 ", "ProfilerStep"))]
    rows.sort(key=lambda e: getattr(e, sort), reverse=True)
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    lines = ["| operator | self CPU ms | % of step | calls |", "|---|---|---|---|"]
    for e in rows[:top]:
        lines.append(f"| `{e.key}` | {e.self_cpu_time_total / 1e3:.1f} | {100 * e.self_cpu_time_total / total:.1f} | {e.count} |")
    return "\n".join(lines)


def _diff(prof, floor, top: int) -> str:
    """Self CPU time per operator of ``prof`` minus that of ``floor`` (the loss code's share)."""
    base = {e.key: e for e in floor.key_averages()}
    rows = []
    for e in prof.key_averages():
        if e.key[:2] in ("1 ", "2 ", "3 ", "4 "):
            continue
        b = base.get(e.key)
        rows.append((e.self_cpu_time_total - (b.self_cpu_time_total if b else 0), e.count - (b.count if b else 0), e.key))
    rows.sort(reverse=True)
    total = sum(e.self_cpu_time_total for e in prof.key_averages()) - sum(e.self_cpu_time_total for e in floor.key_averages())
    lines = [f"Total: {total / 1e3:.1f} ms more.", "", "| operator | extra self CPU ms | extra calls |", "|---|---|---|"]
    lines += [f"| `{k}` | {d / 1e3:.1f} | {c} |" for d, c, k in rows[:top]]
    return "\n".join(lines)


def _regions(prof) -> str:
    lines = ["| phase | CPU ms (incl. children) |", "|---|---|"]
    for e in sorted(prof.key_averages(), key=lambda e: e.key):
        if e.key[:2] in ("1 ", "2 ", "3 ", "4 "):
            lines.append(f"| {e.key[2:]} | {e.cpu_time_total / 1e3:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="Markdown output (default: print only)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    batch = make_batch(args.batch, args.height, args.width)
    model = build_model(args.backbone)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    sections = [f"Profiled with `python benchmarks/profile_steps.py` ({args.backbone}, batch {args.batch}, "
                f"{args.height}x{args.width}, {torch.get_num_threads()} threads, CPU, torch {torch.__version__}); "
                f"one step after {args.warmup} warm-up steps."]
    profs = {}
    for name, cpg in (("PCG step", False), ("full step (PCG + CGDC + DPC + BSCA, DIS + refiner)", True)):
        for _ in range(args.warmup):
            step(model, opt, batch, cpg)
        t = time.perf_counter()
        with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
            step(model, opt, batch, cpg)
        wall = time.perf_counter() - t
        sections.append(f"## {name}: {wall * 1e3:.0f} ms wall (profiled)\n\n{_regions(prof)}\n\n"
                        f"Top {args.top} operators by self CPU time:\n\n{_table(prof, args.top)}")
        profs[name] = prof
    nets = networks_only_fn(model, batch)
    for _ in range(args.warmup):
        nets()
    t = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        nets()
    wall = time.perf_counter() - t
    sections.append(f"## networks-only step (the floor): {wall * 1e3:.0f} ms wall (profiled)\n\n"
                    f"Top {args.top} operators by self CPU time:\n\n{_table(prof, args.top)}")
    sections.append("## what the PCG step adds to the networks-only step (self CPU ms per operator)\n\n"
                    + _diff(profs["PCG step"], prof, args.top))
    text = "\n\n".join(sections) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
