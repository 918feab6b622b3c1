#!/usr/bin/env python
"""A/B timing of the loss code alone: ``dcpi_objective``'s forward and backward with
``dcpi/losses/objective.py`` at a git revision against the working tree's, on the loss-equality batch
(``tests/test_loss_equality.make_inputs`` at each size: 3 frames, 4 scales, B=2), interleaved in one
process (the order alternates per round), with the freed memory kept as the command line keeps it.

    python benchmarks/loss_ab.py --base HEAD~1                  # PCG only, 96x320 and 192x640
    python benchmarks/loss_ab.py --base HEAD --rounds 60 --sizes 96x320 --cpg

Only ``objective.py`` is taken from the base revision; both sides run on the working tree's geometry,
photometric code and C++ kernels. So it measures a change of what the objective calls (the code
paths the base's objective uses must still be in the tree), not a change of those modules themselves
(``benchmarks/kernel_ab.py`` times the kernel's source). Checks first whether every loss term and
every input gradient of both sides are the same bits and says so; prints per size the median
milliseconds of each side and the median of the paired new/old ratios with its 10th-90th
percentiles. Run it on an idle machine and say so with the numbers.
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics as st
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = "dcpi/losses/objective.py"


def _size(s: str) -> tuple[int, int]:
    h, w = s.lower().split("x")
    return int(h), int(w)


def _module_from(path: Path, name: str):
    """The Python file ``path`` as a module of its own named ``name`` (not a package import)."""
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is built
    spec.loader.exec_module(mod)
    return mod


def _base_module(rev: str, tmp: Path):
    """The base revision's objective.py as a module of its own (``dcpi_objective_base``)."""
    text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{SOURCE}"], capture_output=True, text=True)
    if text.returncode != 0:
        raise FileNotFoundError(f"{SOURCE} at revision {rev!r}: {text.stderr.strip()}")
    path = tmp / "objective_base.py"
    path.write_text(text.stdout)
    return _module_from(path, "dcpi_objective_base")


def _inputs(tle, H: int, W: int) -> dict:
    """``tle.make_inputs()`` at (H, W): it reads the module's H and W, which are put back after."""
    saved = tle.H, tle.W
    tle.H, tle.W = H, W
    try:
        return tle.make_inputs()
    finally:
        tle.H, tle.W = saved


def _runner(mod, inp: dict, cpg: bool):
    from dcpi.losses import LossConfig

    cfg = LossConfig()

    def run():
        disps = {s: d.detach().clone().requires_grad_(True) for s, d in inp["disps"].items()}
        poses = {k: T.detach().clone().requires_grad_(True) for k, T in inp["poses"].items()}
        flow = inp["flow"].detach().clone().requires_grad_(True)
        out = mod.dcpi_objective(inp["frames"], inp["frame_ids"], disps, poses, inp["K"], cfg, flow=flow,
                                 cpg_on=cpg, dpc_on=cpg)
        out["loss"].backward()
        grads = [disps[s].grad for s in sorted(disps)] + [poses[k].grad for k in sorted(poses)]
        return out, grads + ([flow.grad] if flow.grad is not None else [])

    return run


def _same_bits(a, b) -> tuple[bool, float]:
    import torch

    (oa, ga), (ob, gb) = a, b
    equal = oa["terms"].keys() == ob["terms"].keys() and all(
        torch.equal(oa["terms"][k], ob["terms"][k]) for k in oa["terms"])
    equal = equal and len(ga) == len(gb) and all(x.equal(y) for x, y in zip(ga, gb, strict=True))
    rel = max(float((x - y).abs().max() / y.abs().max().clamp_min(1e-30)) for x, y in zip(ga, gb, strict=True))
    return equal, rel


def _profile(fn, steps: int, side: str, top: int = 12) -> None:
    """The top operators by self CPU time per step of ``fn`` over ``steps`` steps."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            fn()
    rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in rows) / steps / 1e3
    print(f"  profile of the {side} side, {steps} steps: {total:.1f} ms self CPU per step; top operators:")
    print("  | operator | self CPU ms per step | calls per step |")
    print("  |---|---|---|")
    for e in rows[:top]:
        print(f"  | `{e.key}` | {e.self_cpu_time_total / steps / 1e3:.2f} | {e.count / steps:g} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="git revision whose objective.py is the old side")
    ap.add_argument("--sizes", nargs="+", default=["96x320", "192x640"], type=str)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cpg", action="store_true", help="the full objective (CPG losses on) instead of PCG only")
    ap.add_argument("--profile", type=int, default=0, metavar="STEPS",
                    help="also profile one side over this many steps (torch.profiler) and print its top operators")
    ap.add_argument("--profile-side", choices=("old", "new"), default="new",
                    help="the side --profile profiles: one per run, since a second torch.profiler session in a "
                         "process reads inflated (seen here: 42 -> 66 ms self CPU per step for the same code)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            base = _base_module(args.base, Path(tmp))
        except FileNotFoundError as e:
            print(f"loss_ab: {e}", file=sys.stderr)
            return 2
        import torch

        tle = _module_from(ROOT / "tests" / "test_loss_equality.py", "dcpi_loss_equality_inputs")
        from dcpi.losses import objective as new
        from dcpi.runtime import keep_freed_memory

        torch.set_num_threads(args.threads)
        keep_freed_memory()
        what = "full objective" if args.cpg else "PCG only"
        print(f"objective.py at {args.base} (old) against the working tree's (new); {what}, "
              f"B={tle.B}, {args.threads} threads, {args.rounds} interleaved rounds, forward + backward")
        for size in args.sizes:
            inp = _inputs(tle, *_size(size))
            fns = {"old": _runner(base, inp, args.cpg), "new": _runner(new, inp, args.cpg)}
            equal, rel = _same_bits(fns["old"](), fns["new"]())
            for _ in range(2):
                for f in fns.values():
                    f()
            ts = {k: [] for k in fns}
            for r in range(args.rounds):
                for k in (("old", "new") if r % 2 == 0 else ("new", "old")):
                    t = time.perf_counter()
                    fns[k]()
                    ts[k].append(time.perf_counter() - t)
            ratios = sorted(a / b for a, b in zip(ts["new"], ts["old"], strict=True))
            lo, hi = ratios[len(ratios) // 10], ratios[(9 * len(ratios)) // 10 - (len(ratios) >= 10)]
            if args.profile:
                _profile(fns[args.profile_side], args.profile, args.profile_side)
            print(f"{size}: bits {'equal' if equal else f'differ (max relative gradient difference {rel:.2e})'}; "
                  f"old {1e3 * st.median(ts['old']):.2f} ms, new {1e3 * st.median(ts['new']):.2f} ms, "
                  f"new / old {st.median(ratios):.3f} [{lo:.3f}, {hi:.3f}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
