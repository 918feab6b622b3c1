"""Paired bootstrap intervals (dcpi/eval/stats.py) against analytic expectations."""
import numpy as np
import pytest

from dcpi.eval.stats import paired_bootstrap


def test_constant_difference_gives_a_point_interval():
    b = np.random.default_rng(0).uniform(0.1, 0.5, 50)
    iv = paired_bootstrap(b + 0.02, b)
    assert iv.mean == pytest.approx(0.02) and iv.lo == pytest.approx(0.02) and iv.hi == pytest.approx(0.02)
    assert iv.excludes_zero and iv.n == 50


def test_interval_width_matches_the_normal_approximation():
    rng = np.random.default_rng(1)
    n, sd = 400, 0.05
    d = rng.normal(0.01, sd, n)
    base = rng.uniform(0.1, 0.3, n)
    iv = paired_bootstrap(base + d, base, n_boot=20_000)
    se = d.std(ddof=1) / np.sqrt(n)
    assert iv.mean == pytest.approx(d.mean())
    assert iv.lo == pytest.approx(d.mean() - 1.96 * se, abs=0.15 * se)
    assert iv.hi == pytest.approx(d.mean() + 1.96 * se, abs=0.15 * se)


def test_pairing_matters_and_zero_effect_is_not_a_claim():
    rng = np.random.default_rng(2)
    base = rng.uniform(0.1, 1.0, 60)  # large per-image spread, shared by both models
    a = base + rng.normal(0.0, 0.01, 60)
    iv = paired_bootstrap(a, base)
    assert iv.hi - iv.lo < 0.01  # pairing removes the per-image spread
    assert iv.lo < 0 < iv.hi or abs(iv.mean) < 0.005
    null = [paired_bootstrap(base + np.random.default_rng(s).normal(0, 0.01, 60), base, n_boot=2000, seed=s).excludes_zero
            for s in range(40)]
    assert sum(null) <= 6  # about 5 % false claims at the 95 % level


def test_non_finite_pairs_are_dropped_and_bad_input_is_an_error():
    iv = paired_bootstrap([0.2, np.nan, 0.3, 0.4], [0.1, 0.1, 0.2, 0.3])
    assert iv.n == 3 and iv.mean == pytest.approx(0.1)
    with pytest.raises(ValueError, match="equal length"):
        paired_bootstrap([0.1, 0.2], [0.1])
    with pytest.raises(ValueError, match="at least 2"):
        paired_bootstrap([0.1, np.nan], [0.1, 0.2])
