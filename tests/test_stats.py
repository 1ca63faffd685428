"""The paired bootstrap interval against scipy's bootstrap (the oracle) and on known cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from refpts_env.metrics.stats import paired_bootstrap


def test_matches_scipy_percentile_bootstrap_of_the_mean_difference() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(0.7, 0.1, 20)
    b = a + rng.normal(0.05, 0.04, 20)
    ours = paired_bootstrap(a, b, n_boot=20_000, seed=1)
    ref = stats.bootstrap(
        (b - a,), np.mean, n_resamples=20_000, method="percentile", confidence_level=0.95, random_state=2
    ).confidence_interval
    assert ours.mean == pytest.approx(np.mean(b - a))
    assert ours.lo == pytest.approx(ref.low, abs=3e-3) and ours.hi == pytest.approx(ref.high, abs=3e-3)
    assert ours.lo > 0  # a clear gain is detected


def test_no_effect_interval_covers_zero_and_is_reproducible() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=30)
    b = a + rng.normal(0.0, 1.0, 30)  # no effect: zero-mean differences
    i1, i2 = paired_bootstrap(a, b, seed=5), paired_bootstrap(a, b, seed=5)
    assert i1 == i2  # the same generator seed gives the same interval
    assert i1.lo < 0.0 < i1.hi
    assert paired_bootstrap([1.0, 2.0], [1.0, 2.0]).hi == 0.0  # identical pairs: a zero-width interval


@pytest.mark.parametrize(("a", "b"), [([1.0], [2.0]), ([1.0, 2.0], [1.0]), ([1.0, np.nan], [1.0, 2.0])])
def test_bad_input(a, b) -> None:
    with pytest.raises(ValueError):
        paired_bootstrap(a, b)
