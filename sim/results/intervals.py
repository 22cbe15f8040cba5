"""Means over seeds and their 95 % Student-t intervals, without SciPy: a mean's, and a difference of two means'.

The step check of a noisy run (:func:`sim.results.convergence.judge_seeds`) and a sweep's cells
over their seeds use the same intervals; this module sits in the results layer so both can.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cache

import numpy as np


@cache
def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom.

    Bisection on the CDF, the density integrated by Simpson's rule on 4,001 points;
    accurate to about 1e-9, which is far below any interval it sets.
    """
    if df < 1:
        raise ValueError(f"df: must be >= 1, got {df}")
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)

    def cdf_above_half(x: float) -> float:
        t = np.linspace(0.0, x, 4001)
        f = c * (1 + t * t / df) ** (-(df + 1) / 2)
        h = x / 4000
        return float(h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum()))

    lo, hi = 0.0, 1.0
    while cdf_above_half(hi) < 0.475:
        hi *= 2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf_above_half(mid) < 0.475 else (lo, mid)
    return 0.5 * (lo + hi)


def mean_ci(values: Sequence[float | None]) -> tuple[float | None, float | None]:
    """Mean and 95 % Student-t half-width of ``values``; (None, None) if any is None, half-width None if n < 2."""
    if not values or any(v is None for v in values):
        return None, None
    a = np.array(values, dtype=float)
    mean = float(a.mean())
    if len(a) < 2:
        return mean, None
    return mean, float(t_quantile_975(len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))


def difference_ci(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """``mean(a) - mean(b)`` and the 95 % half-width of that difference (two samples, pooled Student t).

    The samples are taken as independent (the seeds' runs at two steps are different
    realizations), with a common variance: ``t(n_a + n_b - 2) * s_p * sqrt(1/n_a + 1/n_b)``.

    Raises
    ------
    ValueError
        When either sample has fewer than 2 values (no spread to judge by).
    """
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.size < 2 or y.size < 2:
        raise ValueError(f"a difference's interval needs 2 values in each sample, got {x.size} and {y.size}")
    df = x.size + y.size - 2
    pooled = ((x.size - 1) * x.var(ddof=1) + (y.size - 1) * y.var(ddof=1)) / df
    half = t_quantile_975(df) * math.sqrt(pooled * (1 / x.size + 1 / y.size))
    return float(x.mean() - y.mean()), float(half)
