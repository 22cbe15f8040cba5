"""The channel's numbers from its uniforms: delays, delay steps and sensing noise, in numpy and as scalars.

Every draw is made from operations IEEE 754 rounds exactly (``+ - * /``,
``sqrt``, ``floor``, ``ceil``) and the functions of :mod:`agents.channel.exact`
built from them, never numpy's or the C library's ``log``/``exp``/``cos``: so a
draw is the same number in an agent (the array forms here) and in the engine
(the scalar forms, compiled by :data:`agents.channel.loops.KERNELS`), on any CPU.
A normal is the ziggurat's (:mod:`agents.channel.normal`); a Pareto delay is
``scale exp(-log(w) / shape)`` for a uniform w in (0, 1).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.channel.exact import exp_array, exp_scalar, log_array, log_scalar
from agents.channel.models import STEP_TOL
from agents.channel.normal import normal_array
from agents.channel.streams import (
    MAX_TRIES,
    P_DELAY,
    P_DUP_DELAY,
    P_NOISE,
    open_uniforms,
    ordinals,
    purpose_stream,
    uniforms,
)
from agents.channel.table import LinkTable

MAX_DELAY_STEPS = 2.0**53
"""A delay's steps at most: beyond any run's end (such a copy never arrives), and an int64 without overflow."""


def delay_steps(d: NDArray, dt: float) -> NDArray:
    """Steps from a message to its first usable step, as floats: ``ceil(d / dt)`` up to :data:`STEP_TOL`."""
    return np.minimum(np.maximum(np.ceil(d / dt - STEP_TOL), 0.0), MAX_DELAY_STEPS)


def uniform_delay(lo: NDArray, hi: NDArray, u: NDArray) -> NDArray:
    """A delay uniform on [lo, hi] from a uniform ``u`` in [0, 1)."""
    return lo + (hi - lo) * u


def pareto_delay(scale: NDArray, shape: NDArray, cap: NDArray, w: NDArray) -> NDArray:
    """A Pareto (type I) delay from a uniform ``w`` in (0, 1): ``scale / w ** (1 / shape)``, at most ``cap``."""
    return np.minimum(scale * exp_array(-log_array(w) / shape), cap)


def pareto_delay_scalar(scale: float, shape: float, cap: float, w: float) -> float:
    """:func:`pareto_delay` of one uniform, the same operations (what the engine's loops call)."""
    return min(scale * exp_scalar(-log_scalar(w) / shape), cap)


def draw_delays(tab: LinkTable, m: NDArray, copy: int = 0) -> NDArray:
    """Delay in seconds of each row's message of ordinal m, shape (R, K) for ``m`` of shape (K,) or (R, K).

    ``copy`` 0 is the message itself, 1 its duplicate (independent draws).
    """
    m2 = np.broadcast_to(np.asarray(m), (tab.n, np.shape(m)[-1]))
    out = np.zeros(m2.shape)
    base = P_DELAY if copy == 0 else P_DUP_DELAY
    for kind, rows, col in tab.delay_groups:
        key, mm = tab.key[rows, None], m2[rows]
        if kind == "constant":
            val = np.broadcast_to(col["value"], mm.shape)
        elif kind == "uniform":
            lo, hi = col["low"], col["high"]
            val = uniform_delay(lo, hi, uniforms(key, base, mm))
        elif kind == "pareto":
            val = pareto_delay(col["scale"], col["shape"], col["cap"], open_uniforms(key, base, mm))
        elif kind == "empirical":
            n = col["n_samples"]
            pick = np.minimum((uniforms(key, base, mm) * n).astype(np.int64), n - 1)
            val = np.take_along_axis(col["table"], pick, axis=1)
        else:  # normal, truncated at 0: the first non-negative of up to 2 * MAX_TRIES candidates
            val = _truncated_normal(key, mm, col["mean"], col["std"], base)
        out[rows] = val
    return out


def _truncated_normal(key: NDArray, m: NDArray, mean: NDArray, std: NDArray, base: int) -> NDArray:
    """``mean + std z`` for the first candidate z >= -mean / std, candidate t drawn from purpose ``base + t``.

    ``key``, ``mean`` and ``std`` have shape (R, 1), ``m`` (R, K); 0 where all ``2 MAX_TRIES``
    candidates are negative (probability below 2^-32 for a mean >= 0). Only the draws still
    negative are redrawn, so the cost is that of one normal per message unless the mean is near 0.
    """
    shape = m.shape
    key, m = np.broadcast_to(key, shape).ravel(), m.ravel()
    mean, std = np.broadcast_to(mean, shape).ravel(), np.broadcast_to(std, shape).ravel()
    val = np.zeros(m.shape)
    todo = np.arange(m.size)
    for t in range(2 * MAX_TRIES):
        if not todo.size:
            break
        cand = mean[todo] + std[todo] * normal_array(purpose_stream(key[todo], base + t), m[todo])
        ok = cand >= 0
        val[todo[ok]] = cand[ok]
        todo = todo[~ok]
    return val.reshape(shape)


def draw_noise(tab: LinkTable, rows: NDArray, m: NDArray, dim: int) -> NDArray:
    """Sensing noise of the message of step m on each given row, shape (len(rows), dim); zero on noiseless rows.

    Component c of a row's message of ordinal j is ``std`` times the normal of counter j
    of purpose ``P_NOISE + c``.
    """
    rows = np.asarray(rows, dtype=np.int64)
    m = np.asarray(m, dtype=np.int64)
    out = np.zeros((len(rows), dim))
    std = tab.noise_std[rows]
    live = std > 0
    if not live.any():
        return out
    lr = rows[live]
    key, j = tab.key[lr], ordinals(tab.first[lr], tab.spacing[lr], m[live])
    for c in range(dim):
        out[live, c] = std[live] * normal_array(purpose_stream(key, P_NOISE + c), j)
    return out
