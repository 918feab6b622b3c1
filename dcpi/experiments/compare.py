"""Paired comparison of two finished rows of the ablation (their per-row JSON records).

A row's table gives it against its own baseline; two variants of the same row (e.g. two gradient
routings) need the difference between the two rows themselves, paired over the same test images:
for every region and metric the mean of A minus B with its paired bootstrap 95 % interval
(:func:`dcpi.eval.stats.paired_bootstrap`). Several records per side (one per seed) are averaged
per test image first, as the staged table does for its seeded rows. Every mismatch (a missing
region or metric, another number of test images) is a ``ValueError`` that names the file.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dcpi.eval.stats import paired_bootstrap


def load_row(path: Path) -> dict:
    """A row record with its per-image scores."""
    rec = json.loads(Path(path).read_text())
    if "per_image" not in rec:
        raise ValueError(f"{path}: no per_image scores (not a staged-ablation row record)")
    return rec


def load_rows(spec: str) -> dict:
    """One record, or the per-image mean of several (``a.json,b.json``: one per seed) as one
    record; the files must hold the same regions, metrics and number of test images."""
    paths = [Path(p) for p in str(spec).split(",") if p]
    if not paths:
        raise ValueError(f"no record in {spec!r}")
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
                    raise ValueError(f"{p}: per_image.{region}.{metric} is missing or scores another number of "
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
            raise ValueError(f"{names[1]} has no per_image.{region} scores ({names[0]} has)")
        for metric in metrics or list(by_metric):
            if metric not in by_metric or metric not in b["per_image"][region]:
                raise ValueError(f"per_image.{region} has no {metric!r} in {names[0]} or {names[1]}")
            va = np.asarray(by_metric[metric], dtype=float)
            vb = np.asarray(b["per_image"][region][metric], dtype=float)
            if va.shape != vb.shape:
                raise ValueError(f"{names[0]} and {names[1]} scored different test sets: {va.size} vs {vb.size} "
                                 f"images in per_image.{region}.{metric}")
            try:
                out.setdefault(region, {})[metric] = paired_bootstrap(va, vb)
            except ValueError:  # the region is empty in every image
                out.setdefault(region, {})[metric] = None
    return out


def format_table(res: dict, names: tuple[str, str]) -> str:
    """:func:`compare`'s intervals as a markdown table."""
    metrics = list(next(iter(res.values())))
    head = f"A = {names[0]}, B = {names[1]}\n\n"
    head += f"| region | {' | '.join(f'{m}: A - B (95% CI)' for m in metrics)} |\n"
    head += "|---" * (len(metrics) + 1) + "|\n"
    lines = []
    for region, by_metric in res.items():
        cells = ["-" if iv is None else f"{iv.mean:+.4f} [{iv.lo:+.4f}, {iv.hi:+.4f}]" for iv in by_metric.values()]
        lines.append(f"| {region} | {' | '.join(cells)} |")
    return head + "\n".join(lines) + "\n"
