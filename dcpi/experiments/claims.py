"""The paper's Table V claims, judged by paired 95 % bootstrap intervals over the test images.

``rows`` is ``{row: {seed: record}}`` with each record's ``regions`` (the scores) and
``per_image`` (:func:`dcpi.experiments.diagnostics.evaluate`); rows are named after their config
files in ``configs/ablation/`` (``baseline``, ``cgdc``, ``dpc``, ``no_bsca``, ``full``). Per image,
a row's score is the mean over the seeds both compared rows have.
"""
from __future__ import annotations

import numpy as np

from dcpi.eval.stats import Interval, paired_bootstrap
from dcpi.experiments.diagnostics import METRICS, REGIONS

#: the rows the claims compare (the stems of their config files)
BASELINE, CGDC, DPC, NO_BSCA, FULL = "baseline", "cgdc", "dpc", "no_bsca", "full"


def common_seeds(rows: dict, a: str, b: str, seeds: list[int]) -> list[int]:
    """The seeds of ``seeds`` that rows ``a`` and ``b`` both have, in order."""
    return [s for s in seeds if s in rows.get(a, {}) and s in rows.get(b, {})]


def paired_diff(rows: dict, a: str, b: str, region: str, metric: str, seeds: list[int]) -> Interval | None:
    """The paired bootstrap interval of row ``a`` minus row ``b`` (None where a row is missing or
    the region is empty in every image)."""
    common = common_seeds(rows, a, b, seeds)
    if not common:
        return None
    da = np.mean([rows[a][s]["per_image"][region][metric] for s in common], 0)
    db = np.mean([rows[b][s]["per_image"][region][metric] for s in common], 0)
    try:
        return paired_bootstrap(da, db)
    except ValueError:
        return None


def interval_dict(iv: Interval | None) -> dict | None:
    return None if iv is None else {"mean": iv.mean, "lo": iv.lo, "hi": iv.hi, "n": iv.n, "excludes_zero": iv.excludes_zero}


def same_scores(rows: dict, a: str, b: str, seeds: list[int]) -> bool | None:
    """Whether rows ``a`` and ``b`` score every test image alike in every region and metric for
    every seed both have (the two trained the same model); None where a row is missing."""
    common = common_seeds(rows, a, b, seeds)
    if not common:
        return None
    return all(np.array_equal(np.asarray(rows[a][s]["per_image"][r][m]), np.asarray(rows[b][s]["per_image"][r][m]),
                              equal_nan=True)
               for s in common for r in rows[a][s]["per_image"] for m in rows[a][s]["per_image"][r])


def claims(rows: dict, seeds: list[int]) -> dict:
    """The three claims (lower Abs Rel, Sq Rel, RMSE, RMSE log and higher delta1 are better):
    1. full beats the baseline on every metric; 2. CGDC gives the largest single gain (a gain over
    the baseline, and larger than DPC's); 3. removing BSCA hurts the dynamic regions most. Each
    ``holds`` is None (not False) where the table lacks a row the claim needs."""
    per_metric = {m: paired_diff(rows, FULL, BASELINE, "all", m, seeds) for m in METRICS}
    better = {m: iv is not None and (iv.hi < 0 if m != "a1" else iv.lo > 0) for m, iv in per_metric.items()}
    holds1 = None if any(iv is None for iv in per_metric.values()) else all(better.values())
    cg = paired_diff(rows, CGDC, DPC, "all", "abs_rel", seeds)
    cb = paired_diff(rows, CGDC, BASELINE, "all", "abs_rel", seeds)
    dyn = paired_diff(rows, NO_BSCA, FULL, "dynamic", "abs_rel", seeds)
    sta = paired_diff(rows, NO_BSCA, FULL, "static", "abs_rel", seeds)
    holds3 = None if dyn is None or sta is None else bool(dyn.lo > 0 and dyn.mean > sta.mean)
    return {
        "full_beats_baseline_on_every_metric": {"holds": holds1,
                                                "intervals": {m: interval_dict(v) for m, v in per_metric.items()}},
        "cgdc_largest_single_gain": {"holds": None if cg is None or cb is None else bool(cg.hi < 0 and cb.hi < 0),
                                     "cgdc_minus_dpc": interval_dict(cg), "cgdc_vs_baseline": interval_dict(cb),
                                     "dpc_vs_baseline": interval_dict(paired_diff(rows, DPC, BASELINE, "all", "abs_rel", seeds))},
        "removing_bsca_hurts_dynamic_most": {"holds": holds3,
                                             "dynamic": interval_dict(dyn), "static": interval_dict(sta),
                                             "same_scores": same_scores(rows, NO_BSCA, FULL, seeds)},
    }


def _iv_text(iv: dict | None) -> str:
    return "-" if iv is None else f"{iv['mean']:+.4f} [{iv['lo']:+.4f}, {iv['hi']:+.4f}]"


def _verdict(holds: bool | None) -> str:
    return "not judged (a row is missing)" if holds is None else ("holds" if holds else "fails")


def claims_lines(c: dict) -> str:
    """:func:`claims` as a markdown list: each verdict and the intervals that decided it."""
    c1, c2, c3 = (c["full_beats_baseline_on_every_metric"], c["cgdc_largest_single_gain"],
                  c["removing_bsca_hurts_dynamic_most"])
    return "\n".join([
        f"1. full beats the baseline on every metric: **{_verdict(c1['holds'])}** (full - baseline, full image: "
        + ", ".join(f"{m} {_iv_text(iv)}" for m, iv in c1["intervals"].items()) + ")",
        f"2. CGDC gives the largest single gain: **{_verdict(c2['holds'])}** (cgdc - dpc {_iv_text(c2['cgdc_minus_dpc'])}; "
        f"cgdc - baseline {_iv_text(c2['cgdc_vs_baseline'])}; dpc - baseline {_iv_text(c2['dpc_vs_baseline'])})",
        f"3. removing BSCA hurts the dynamic regions most: **{_verdict(c3['holds'])}** (no_bsca - full, dynamic "
        f"{_iv_text(c3['dynamic'])}, static {_iv_text(c3['static'])}"
        + ("; the two rows score every image alike" if c3["same_scores"] else "") + ")",
    ]) + "\n"


def rows_table(title: str, rows: dict, seeds: list[int]) -> str:
    """Every row's scores per region (the mean over its seeds, ± their spread) and its Abs Rel
    against the baseline (the paired 95 % interval), as a markdown table."""
    head = f"| {title}: row | seeds | region | " + " | ".join(METRICS) + " | Abs Rel vs baseline (95% CI) |\n"
    head += "|---|---|---|" + "---|" * (len(METRICS) + 1) + "\n"
    lines = []

    def cell(v: list[float]) -> str:
        return f"{np.mean(v):.4f}" + (f" ±{np.std(v):.4f}" if len(v) > 1 else "")

    for row, by_seed in rows.items():
        ss = sorted(by_seed)
        for region in REGIONS:
            vals = {m: [by_seed[s]["regions"][region][m] for s in ss if region in by_seed[s]["regions"]] for m in METRICS}
            if not vals["abs_rel"]:
                continue
            iv = paired_diff(rows, row, BASELINE, region, "abs_rel", seeds) if row != BASELINE else None
            ci = "-" if iv is None else f"{iv.mean:+.4f} [{iv.lo:+.4f}, {iv.hi:+.4f}]"
            lines.append(f"| {row} | {','.join(map(str, ss))} | {region} | " + " | ".join(cell(vals[m]) for m in METRICS)
                         + f" | {ci} |")
    return head + "\n".join(lines) + "\n"
