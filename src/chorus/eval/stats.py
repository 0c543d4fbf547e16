"""The statistics the reports use: Wilson intervals for success rates, an exact McNemar test and a
paired bootstrap for differences between two methods on the same scenes.

>>> lo, hi = wilson(0, 10)
>>> round(lo, 3), round(hi, 3)  # 0/10 is not "0 ± 0": the 95 % upper bound is 0.28
(0.0, 0.278)
>>> round(mcnemar_p(b=9, c=1), 4)  # 9 scenes only A solved, 1 only B
0.0215
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval (95 % by default) of a binomial proportion; (nan, nan) when n = 0."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0/n and n/n the bound is exactly 0 (1); in floating point center - half can land a hair above
    # it (5.6e-17 at 0/3), which would put the rate outside its own interval.
    lo = 0.0 if successes <= 0 else max(0.0, center - half)
    hi = 1.0 if successes >= n else min(1.0, center + half)
    return lo, hi


def mcnemar_p(b: int, c: int) -> float:
    """Two-sided exact McNemar test on paired binary outcomes: ``b`` pairs where only the first method
    succeeded, ``c`` where only the second did (the binomial test of b against b + c at 1/2)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_bootstrap(
    a: Sequence[float], b: Sequence[float], *, draws: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """Mean of ``a - b`` over paired scenes and its 95 % percentile-bootstrap interval (scenes resampled
    as pairs) -> (mean difference, low, high)."""
    x = np.asarray(a, float) - np.asarray(b, float)
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(draws, len(x)))].mean(axis=1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return float(x.mean()), float(lo), float(hi)


def bootstrap_mean(x: Sequence[float], *, draws: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Mean and its 95 % percentile-bootstrap interval (for half-credit scores)."""
    return paired_bootstrap(x, [0.0] * len(x), draws=draws, seed=seed)
