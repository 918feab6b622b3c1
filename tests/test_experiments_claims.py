"""dcpi.experiments.claims: the paper's Table V claims judged on per-image scores."""
import numpy as np
import pytest

from dcpi.experiments.claims import claims, claims_lines, paired_diff, rows_table, same_scores
from dcpi.experiments.diagnostics import METRICS, REGIONS

N = 40


def _rec(shift: float, seed: int = 0, dyn_shift: float | None = None) -> dict:
    """A row record whose per-image scores are a fixed noisy base plus ``shift`` (Abs Rel, Sq Rel,
    RMSE, RMSE log; delta1 minus it); ``dyn_shift`` for the dynamic region."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.2, 0.4, N)
    per_image, regions = {}, {}
    for region in REGIONS:
        s = shift if region != "dynamic" or dyn_shift is None else dyn_shift
        per_image[region] = {m: list(base + (-s if m == "a1" else s)) for m in METRICS}
        regions[region] = {m: float(np.mean(v)) for m, v in per_image[region].items()}
    return {"regions": regions, "per_image": per_image}


def test_paired_diff_is_the_mean_of_the_per_image_differences():
    rows = {"baseline": {0: _rec(0.0)}, "full": {0: _rec(-0.05)}}
    iv = paired_diff(rows, "full", "baseline", "all", "abs_rel", [0])
    assert iv.mean == pytest.approx(-0.05) and iv.hi < 0 and iv.n == N
    assert paired_diff(rows, "cgdc", "baseline", "all", "abs_rel", [0]) is None
    assert paired_diff(rows, "full", "baseline", "all", "abs_rel", [1]) is None  # no common seed


def test_claims_hold_fail_and_are_not_judged_without_their_rows():
    rows = {"baseline": {0: _rec(0.0)}, "cgdc": {0: _rec(-0.04)}, "dpc": {0: _rec(-0.01)},
            "no_bsca": {0: _rec(-0.02, dyn_shift=0.03)}, "full": {0: _rec(-0.05)}}
    c = claims(rows, [0])
    assert c["full_beats_baseline_on_every_metric"]["holds"] is True
    assert c["cgdc_largest_single_gain"]["holds"] is True
    assert c["removing_bsca_hurts_dynamic_most"]["holds"] is True
    assert c["removing_bsca_hurts_dynamic_most"]["same_scores"] is False
    worse = {**rows, "cgdc": {0: _rec(-0.005)}}  # +DPC gains more than +CGDC
    assert claims(worse, [0])["cgdc_largest_single_gain"]["holds"] is False
    partial = claims({"baseline": rows["baseline"], "full": rows["full"]}, [0])
    assert partial["cgdc_largest_single_gain"]["holds"] is None
    text = claims_lines(partial)
    assert "1. full beats the baseline on every metric: **holds**" in text
    assert "2. CGDC gives the largest single gain: **not judged (a row is missing)**" in text


def test_same_scores_and_the_table():
    rows = {"baseline": {0: _rec(0.0), 1: _rec(0.0, seed=1)}, "full": {0: _rec(0.0), 1: _rec(-0.05, seed=1)}}
    assert same_scores(rows, "full", "baseline", [0]) is True
    assert same_scores(rows, "full", "baseline", [0, 1]) is False
    assert same_scores(rows, "no_bsca", "full", [0]) is None
    table = rows_table("pcg", rows, [0, 1])
    assert table.startswith("| pcg: row | seeds | region | abs_rel |")
    assert "| baseline | 0,1 | all |" in table and "| full | 0,1 | dynamic |" in table
    full_all = next(line for line in table.splitlines() if line.startswith("| full | 0,1 | all |"))
    assert " ±" in full_all and full_all.endswith("] |")  # the spread over the seeds, then the interval
