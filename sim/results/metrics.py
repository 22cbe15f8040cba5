"""Tracking, mean and consensus errors of a run, and their tail statistics.

Definitions, per time sample (positions ``x`` of shape (S, N, p), the average of
the references ``r_avg`` of shape (S, p)):

- tracking error: ``max_i |x_i - r_avg|`` (Euclidean per agent);
- mean error: ``|mean_i x_i - r_avg|``;
- consensus error: ``max_i |x_i - mean_j x_j|``.

Over the tail ``t >= tail_from``: the maxima of the three and the RMS (over
samples) of the tracking error. Settling time: the first sample time after which
the tracking error stays below 5 % of the largest reference magnitude
``max_{i,t} |r_i(t)|`` over the run (None if it never settles).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

SETTLING_FRACTION = 0.05


def tracking_error(x: NDArray, r_avg: NDArray) -> NDArray:
    """``max_i |x_i(t) - r_avg(t)|``, shape (S,); NaN where the state is NaN."""
    return np.linalg.norm(x - r_avg[:, None, :], axis=-1).max(axis=1)


def mean_error(x: NDArray, r_avg: NDArray) -> NDArray:
    """``|mean_i x_i(t) - r_avg(t)|``, shape (S,)."""
    return np.linalg.norm(x.mean(axis=1) - r_avg, axis=-1)


def consensus_error(x: NDArray) -> NDArray:
    """``max_i |x_i(t) - mean_j x_j(t)|``, shape (S,)."""
    return np.linalg.norm(x - x.mean(axis=1, keepdims=True), axis=-1).max(axis=1)


def settling_time(t: NDArray, err: NDArray, threshold: float) -> float | None:
    """First sample time after which ``err`` stays below ``threshold``; None if never."""
    above = ~(err < threshold)  # NaN counts as not settled
    if above[-1]:
        return None
    idx = np.flatnonzero(above)
    return float(t[0]) if len(idx) == 0 else float(t[idx[-1] + 1])


def summarise(t: NDArray, x: NDArray, r: NDArray, r_avg: NDArray, tail_from: float, diverged: bool) -> dict[str, Any]:
    """The ``metrics`` block of ``summary.json``.

    Parameters
    ----------
    t : ndarray, shape (S,)
    x, r : ndarray, shape (S, N, p)
    r_avg : ndarray, shape (S, p)
    tail_from : float
    diverged : bool

    Returns
    -------
    dict
        ``tracking_error_max_tail``, ``tracking_error_rms_tail``,
        ``mean_error_max_tail``, ``consensus_error_max_tail``, ``settling_time``,
        ``diverged``; a tail statistic is None when the tail holds no finite sample
        (a run that diverged or stopped before ``tail_from``).
    """
    te, me, ce = tracking_error(x, r_avg), mean_error(x, r_avg), consensus_error(x)
    tail = t >= tail_from - 1e-9
    scale = float(np.nanmax(np.linalg.norm(r, axis=-1))) if np.isfinite(r).any() else 0.0

    def tail_stat(a: NDArray, fn: str) -> float | None:
        seg = a[tail]
        if len(seg) == 0 or not np.isfinite(seg).all():
            return None
        val = float(seg.max()) if fn == "max" else float(math.sqrt(np.mean(seg**2)))
        return val

    return {
        "tracking_error_max_tail": tail_stat(te, "max"),
        "tracking_error_rms_tail": tail_stat(te, "rms"),
        "mean_error_max_tail": tail_stat(me, "max"),
        "consensus_error_max_tail": tail_stat(ce, "max"),
        "settling_time": None if diverged else settling_time(t, te, SETTLING_FRACTION * scale),
        "diverged": bool(diverged),
    }


def covered_samples(x: NDArray) -> int:
    """How many leading samples have every agent's state finite (what a stopped run covered)."""
    ok = np.isfinite(x).all(axis=tuple(range(1, x.ndim)))
    return len(ok) if ok.all() else int(np.argmin(ok))


def run_metrics(
    t: NDArray, x: NDArray, r: NDArray, r_avg: NDArray, tail_from: float, diverged: bool, complete: bool
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``metrics`` block of a run, and ``metrics_over``: the samples the metrics cover.

    A complete (or diverged) run is measured over all its samples, as
    :func:`summarise` does. One that stopped early (interrupted, an agent lost or
    failed) is measured over the leading samples at which every agent's state is
    known, and ``metrics_over`` says so: ``samples`` of ``of``, ``until_s`` (the
    last covered sample time) and ``partial``. Its tail statistics are None if
    those samples do not reach ``tail_from``.
    """
    S = len(t) if complete or diverged else covered_samples(x)
    over = {"samples": S, "of": len(t), "until_s": float(t[S - 1]) if S else None, "partial": S < len(t)}
    if S == len(t):
        return summarise(t, x, r, r_avg, tail_from, diverged), over
    if S == 0:
        empty = dict.fromkeys(
            ("tracking_error_max_tail", "tracking_error_rms_tail", "mean_error_max_tail", "consensus_error_max_tail")
        )
        return {**empty, "settling_time": None, "diverged": False}, over
    return summarise(t[:S], x[:S], r[:S], r_avg[:S], tail_from, False), over
