"""What the channel does to each message: offered, lost (Bernoulli or Gilbert-Elliott), delayed, duplicated.

:func:`message_fates` is the one place the per-message draws are made in numpy;
the engine's loop form (:func:`agents.channel.loops.fates_loop`) gives the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.channel.draws import delay_steps, draw_delays
from agents.channel.streams import P_DUP, P_LOSS, P_STATE, ordinals, uniforms
from agents.channel.table import LinkTable


def offered_steps(tab: LinkTable, m: NDArray) -> NDArray:
    """Whether each row's sender offers a message at steps ``m``, shape (R, K)."""
    m = np.asarray(m)
    out = np.empty((tab.n, len(m)), dtype=bool)
    for (per, off, ev), rows in tab.timing:
        out[rows] = ((m - off) % per == 0) & (m >= off) & (m % ev == 0)
    return out


def gilbert_elliott_states(
    u_tr: NDArray, offered: NDArray, p: NDArray, r: NDArray, bad0: NDArray
) -> tuple[NDArray, NDArray]:
    """States found by each message and the state after the last, for rows of transition draws.

    Parameters
    ----------
    u_tr : ndarray, shape (R, K)
        Transition draws per message step.
    offered : ndarray of bool, shape (R, K)
        Steps at which a message is offered; the chain moves only at those.
    p, r : ndarray, shape (R,)
        Good -> bad and bad -> good probabilities.
    bad0 : ndarray of bool, shape (R,)
        State before the first step.

    Returns
    -------
    bad : ndarray of bool, shape (R, K)
        The state each step's message finds (before its own transition).
    bad_end : ndarray of bool, shape (R,)
    """
    R, K = u_tr.shape
    to_bad = u_tr < p[:, None]  # a good chain goes bad
    to_good = u_tr < r[:, None]  # a bad chain comes back
    # Each step either sets the state whatever it was (bad: to_bad & ~to_good; good: ~to_bad & to_good),
    # toggles it (both) or keeps it (neither); the chain is a scan of these, vectorised: the state after
    # step k is the last set value up to k, flipped once per toggle since.
    set_bad = offered & to_bad & ~to_good
    set_good = offered & ~to_bad & to_good
    toggle = offered & to_bad & to_good
    is_set = set_bad | set_good
    cols = np.arange(K)
    last_set = np.maximum.accumulate(np.where(is_set, cols, -1), axis=1)
    rows = np.arange(R)[:, None]
    base = np.where(last_set >= 0, set_bad[rows, np.maximum(last_set, 0)], bad0[:, None])
    tog = np.cumsum(toggle, axis=1)
    tog_at_set = np.where(last_set >= 0, tog[rows, np.maximum(last_set, 0)], 0)
    after = base ^ ((tog - tog_at_set) % 2 == 1)  # state after each step's transition
    before = np.concatenate([bad0[:, None], after[:, :-1]], axis=1)
    return before, after[:, -1] if K else bad0


@dataclass(frozen=True)
class Fates:
    """What the channel does to messages ``m0 .. m0 + K - 1`` of every row, drawn as :meth:`Schedule.advance` draws.

    Attributes
    ----------
    m0 : int
    offered, lost : ndarray of bool, shape (R, K)
        Whether the sender offers message m (it updates then and, on the sensing
        channel, ``m % every == 0``), and whether the channel loses it.
    delay, dup_delay : ndarray of float, shape (R, K)
        Delay in seconds of the message and of its duplicate (0 where there is none).
    usable, dup_usable : ndarray of int64, shape (R, K)
        Step from which that copy is usable, ``m + ceil(delay / dt)`` (-1 where there is none).
    duplicate : ndarray of bool, shape (R, K)
        Whether a second copy arrives.
    bad : ndarray of bool, shape (R,)
        Gilbert-Elliott state after message ``m0 + K - 1`` (pass it to the next call).
    """

    m0: int
    offered: NDArray
    lost: NDArray
    delay: NDArray
    usable: NDArray
    duplicate: NDArray
    dup_delay: NDArray
    dup_usable: NDArray
    bad: NDArray


def message_fates(tab: LinkTable, m0: int, K: int, dt: float, bad: NDArray | None = None) -> Fates:
    """Loss, delay and duplication of messages ``m0 .. m0 + K - 1`` on every row of ``tab``.

    The one place the channel's per-message draws are made: :meth:`Schedule.advance`
    turns them into what is held at each step, and an agent's realtime receiver
    applies them in wall-clock time (a Gilbert-Elliott chain must be drawn in
    order from message 0, passing ``bad`` on from one call to the next).

    Parameters
    ----------
    tab : LinkTable
    m0, K : int
        First message step and number of steps.
    dt : float
        Step size (for the usable-from steps).
    bad : ndarray of bool, shape (R,), optional
        Gilbert-Elliott state before ``m0`` (default: every chain good, as at step 0).
    """
    R = tab.n
    m = np.arange(m0, m0 + K, dtype=np.int64)
    mm = m[None, :]
    bad0 = np.zeros(R, dtype=bool) if bad is None else np.asarray(bad, dtype=bool)
    offered = offered_steps(tab, m)
    j = ordinals(tab.first[:, None], tab.spacing[:, None], mm)  # each draw's counter: the message's ordinal
    none = np.zeros((R, K), dtype=bool)
    bad_end = bad0 & tab.loss[0] if tab.loss else bad0  # only a Gilbert-Elliott row has a chain, as in fates_loop
    if tab.any_loss:
        ge, p, r, lb, lg = tab.loss
        if ge.any():
            state, bad_end = gilbert_elliott_states(uniforms(tab.key[:, None], P_STATE, j), offered, p, r, bad0 & ge)
            bad_end = bad_end & ge  # only a Gilbert-Elliott row has a chain
        else:
            state = none.copy()
        state &= ge[:, None]
        p_loss = np.where(state, lb[:, None], lg[:, None])
        lost = offered & (uniforms(tab.key[:, None], P_LOSS, j) < p_loss)
    else:
        lost = none
    sent = offered & ~lost
    any_delay = bool(tab.delay_groups)
    zero = np.zeros((R, K))

    def usable_from(d: NDArray, has: NDArray) -> NDArray:
        steps = delay_steps(d, dt).astype(np.int64)
        return np.where(has, mm + steps, -1)

    delay = np.where(sent, draw_delays(tab, j), 0.0) if any_delay else zero
    if bool((tab.duplicate > 0).any()):
        dup = sent & (uniforms(tab.key[:, None], P_DUP, j) < tab.duplicate[:, None])
    else:
        dup = none
    dup_delay = np.where(dup, draw_delays(tab, j, copy=1), 0.0) if any_delay and dup.any() else zero
    return Fates(
        m0, offered, lost, delay, usable_from(delay, sent), dup, dup_delay, usable_from(dup_delay, dup), bad_end
    )
