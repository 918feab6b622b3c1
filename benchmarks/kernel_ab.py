#!/usr/bin/env python
"""A/B timing of the fused CPU photometric kernel (``dcpi/losses/csrc/photometric.cpp``): the source
at a git revision against the working tree's, both built with the project's flags, on the same
random inputs, interleaved in one process (the order alternates per round).

    python benchmarks/kernel_ab.py --base HEAD~1          # B=2 at 96x320 and 192x640
    python benchmarks/kernel_ab.py --base HEAD --rounds 100 --sizes 96x320

Checks first that both builds give the same bits (forward and backward); prints per size the median
time per call of each and the median of the paired new/old ratios with its 10th-90th percentiles.
Run it on an idle machine and say so with the numbers.
"""
from __future__ import annotations

import argparse
import statistics as st
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = "dcpi/losses/csrc/photometric.cpp"


def _build(name: str, source: Path):
    from torch.utils.cpp_extension import load

    from dcpi.losses import _fused_cpu

    _fused_cpu._ninja_on_path()
    return load(name=name, sources=[str(source)], extra_cflags=_fused_cpu.CFLAGS, verbose=False)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", default="HEAD", help="git revision of the 'old' source (default HEAD)")
    p.add_argument("--rounds", type=int, default=60)
    p.add_argument("--calls", type=int, default=5, help="calls per timed block")
    p.add_argument("--sizes", nargs="+", default=["96x320", "192x640"])
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    import torch

    from dcpi._kernels import CLAMP_GRAD_INCLUSIVE
    from dcpi.losses.objective import LossConfig
    from dcpi.losses.photometric import C1, C2, target_stats

    torch.set_num_threads(a.threads)
    tmp = Path(tempfile.mkdtemp(prefix="dcpi-kernel-ab-"))
    old_src = tmp / "old.cpp"
    try:
        old_src.write_text(subprocess.run(["git", "show", f"{a.base}:{SOURCE}"], cwd=ROOT, capture_output=True,
                                          text=True, check=True).stdout)
    except subprocess.CalledProcessError as e:
        print(f"kernel_ab: cannot read {SOURCE} at {a.base}: {e.stderr.strip()}", file=sys.stderr)
        return 2
    new_src = tmp / "new.cpp"
    new_src.write_text((ROOT / SOURCE).read_text())
    old, new = _build("dcpi_kernel_ab_old", old_src), _build("dcpi_kernel_ab_new", new_src)
    alpha = LossConfig().ssim_alpha
    print(f"base {a.base} vs the working tree; B={a.batch}, {a.threads} threads, {a.rounds} rounds x {a.calls} calls")
    for size in a.sizes:
        H, W = (int(v) for v in size.lower().split("x"))
        g = torch.Generator().manual_seed(0)
        x, y = torch.rand(a.batch, 3, H, W, generator=g), torch.rand(a.batch, 3, H, W, generator=g)
        gr = torch.rand(a.batch, 1, H, W, generator=g)
        args = (x, *target_stats(y), alpha, C1, C2)  # the target statistics the objective passes
        if not torch.equal(old.forward(*args), new.forward(*args)):
            print(f"{size}: the forward bits differ", file=sys.stderr)
            return 1
        if not torch.equal(old.backward(gr, *args, CLAMP_GRAD_INCLUSIVE), new.backward(gr, *args, CLAMP_GRAD_INCLUSIVE)):
            print(f"{size}: the backward bits differ", file=sys.stderr)
            return 1
        for what in ("forward", "backward"):
            t: dict = {"old": [], "new": []}
            for r in range(a.rounds):
                order = (("old", old), ("new", new)) if r % 2 == 0 else (("new", new), ("old", old))
                for name, m in order:
                    t0 = time.perf_counter()
                    for _ in range(a.calls):
                        if what == "forward":
                            m.forward(*args)
                        else:
                            m.backward(gr, *args, CLAMP_GRAD_INCLUSIVE)
                    t[name].append((time.perf_counter() - t0) / a.calls * 1e3)
            ratios = sorted(n / o for n, o in zip(t["new"], t["old"], strict=True))
            lo, hi = ratios[int(0.1 * (len(ratios) - 1))], ratios[int(0.9 * (len(ratios) - 1))]
            print(f"| {size} | {what} | old {st.median(t['old']):.3f} ms | new {st.median(t['new']):.3f} ms | "
                  f"new/old {st.median(ratios):.3f} [{lo:.3f}, {hi:.3f}] | bits equal |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
