"""Band-limited sensing noise: an Ornstein-Uhlenbeck process sampled at a link's messages.

A link with ``noise_tau > 0`` adds to the message of ordinal n the value

    e_0 = w_0,   e_n = a e_{n-1} + c w_n,   a = exp(-h / tau),   c = sqrt(1 - a^2),

where ``w_n`` is the white draw the link makes for that message anyway
(:func:`agents.channel.draws.draw_noise`: ``std`` times the normal of counter n) and
``h`` the link's message spacing in seconds. That is the exact discretisation of an
OU process of stationary std ``std`` and correlation time ``tau``: its power does
not grow as the step shrinks, unlike white noise drawn at every step. ``a`` is
:func:`agents.channel.exact.exp_scalar`'s and ``c`` a correctly rounded square root,
so the coefficients, and every value, are the same bits in an agent (here, numpy and
Python floats) and in the engine (:func:`agents.channel.loops.ou_noise_loop`, compiled).
Each row's state (the last ordinal drawn and its value) is carried from call to call,
so a value depends on the ordinal only, never on how the run is chunked.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.channel.exact import exp_scalar
from agents.channel.normal import normal_array
from agents.channel.streams import P_NOISE, purpose_stream

WHITE = -1.0
"""The ``a`` of a row whose noise is drawn afresh per sample (no OU state)."""


def ou_coefficients(tau: NDArray, spacing: NDArray, dt: float) -> tuple[NDArray, NDArray]:
    """``(a, c)`` per row: ``exp(-spacing dt / tau)`` and ``sqrt(1 - a^2)``; :data:`WHITE` and 0 where tau is 0."""
    a = np.full(len(tau), WHITE)
    c = np.zeros(len(tau))
    for r in range(len(tau)):
        if tau[r] > 0:
            a[r] = exp_scalar(-(float(spacing[r]) * dt) / float(tau[r]))
            c[r] = math.sqrt(1.0 - a[r] * a[r])
    return a, c


class OUState:
    """Each row's OU noise state in an agent: the last ordinal drawn (-1: none) and its value per component.

    Parameters
    ----------
    n_rows, dim : int
    """

    def __init__(self, n_rows: int, dim: int) -> None:
        self.done = np.full(n_rows, -1, dtype=np.int64)
        self.state = np.zeros((n_rows, dim))

    def noise(self, key: NDArray, std: NDArray, a: NDArray, c: NDArray, rows: NDArray, ordinal: NDArray) -> NDArray:
        """The OU noise of the message of ``ordinal[i]`` on OU row ``rows[i]``, shape (n, dim).

        The ordinals of a row must not go back from one call (or entry) to the next: a
        sensor's held measurements only move forward (the sensing channel has no reorder).
        ``key``, ``std``, ``a``, ``c`` are the table's columns (all rows).
        """
        dim = self.state.shape[1]
        out = np.zeros((len(rows), dim))
        for r in np.unique(rows).tolist():
            at = np.flatnonzero(rows == r)
            want = ordinal[at].astype(np.int64)
            top, done = int(want.max()), int(self.done[r])
            if int(want.min()) < done or np.any(np.diff(want) < 0):
                raise ValueError(f"row {r}: OU noise asked for ordinal {int(want.min())} after {done}")
            # vals[n] is the value of ordinal done + n: row 0 the state kept, the rest drawn now.
            vals = np.empty((top - done + 1, dim))
            vals[0] = self.state[r]
            if top > done:
                j = np.arange(done + 1, top + 1, dtype=np.uint64)
                # The white draws w_n of draw_noise, for every ordinal the state passes through.
                w = np.stack([std[r] * normal_array(purpose_stream(key[r], P_NOISE + ch), j) for ch in range(dim)], 1)
                ar, cr = float(a[r]), float(c[r])
                for ch in range(dim):
                    e = float(self.state[r, ch])
                    col = w[:, ch].tolist()
                    for n in range(len(col)):
                        e = col[n] if done + 1 + n == 0 else ar * e + cr * col[n]
                        vals[n + 1, ch] = e
                self.done[r], self.state[r] = top, vals[-1]
            out[at] = vals[want - done]
        return out
