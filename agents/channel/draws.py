"""The channel's numbers from its uniforms: delays, delay steps and sensing noise (Box-Muller), in numpy.

Every transcendental step of a draw (``log1p``, ``sqrt``, ``cos``, ``sin``, powers,
the division and ceiling of a delay into steps) is here: the array forms below and
the scalar functions the engine's loops call (:data:`agents.channel.loops.KERNELS`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.channel.models import STEP_TOL
from agents.channel.streams import MAX_TRIES, P_DELAY, P_DUP_DELAY, P_NOISE, uniforms
from agents.channel.table import LinkTable


def radius(u1: NDArray) -> NDArray:
    """Box-Muller's radius of a uniform: 1 - u1 in (0, 1], so the log is finite."""
    return np.sqrt(-2.0 * np.log1p(-u1))


def angle(u2: NDArray) -> NDArray:
    """Box-Muller's angle of a uniform."""
    return 2.0 * np.pi * u2


def delay_steps(d: NDArray, dt: float) -> NDArray:
    """Steps from a message to its first usable step, as floats: ``ceil(d / dt)`` up to :data:`STEP_TOL`."""
    return np.maximum(np.ceil(d / dt - STEP_TOL), 0.0)


def uniform_delay(lo: NDArray, hi: NDArray, u: NDArray) -> NDArray:
    """A delay uniform on [lo, hi] from a uniform ``u`` in [0, 1)."""
    return lo + (hi - lo) * u


def pareto_delay(scale: NDArray, shape: NDArray, cap: NDArray, u: NDArray) -> NDArray:
    """A Pareto (type I) delay from a uniform ``u`` in [0, 1): ``scale / (1 - u) ** (1 / shape)``, at most ``cap``."""
    return np.minimum(scale / (1.0 - u) ** (1.0 / shape), cap)


def _normal_pair(key: NDArray, purpose: int, m: NDArray) -> tuple[NDArray, NDArray]:
    """Two independent standard normals per (key, m) by Box-Muller, from streams ``purpose`` and ``purpose + 1``."""
    rad = radius(uniforms(key, purpose, m))
    ang = angle(uniforms(key, purpose + 1, m))
    return rad * np.cos(ang), rad * np.sin(ang)


def draw_delays(tab: LinkTable, m: NDArray, copy: int = 0) -> NDArray:
    """Delay in seconds of each row's message m, shape (R, K) for ``m`` of shape (K,) or (R, K).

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
            val = pareto_delay(col["scale"], col["shape"], col["cap"], uniforms(key, base, mm))
        elif kind == "empirical":
            n = col["n_samples"]
            pick = np.minimum((uniforms(key, base, mm) * n).astype(np.int64), n - 1)
            val = np.take_along_axis(col["table"], pick, axis=1)
        else:  # normal, truncated at 0: the first non-negative of up to 2 * MAX_TRIES candidates
            val = _truncated_normal(key, mm, col["mean"], col["std"], base)
        out[rows] = val
    return out


def _truncated_normal(key: NDArray, m: NDArray, mean: NDArray, std: NDArray, base: int) -> NDArray:
    """``mean + std z`` for the first candidate z >= -mean / std of Box-Muller pairs ``(cos, sin)``, try by try.

    ``key``, ``mean`` and ``std`` have shape (R, 1), ``m`` (R, K); 0 where every candidate is negative
    (probability below 2^-32 for a mean >= 0). Only the draws still negative are redrawn, so the cost
    is that of one normal per message unless the mean is near 0.
    """
    shape = m.shape
    key, m = np.broadcast_to(key, shape).ravel(), m.ravel()
    mean, std = np.broadcast_to(mean, shape).ravel(), np.broadcast_to(std, shape).ravel()
    val = np.zeros(m.shape)
    todo = np.arange(m.size)
    for t in range(MAX_TRIES):
        if not todo.size:
            break
        rad = radius(uniforms(key[todo], base + 2 * t, m[todo]))
        ang = angle(uniforms(key[todo], base + 2 * t + 1, m[todo]))
        cand = mean[todo] + std[todo] * (rad * np.cos(ang))
        ok = cand >= 0
        val[todo[ok]] = cand[ok]
        bad = ~ok
        todo, rad, ang = todo[bad], rad[bad], ang[bad]
        cand = mean[todo] + std[todo] * (rad * np.sin(ang))
        ok = cand >= 0
        val[todo[ok]] = cand[ok]
        todo = todo[~ok]
    return val.reshape(shape)


def draw_noise(tab: LinkTable, rows: NDArray, m: NDArray, dim: int) -> NDArray:
    """Sensing noise of message m on each given row, shape (len(rows), dim); zero on noiseless rows."""
    rows = np.asarray(rows, dtype=np.int64)
    m = np.asarray(m, dtype=np.int64)
    out = np.zeros((len(rows), dim))
    std = tab.noise_std[rows]
    live = std > 0
    if not live.any():
        return out
    key, mm = tab.key[rows[live]], m[live]
    for c in range(0, dim, 2):
        z1, z2 = _normal_pair(key, P_NOISE + 2 * c, mm)
        out[live, c] = std[live] * z1
        if c + 1 < dim:
            out[live, c + 1] = std[live] * z2
    return out
