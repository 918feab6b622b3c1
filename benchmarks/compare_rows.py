"""Paired comparison of two finished staged-ablation rows (their per-row JSON records).

The staged table gives each row against its own baseline. Comparing two variants of the same
row (e.g. the paper's and the release's gradient routing, ``--cpg-set``) needs the difference
between the two rows themselves, paired over the same test images::

    python benchmarks/compare_rows.py A.json B.json [--metrics abs_rel a1]

prints, for every region and metric, the mean of A minus B with its paired bootstrap 95%
interval over the test images (``dcpi.eval.stats.paired_bootstrap``). Both records must score
the same test images: their ``per_image`` lists must have the same length, or it stops with the
file that differs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dcpi.eval.stats import paired_bootstrap


def load_row(path: Path) -> dict:
    rec = json.loads(Path(path).read_text())
    if "per_image" not in rec:
        raise SystemExit(f"{path}: no per_image scores (not a staged-ablation row record)")
    return rec


def compare(a: dict, b: dict, metrics: list[str] | None = None, names: tuple[str, str] = ("A", "B")) -> dict:
    """{region: {metric: Interval of a - b}} over the test images both rows scored, for the
    regions and metrics the records hold (``metrics``: a subset of them, in that order)."""
    out: dict = {}
    for region, by_metric in a["per_image"].items():
        if region not in b["per_image"]:
            raise SystemExit(f"{names[1]} has no per_image.{region} scores ({names[0]} has)")
        for metric in metrics or list(by_metric):
            if metric not in by_metric or metric not in b["per_image"][region]:
                raise SystemExit(f"per_image.{region} has no {metric!r} in {names[0]} or {names[1]}")
            va = np.asarray(by_metric[metric], dtype=float)
            vb = np.asarray(b["per_image"][region][metric], dtype=float)
            if va.shape != vb.shape:
                raise SystemExit(f"{names[0]} and {names[1]} scored different test sets: {va.size} vs {vb.size} "
                                 f"images in per_image.{region}.{metric}")
            try:
                out.setdefault(region, {})[metric] = paired_bootstrap(va, vb)
            except ValueError:  # the region is empty in every image
                out.setdefault(region, {})[metric] = None
    return out


def format_table(res: dict, names: tuple[str, str]) -> str:
    metrics = list(next(iter(res.values())))
    head = f"A = {names[0]}, B = {names[1]}\n\n"
    head += f"| region | {' | '.join(f'{m}: A - B (95% CI)' for m in metrics)} |\n"
    head += "|---" * (len(metrics) + 1) + "|\n"
    lines = []
    for region, by_metric in res.items():
        cells = ["-" if iv is None else f"{iv.mean:+.4f} [{iv.lo:+.4f}, {iv.hi:+.4f}]" for iv in by_metric.values()]
        lines.append(f"| {region} | {' | '.join(cells)} |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--metrics", nargs="+", default=None, help="default: every metric of the records")
    args = ap.parse_args(argv)
    names = (str(args.a), str(args.b))
    print(format_table(compare(load_row(args.a), load_row(args.b), args.metrics, names), names), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
