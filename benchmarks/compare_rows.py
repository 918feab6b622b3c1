"""Paired comparison of two finished staged-ablation rows (their per-row JSON records).

The staged table gives each row against its own baseline. Comparing two variants of the same
row (e.g. the paper's and the release's gradient routing, ``--cpg-set``) needs the difference
between the two rows themselves, paired over the same test images::

    python benchmarks/compare_rows.py A.json B.json [--metrics abs_rel a1]
    python benchmarks/compare_rows.py A-seed0.json,A-seed1.json B-seed0.json,B-seed1.json

prints, for every region and metric, the mean of A minus B with its paired bootstrap 95%
interval over the test images (``dcpi.eval.stats.paired_bootstrap``). A comma-separated list
of records (one per seed) is averaged per test image first, as the staged table does for its
seeded rows; both sides must then list the same number of records. All records must score the
same test images: their ``per_image`` lists must have the same length, or it stops with the file
that differs.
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


def load_rows(spec: str) -> dict:
    """One record, or the per-image mean of several (``a.json,b.json``: one per seed) as one
    record; the files must hold the same regions, metrics and number of test images."""
    paths = [Path(p) for p in str(spec).split(",") if p]
    if not paths:
        raise SystemExit(f"no record in {spec!r}")
    recs = [load_row(p) for p in paths]
    if len(recs) == 1:
        return recs[0]
    first = recs[0]["per_image"]
    per: dict = {}
    for region, by_metric in first.items():
        for metric, vals in by_metric.items():
            stack = []
            for p, rec in zip(paths, recs, strict=True):
                v = rec["per_image"].get(region, {}).get(metric)
                if v is None or len(v) != len(vals):
                    raise SystemExit(f"{p}: per_image.{region}.{metric} is missing or scores another number of "
                                     f"images than {paths[0]}")
                stack.append(np.asarray(v, dtype=float))
            per.setdefault(region, {})[metric] = np.mean(stack, 0).tolist()
    return {"per_image": per, "n_records": len(recs)}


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
    ap.add_argument("a", help="a row record, or several (one per seed) separated by commas")
    ap.add_argument("b", help="the same for B")
    ap.add_argument("--metrics", nargs="+", default=None, help="default: every metric of the records")
    args = ap.parse_args(argv)
    names = (str(args.a), str(args.b))
    a, b = load_rows(args.a), load_rows(args.b)
    if a.get("n_records", 1) != b.get("n_records", 1):
        raise SystemExit(f"A lists {a.get('n_records', 1)} records and B {b.get('n_records', 1)}: give one per seed "
                         f"on each side")
    print(format_table(compare(a, b, args.metrics, names), names), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
