"""Confidence intervals: of a rate over trials, of a difference of rates, and over seeds.

Two levels of evidence, reported side by side:
- **pooled trials** (`wilson_interval`, `difference_interval`): every trial an independent
  draw. Where the seeds of a variant fly the same layouts, the pooled interval leaves out
  seed-to-seed variance, so it is narrower than what a new seed would show;
- **seeds** (`seed_interval`, `seed_difference_interval`, `seed_bootstrap_difference`): one
  number per seed (its rate), the interval over seeds. This is the interval a claim about a
  training recipe needs: a retrained seed is the replicate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats as scipy_stats


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, center - half), min(1.0, center + half))


def difference_interval(k1: int, n1: int, k2: int, n2: int,
                        z: float = 1.959964) -> tuple[float, float, float]:
    """(p1 - p2, low, high): the difference of two independent binomial proportions k1/n1 and
    k2/n2 with its 95 % hybrid score interval, built from the two Wilson intervals (method 10 of
    R. G. Newcombe, "Interval estimation for the difference between independent proportions",
    Statistics in Medicine 17, 1998; its examples: 56/70 - 48/80 gives 0.2 [0.0524, 0.3339],
    9/10 - 3/10 0.6 [0.1705, 0.8090]). For two policies flown on the same layouts it ignores
    the pairing, so it is conservative."""
    if n1 < 1 or n2 < 1:
        raise ValueError(f"both proportions need trials (got n1={n1}, n2={n2})")
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return (d, d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2),
            d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def seed_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) of one figure over seeds (one value per seed), with the Student t
    interval of the mean, n - 1 degrees of freedom. With one seed the bounds are NaN."""
    x = np.asarray(values, np.float64)
    if x.ndim != 1 or x.size < 1:
        raise ValueError(f"seed_interval needs one value per seed (got shape {x.shape})")
    mean = float(x.mean())
    if x.size < 2:
        return (mean, math.nan, math.nan)
    half = float(scipy_stats.t.ppf(0.5 + confidence / 2, x.size - 1) * x.std(ddof=1)
                 / math.sqrt(x.size))
    return (mean, mean - half, mean + half)


def seed_difference_interval(a: Sequence[float], b: Sequence[float],
                             confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean(a) - mean(b), low, high) over two independent sets of seeds, Welch's t interval
    (unequal variances, Welch-Satterthwaite degrees of freedom). Needs two seeds a side; with
    both variances zero the interval is the point."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.size < 2 or y.size < 2:
        raise ValueError(f"a seed-level difference needs >= 2 seeds per arm (got {x.size}, {y.size})")
    d = float(x.mean() - y.mean())
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    se = math.sqrt(vx + vy)
    if se == 0:
        return (d, d, d)
    dof = (vx + vy) ** 2 / (vx ** 2 / (x.size - 1) + vy ** 2 / (y.size - 1))
    half = float(scipy_stats.t.ppf(0.5 + confidence / 2, dof) * se)
    return (d, d - half, d + half)


def seed_bootstrap_difference(a: Sequence[float], b: Sequence[float], confidence: float = 0.95,
                              resamples: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """(mean(a) - mean(b), low, high): the percentile bootstrap over seeds, each arm's seeds
    resampled with replacement `resamples` times (a fixed `seed`, so the interval repeats).
    With few seeds a side it is narrower than Welch's interval; report it beside that one."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.size < 2 or y.size < 2:
        raise ValueError(f"a seed-level difference needs >= 2 seeds per arm (got {x.size}, {y.size})")
    rng = np.random.default_rng(seed)
    dx = x[rng.integers(0, x.size, (resamples, x.size))].mean(axis=1)
    dy = y[rng.integers(0, y.size, (resamples, y.size))].mean(axis=1)
    lo, hi = np.quantile(dx - dy, [0.5 - confidence / 2, 0.5 + confidence / 2])
    return (float(x.mean() - y.mean()), float(lo), float(hi))
