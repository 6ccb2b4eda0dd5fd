"""Confidence intervals of the result tables (docs/spec.md §6): bootstrap for means, Wilson for pooled rates."""
from __future__ import annotations

import numpy as np
from scipy import stats

BOOTSTRAP_METHODS = ("percentile", "basic", "BCa")


def _check_confidence(confidence: float) -> float:
    c = float(confidence)
    if not 0.0 < c < 1.0:
        raise ValueError(f"confidence={confidence!r} must be in (0, 1)")
    return c


def bootstrap_mean_ci(values, confidence: float = 0.95, n_resamples: int = 9999, seed: int = 0,
                      method: str = "percentile", batch: int = 256) -> tuple[float, float, float]:
    """(mean, lo, hi) of a sample with a seeded bootstrap interval of the mean (`scipy.stats.bootstrap`).

    values: [N] floats (NaNs are dropped). method: one of BOOTSTRAP_METHODS; `percentile` is the
    default because it is well defined for every sample (BCa falls back to it when its acceleration
    is undefined). Degenerate samples need no resampling: N = 0 gives (nan, nan, nan); N = 1 or a
    constant sample gives (mean, mean, mean). `batch` bounds memory (resamples per vectorised call).
    """
    confidence = _check_confidence(confidence)
    if method not in BOOTSTRAP_METHODS:
        raise ValueError(f"method={method!r} is not valid; allowed values: {', '.join(BOOTSTRAP_METHODS)}")
    if int(n_resamples) < 1:
        raise ValueError(f"n_resamples={n_resamples} must be >= 1")
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")
    mean = float(x.mean())
    if x.size == 1 or np.all(x == x[0]):
        return mean, mean, mean
    res = stats.bootstrap((x,), np.mean, n_resamples=int(n_resamples), batch=int(batch), vectorized=True,
                          confidence_level=confidence, method=method, rng=np.random.default_rng(seed))
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (np.isfinite(lo) and np.isfinite(hi)) and method != "percentile":
        return bootstrap_mean_ci(x, confidence, n_resamples, seed, "percentile", batch)
    return mean, lo, hi


def wilson_ci(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float, float]:
    """(rate, lo, hi): successes / trials with the Wilson score interval (no continuity correction).

    trials = 0 gives (nan, nan, nan).
    """
    confidence = _check_confidence(confidence)
    k, n = int(successes), int(trials)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"successes={successes} and trials={trials} must satisfy 0 <= successes <= trials")
    if n == 0:
        return float("nan"), float("nan"), float("nan")
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return k / n, float(ci.low), float(ci.high)


def t_interval(values, confidence: float = 0.95) -> tuple[float, float, float, int]:
    """(mean, sd, half-width, n) of the Student-t interval of the mean of `values` (NaNs dropped);
    NaN sd and half-width when n < 2, NaN mean when n = 0."""
    confidence = _check_confidence(confidence)
    x = np.asarray(values, dtype=np.float64)
    x = x[~np.isnan(x)]
    n = int(x.size)
    if n == 0:
        return float("nan"), float("nan"), float("nan"), 0
    mean = float(x.mean())
    if n == 1:
        return mean, float("nan"), float("nan"), 1
    sd = float(x.std(ddof=1))
    return mean, sd, float(stats.t.ppf(0.5 + confidence / 2, n - 1) * sd / np.sqrt(n)), n
