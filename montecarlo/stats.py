"""Statistics of a Monte Carlo with intervals a control engineer can quote (NumPy, SciPy).

- Mean: ``mean +- z s / sqrt(n)`` (normal approximation, z = 1.96).
- Median and percentiles: distribution-free interval from order statistics (the binomial
  count of samples below the quantile, normal approximation to its ranks).
- Standard deviation: percentile bootstrap (``scipy.stats.bootstrap``, ``B = 400`` resamples,
  fixed seed, vectorised in batches of at most :data:`BOOTSTRAP_BATCH_BYTES`).
- Proportions (failure rate, win rate): Wilson score interval.

Failed runs (diverged or non-finite) are left out of metric statistics and counted in the
failure rate. Paired differences use the runs where both compensators are ok.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Z95 = 1.959963984540054

BOOTSTRAP_RESAMPLES = 400
BOOTSTRAP_BATCH_BYTES = 2**23
"""The most memory one vectorised call of a std bootstrap's statistic may take (the resampled
data, float64: 8 MiB, 8 resamples of 12 samples of 10,000 runs). SciPy's default is all
resamples at once: ``(samples, 400, runs)``, 0.4 GB for the 12 same-size samples of a
10,000-run summary, and memory a process has not touched before is slow to get on a virtual
machine (the first touch of 1 GiB took 8.7 s on the 2-core development VM, a second 0.2 s):
that was most of a summary's time (9.7 s of the 10,000-run command's 9.8 s tail; 3.1 s with
32 MiB batches, 1.4 s with 8 MiB). ``scipy.stats.bootstrap``'s ``batch`` bounds it without
changing the resamples (the same numbers, drawn in turn)."""


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion (``(nan, nan)`` when ``n == 0``)."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 or n successes the bound is exactly 0 or 1 (rounding would leave ~1e-17).
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)


def quantile_ci(x: np.ndarray, q: float, z: float = Z95, presorted: bool = False):
    """Distribution-free interval of the ``q`` quantile from order statistics (``presorted``:
    ``x`` is sorted already)."""
    n = x.size
    if n == 0:
        return (math.nan, math.nan)
    s = x if presorted else np.sort(x)
    half = z * math.sqrt(n * q * (1 - q))
    lo = int(max(0, math.floor(n * q - half)))
    hi = int(min(n - 1, math.ceil(n * q + half)))
    return (float(s[lo]), float(s[hi]))


def describe(x: np.ndarray, rng_seed: int = 0) -> dict[str, Any]:
    """Mean, std, median, p5, p95 of ``x`` with 95 % intervals, and ``n``."""
    return describe_many([x], rng_seed)[0]


def describe_many(samples, rng_seed: int = 0) -> list[dict[str, Any]]:
    """:func:`describe` of each sample, the std bootstraps of samples of one size batched into
    one ``scipy.stats.bootstrap`` call (the same resamples as one call each: every call draws
    them from ``default_rng(rng_seed)``), so that a summary's dozens of intervals cost about
    one."""
    xs = [np.asarray(x, np.float64) for x in samples]
    out = [_describe_without_std_ci(x) for x in xs]
    by_size: dict[int, list[int]] = {}
    for i, x in enumerate(xs):
        if x.size > 1 and np.ptp(x) > 0:
            by_size.setdefault(x.size, []).append(i)
        else:
            out[i]["std_ci"] = (0.0, 0.0) if x.size > 1 else (math.nan, math.nan)
    for rows in by_size.values():
        from scipy.stats import bootstrap

        # Centred (the std is shift-invariant), the sums of a single pass (np.std's
        # temporaries of every resample were most of a summary's time) lose nothing.
        data = np.stack([xs[i] - xs[i].mean() for i in rows])
        batch = BOOTSTRAP_BATCH_BYTES // (data.itemsize * data.size)
        res = bootstrap(
            (data,),
            _std_last_axis,
            vectorized=True,
            n_resamples=BOOTSTRAP_RESAMPLES,
            batch=min(max(batch, 1), BOOTSTRAP_RESAMPLES),
            method="percentile",
            rng=np.random.default_rng(rng_seed),
            axis=-1,
        )
        low = np.atleast_1d(res.confidence_interval.low)
        high = np.atleast_1d(res.confidence_interval.high)
        for r, i in enumerate(rows):
            out[i]["std_ci"] = (float(low[r]), float(high[r]))
    return out


def _std_last_axis(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Sample standard deviation (``ddof=1``) along the last axis, in one pass over ``v``."""
    assert axis in (-1, v.ndim - 1)
    n = v.shape[-1]
    total = v.sum(axis=-1)
    squares = np.einsum("...i,...i->...", v, v)
    return np.sqrt(np.maximum(squares - total * total / n, 0.0) / (n - 1))


def _describe_without_std_ci(x: np.ndarray) -> dict[str, Any]:
    n = x.size
    if n == 0:
        nan = math.nan
        return {"n": 0, **{k: nan for k in ("mean", "std", "median", "p5", "p95")}}
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if n > 1 else 0.0
    half = Z95 * std / math.sqrt(n)
    s = np.sort(x)
    return {
        "n": n,
        "mean": mean,
        "mean_ci": (mean - half, mean + half),
        "std": std,
        "median": float(np.median(s)),
        "median_ci": quantile_ci(s, 0.5, presorted=True),
        "p5": float(np.quantile(s, 0.05)),
        "p5_ci": quantile_ci(s, 0.05, presorted=True),
        "p95": float(np.quantile(s, 0.95)),
        "p95_ci": quantile_ci(s, 0.95, presorted=True),
    }


def paired(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """``a - b`` per run: its statistics, and the win rate ``P(a < b)`` (lower is better)."""
    return paired_many([(a, b)])[0]


def paired_many(pairs, rng_seed: int = 0) -> list[dict[str, Any]]:
    """:func:`paired` of each ``(a, b)``, bootstraps batched as :func:`describe_many`."""
    ds = [np.asarray(a, np.float64) - np.asarray(b, np.float64) for a, b in pairs]
    out = describe_many(ds, rng_seed)
    for d, o in zip(ds, out, strict=True):
        wins = int(np.sum(d < 0))
        o["win_rate"] = wins / d.size if d.size else math.nan
        o["win_rate_ci"] = wilson(wins, d.size)
    return out


def linear_fit(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Least-squares ``y = a + b x``: slope with its 95 % interval, intercept, ``n``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    n = x.size
    if n < 3:
        return {"n": n, "slope": math.nan, "slope_ci": (math.nan, math.nan)}
    xm, ym = x.mean(), y.mean()
    sxx = np.sum((x - xm) ** 2)
    slope = float(np.sum((x - xm) * (y - ym)) / sxx)
    intercept = float(ym - slope * xm)
    resid = y - intercept - slope * x
    se = math.sqrt(float(np.sum(resid**2)) / (n - 2) / sxx)
    return {
        "n": n,
        "slope": slope,
        "slope_ci": (slope - Z95 * se, slope + Z95 * se),
        "intercept": intercept,
    }
