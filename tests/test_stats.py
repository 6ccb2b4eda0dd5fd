"""benchmark.stats against values computed by hand from the formulas."""
from __future__ import annotations

import math

import numpy as np
import pytest

from benchmark.stats import bootstrap_mean_ci, wilson_ci

Z95 = 1.959963984540054


def wilson_by_hand(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


@pytest.mark.parametrize("k,n", [(8, 10), (0, 10), (10, 10), (93, 100), (1, 3)])
def test_wilson_matches_the_formula(k, n):
    rate, lo, hi = wilson_ci(k, n)
    assert rate == pytest.approx(k / n)
    assert (lo, hi) == pytest.approx(wilson_by_hand(k, n), abs=1e-12)


def test_wilson_known_values():
    assert wilson_ci(8, 10)[1:] == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert wilson_ci(0, 10)[1:] == pytest.approx((0.0, 0.2775), abs=1e-4)


def test_wilson_edge_cases_and_errors():
    assert all(math.isnan(v) for v in wilson_ci(0, 0))
    with pytest.raises(ValueError, match="successes"):
        wilson_ci(11, 10)
    with pytest.raises(ValueError, match="confidence"):
        wilson_ci(1, 2, confidence=1.5)
    lo90, hi90 = wilson_ci(8, 10, 0.90)[1:]
    lo95, hi95 = wilson_ci(8, 10, 0.95)[1:]
    assert lo95 < lo90 < hi90 < hi95


def test_bootstrap_known_small_sample():
    # Resampled means of [0, 0, 0, 1] are Binomial(4, 1/4) / 4: P(<= 0) = 0.316, P(<= 0.5) = 0.949,
    # P(<= 0.75) = 0.996, so the 95 % percentile interval is [0, 0.75].
    assert bootstrap_mean_ci([0.0, 0.0, 0.0, 1.0]) == pytest.approx((0.25, 0.0, 0.75))
    # [0, 1]: resampled means 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4 -> [0, 1].
    assert bootstrap_mean_ci([0.0, 1.0]) == pytest.approx((0.5, 0.0, 1.0))


def test_bootstrap_matches_normal_theory_on_a_large_sample():
    x = np.random.default_rng(3).normal(2.0, 1.5, size=2000)
    mean, lo, hi = bootstrap_mean_ci(x, n_resamples=4000)
    half = Z95 * x.std(ddof=1) / math.sqrt(x.size)
    assert mean == pytest.approx(x.mean())
    assert lo < mean < hi
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.08)
    assert (mean - lo) == pytest.approx(hi - mean, rel=0.2)


def test_bootstrap_is_seeded_and_handles_degenerate_samples():
    x = np.random.default_rng(0).random(50)
    assert bootstrap_mean_ci(x, seed=1) == bootstrap_mean_ci(x, seed=1)
    assert bootstrap_mean_ci(x, seed=1) != bootstrap_mean_ci(x, seed=2)
    assert bootstrap_mean_ci([0.7]) == (0.7, 0.7, 0.7)
    assert bootstrap_mean_ci([0.3] * 20) == pytest.approx((0.3, 0.3, 0.3))
    assert bootstrap_mean_ci([0.3] * 20, method="BCa") == pytest.approx((0.3, 0.3, 0.3))
    assert all(math.isnan(v) for v in bootstrap_mean_ci([]))
    assert bootstrap_mean_ci([1.0, np.nan, 1.0]) == (1.0, 1.0, 1.0)
    mean, lo, hi = bootstrap_mean_ci(x, method="BCa")
    assert lo < mean < hi
    with pytest.raises(ValueError, match="method"):
        bootstrap_mean_ci(x, method="normal")


def test_t_interval_by_hand():
    from benchmark.stats import t_interval

    mean, sd, half, n = t_interval([97.0, 98.0, 99.0, float("nan")])  # NaN dropped: n = 3, sd = 1
    assert (mean, sd, n) == (98.0, 1.0, 3) and abs(half - 4.302653 / 3 ** 0.5) < 1e-6  # t(0.975, 2) = 4.302653
    assert t_interval([5.0])[0] == 5.0 and t_interval([5.0])[2] != t_interval([5.0])[2]  # NaN half-width
    assert t_interval([])[3] == 0
