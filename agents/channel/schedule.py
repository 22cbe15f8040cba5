"""What every receiver holds at each step, chunk by chunk, from the messages' fates; what is counted.

:class:`Schedule` does it in numpy (an agent's lockstep receiver), :class:`LoopSchedule`
with the loops of :mod:`agents.channel.loops` (the engine, compiled): the same
schedule and counts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.counts import EDGES, LinkCounts, add_bins, delay_bins
from agents.channel.fates import Fates, message_fates
from agents.channel.loops import loop_columns
from agents.channel.table import LinkTable

STALE_LOG_MAX = 1000  # stale intervals logged per schedule (all are counted)


@dataclass
class ScheduleChunk:
    """The schedule of steps ``k0 .. k0 + K - 1`` on every row.

    Attributes
    ----------
    k0 : int
    held : ndarray of int64, shape (R, K)
        Message step held at each step (-1: nothing held yet).
    active : ndarray of bool, shape (R, K)
        Whether the held message enters the receiver's sums (held and not stale).
    """

    k0: int
    held: NDArray
    active: NDArray

    def changes(self, prev_held: NDArray) -> tuple[NDArray, NDArray]:
        """(step offset, row) of every change of the held message, sorted by step, then row.

        ``prev_held`` is the held message before ``k0``.
        """
        h = self.held
        chg = np.empty(h.shape, dtype=bool)
        chg[:, 0] = h[:, 0] != prev_held
        chg[:, 1:] = h[:, 1:] != h[:, :-1]
        c, r = np.nonzero(chg.T)
        return c, r


class Schedule:
    """What every receiver holds at each step, chunk by chunk; counts what happened.

    The engine advances one over all links of a batch, an agent one over its own
    incoming links; both get the same held messages and the same counts for a
    link, whatever their chunk lengths (every draw is indexed by message step).

    Parameters
    ----------
    tab : LinkTable
    dt : float
    n_steps : int
        Steps of the run: arrivals at or after it are never delivered.
    fates : callable, optional
        What draws the messages' fates, as :func:`message_fates` (the default) is
        called; the engine passes its compiled :func:`fates_loop`, the same draws.
    log_groups : ndarray of int, shape (R,), optional
        Each row's group (the engine's: its variant): the stale log keeps the first
        :data:`STALE_LOG_MAX` intervals of each group, as each group's schedule alone
        would. None: one group.
    """

    def __init__(
        self,
        tab: LinkTable,
        dt: float,
        n_steps: int,
        fates: Callable[..., Fates] | None = None,
        log_groups: NDArray | None = None,
    ) -> None:
        self.tab = tab
        self._fates = fates or message_fates
        self.dt = float(dt)
        self.n_steps = int(n_steps)
        self.k = 0
        R = tab.n
        self.held = np.full(R, -1, dtype=np.int64)
        self.was_stale = np.zeros(R, dtype=bool)
        # Stale intervals as (row, first stale step, first fresh step or -1 while open), the first STALE_LOG_MAX.
        self.stale_log: list[list[int]] = []
        self._open: dict[int, int] = {}
        self._log_groups = None if log_groups is None else np.asarray(log_groups, dtype=np.int64).tolist()
        self._logged: dict[int, int] = {}  # intervals logged per group (with groups)
        self.bad = np.zeros(R, dtype=bool)
        self.counts = LinkCounts.zeros(R)
        # Copies in flight: row, usable-from step, message step.
        self._pend_r = np.zeros(0, dtype=np.int64)
        self._pend_a = np.zeros(0, dtype=np.int64)
        self._pend_m = np.zeros(0, dtype=np.int64)
        self._any_dup = bool((tab.duplicate > 0).any())
        self._any_delay = bool(tab.delay_groups)
        self._any_stale = bool(np.isfinite(tab.stale_steps).any())
        self._arrived = np.zeros(R, dtype=np.int64)
        self.last_max_delay_steps = 0

    def advance(self, K: int) -> ScheduleChunk:
        """The schedule of the next ``K`` steps (from ``self.k``), and the counts updated by it."""
        t, cnt = self.tab, self.counts
        R, k0 = t.n, self.k
        K = max(0, min(K, self.n_steps - k0))
        m = np.arange(k0, k0 + K, dtype=np.int64)
        fates = self._fates(t, k0, K, self.dt, self.bad)
        self.bad = fates.bad
        offered, lost = fates.offered, fates.lost
        sent = offered & ~lost
        cnt.offered += offered.sum(axis=1)
        cnt.lost += lost.sum(axis=1)
        if self._any_delay or self._any_dup:
            best = self._arrivals(fates, m, k0, K)
        else:
            # Every copy is usable at its own step and is the newest there: nothing pends or is discarded.
            n_sent = sent.sum(axis=1)
            cnt.delivered += n_sent
            cnt.delay_hist[:, 0] += n_sent
            self.last_max_delay_steps = 0
            best = np.where(sent, m[None, :], -1)
        slot_has = best >= 0
        held = np.empty((R, K), dtype=np.int64)
        used = np.zeros(R, dtype=np.int64)
        ro = t.reorder
        if (~ro).any():
            nr = ~ro if ro.any() else slice(None)
            h = np.maximum.accumulate(np.concatenate([self.held[nr, None], best[nr]], axis=1), axis=1)
            held[nr] = h[:, 1:]
            used[nr] = (best[nr] > h[:, :-1]).sum(axis=1)
        if ro.any():
            cols = np.maximum.accumulate(np.where(slot_has[ro], np.arange(K), -1), axis=1)
            fill = np.take_along_axis(best[ro], np.maximum(cols, 0), axis=1)
            held[ro] = np.where(cols >= 0, fill, self.held[ro, None])
            used[ro] = slot_has[ro].sum(axis=1)
        cnt.discarded_old += self._arrived - used if self._any_delay or self._any_dup else 0
        # Freshness.
        has = held >= 0
        if self._any_stale:
            active = has & ((m[None, :] - held) <= t.stale_steps[:, None])
            stale = has & ~active
            prev = np.concatenate([self.was_stale[:, None], stale], axis=1)
            rise = prev[:, 1:] & ~prev[:, :-1]
            cnt.stale_intervals += rise.sum(axis=1)
            fall = ~prev[:, 1:] & prev[:, :-1]
            if rise.any() or fall.any():
                self._log_intervals(rise, fall, k0)
            cnt.stale_steps += stale.sum(axis=1)
            if K:
                self.was_stale = stale[:, -1].copy()
        else:
            active = has
        if K:
            self.held = held[:, -1].copy()
        self.k = k0 + K
        return ScheduleChunk(k0, held, active)

    def _arrivals(self, fates: Fates, m: NDArray, k0: int, K: int) -> NDArray:
        """The newest copy usable at each step of this chunk, from the messages' fates.

        Counts the copies delivered within the run and their delays; copies usable after
        this chunk pend. Returns ``best`` (R, K): the largest message step of the copies
        that become usable at each step (-1: none); ``self._arrived`` their number per row.
        """
        cnt, R = self.counts, self.tab.n
        sent = fates.offered & ~fates.lost
        # Per copy (original, duplicate): what counts, as (R, K) matrices; the counts are sums along
        # the steps, which do not depend on how the run is chunked.
        copies = [(sent, fates.delay, fates.usable), (fates.duplicate, fates.dup_delay, fates.dup_usable)]
        ev_r, ev_a, ev_m, ev_s = [], [], [], []
        for n, (mask, d, a) in enumerate(copies):
            keep_m = mask & (a < self.n_steps)
            n_kept = keep_m.sum(axis=1)
            if n == 0:
                cnt.delivered += n_kept
            else:
                cnt.duplicated += n_kept
            rr, cc = np.nonzero(keep_m)
            if self._any_delay:
                # Whole nanoseconds add exactly in float64 (below 2^53 ns per row and chunk), in any order.
                cnt.delay_sum_ns += np.where(keep_m, np.rint(d * 1e9), 0.0).sum(axis=1).astype(np.int64)
                np.maximum(cnt.delay_max, np.where(keep_m, d, 0.0).max(axis=1, initial=0.0), out=cnt.delay_max)
                add_bins(cnt.delay_hist, rr, delay_bins(d[rr, cc]))
            else:
                cnt.delay_hist[:, 0] += n_kept
            ev_r.append(rr)
            ev_a.append(a[rr, cc])
            ev_m.append(m[cc])
            ev_s.append(a[rr, cc] - m[cc])
        er_in, ea_in, em_in, steps_in = (np.concatenate(v) for v in (ev_r, ev_a, ev_m, ev_s))
        # The sender's state of step m must be kept this long for a copy drawn now to be read on arrival.
        self.last_max_delay_steps = int(steps_in.max()) if len(steps_in) else 0
        ar = np.concatenate([self._pend_r, er_in])
        aa = np.concatenate([self._pend_a, ea_in])
        am = np.concatenate([self._pend_m, em_in])
        now = aa < k0 + K
        self._pend_r, self._pend_a, self._pend_m = ar[~now], aa[~now], am[~now]
        ar, aa, am = ar[now], aa[now], am[now]
        best = np.full(R * K, -1, dtype=np.int64)
        np.maximum.at(best, ar * K + (aa - k0), am)
        self._arrived = np.bincount(ar, minlength=R)
        return best.reshape(R, K)

    def _log_intervals(self, rise: NDArray, fall: NDArray, k0: int) -> None:
        """Record where stale intervals open and close (rises and falls of shape (R, K)), in step order."""
        rr, cc = np.nonzero(rise | fall)
        order = np.lexsort((rr, cc))
        groups, logged = self._log_groups, self._logged
        for r, c in zip(rr[order].tolist(), cc[order].tolist(), strict=True):
            if rise[r, c]:
                g = 0 if groups is None else groups[r]
                if (len(self.stale_log) if groups is None else logged.get(g, 0)) < STALE_LOG_MAX:
                    logged[g] = logged.get(g, 0) + 1
                    self._open[r] = len(self.stale_log)
                    self.stale_log.append([r, k0 + c, -1])
            elif r in self._open:
                self.stale_log[self._open.pop(r)][2] = k0 + c

    def stale_log_array(self) -> NDArray:
        """The logged stale intervals, shape (n, 3): row, first stale step, first fresh step (-1: still stale)."""
        return np.array(self.stale_log, dtype=np.int64).reshape(-1, 3)

    def max_delay_steps(self) -> int:
        """Largest ``usable-from - message step`` of any copy still in flight (0 if none)."""
        if not len(self._pend_a):
            return 0
        return int((self._pend_a - self._pend_m).max())

    def in_flight(self) -> NDArray:
        """Copies in flight per row (originals and duplicates not yet usable)."""
        return np.bincount(self._pend_r, minlength=self.tab.n)


class LoopSchedule(Schedule):
    """A :class:`Schedule` advanced by the loops of :func:`bind` (compiled by the engine): the same schedule and counts.

    Parameters
    ----------
    tab : LinkTable
    dt : float
    n_steps : int
    loops : dict
        :func:`bind`'s result (``numba.njit``-wrapped in the engine).
    log_groups : ndarray of int, shape (R,), optional
        As :class:`Schedule`'s.
    """

    def __init__(
        self, tab: LinkTable, dt: float, n_steps: int, loops: dict[str, Any], log_groups: NDArray | None = None
    ) -> None:
        super().__init__(tab, dt, n_steps, log_groups=log_groups)
        self._loops = loops
        self._cols = loop_columns(tab)
        self._flags = np.array([self._any_delay, self._any_dup, self._any_stale])
        self._pend = np.zeros((3, 0), dtype=np.int64)
        self._dmax = self.counts.delay_max
        self._ints = np.zeros((8, tab.n), dtype=np.int64)
        code, par = self._cols[6], self._cols[7]
        # Constant delays (or none) only: a row's every copy falls in one histogram bin, judged once here.
        self._const_bins = delay_bins(np.where(code == 0, par[:, 0], 0.0)) if bool((code <= 0).all()) else None
        self._edges = np.concatenate([EDGES[:-1], np.full(512 - len(EDGES) + 1, np.inf)])  # delay_bins_loop's

    def advance(self, K: int) -> ScheduleChunk:
        """The schedule of the next ``K`` steps, as :meth:`Schedule.advance` gives it."""
        t, cnt = self.tab, self.counts
        R, k0 = t.n, self.k
        K = max(0, min(K, self.n_steps - k0))
        fate_flags, fate_delays = np.empty((3, R, K), dtype=bool), np.empty((2, R, K))
        fate_usable = np.empty((2, R, K), dtype=np.int64)
        self._loops["fates_loop"](*self._cols, k0, self.dt, self.bad, fate_flags, fate_delays, fate_usable)
        n_new = 2 * R * K if self._any_delay or self._any_dup else 0
        held, active = np.empty((R, K), dtype=np.int64), np.empty((R, K), dtype=bool)
        new_pend = np.empty((3, self._pend.shape[1] + n_new), dtype=np.int64)
        n_kept_max = n_new if self._any_delay else 0
        kept_r, kept_d = np.empty(n_kept_max, dtype=np.int64), np.empty(n_kept_max)
        kept_n = np.zeros(R, dtype=np.int64)
        ev = np.empty((3, R * K if self._any_stale else 0), dtype=np.int64)
        ints = self._ints
        ints[:] = 0
        n_pend, n_kept, n_ev, max_steps = self._loops["schedule_loop"](
            k0, self.n_steps, fate_flags, fate_delays, fate_usable, t.reorder, t.stale_steps, self._flags, self.held,
            self.was_stale, self._pend, ints, cnt.delay_max, held, active, new_pend, kept_r, kept_d, kept_n, ev,
        )  # fmt: skip
        for n, name in enumerate(LinkCounts.FIELDS[:8]):
            getattr(cnt, name)[:] += ints[n]
        if self._any_delay and self._const_bins is not None:
            cnt.delay_hist[np.arange(R), self._const_bins] += np.bincount(kept_r[:n_kept], minlength=R).astype(
                cnt.delay_hist.dtype
            )
        elif self._any_delay:
            bins = np.empty(n_kept, dtype=np.int64)
            self._loops["delay_bins_loop"](self._edges, kept_d[:n_kept], bins)
            add_bins(cnt.delay_hist, kept_r[:n_kept], bins)
        else:
            cnt.delay_hist[:, 0] += kept_n.astype(cnt.delay_hist.dtype)
        self._pend = new_pend[:, :n_pend]
        self._pend_r, self._pend_a, self._pend_m = self._pend
        self.last_max_delay_steps = int(max_steps)
        if n_ev:
            rise, fall = np.zeros((R, K), dtype=bool), np.zeros((R, K), dtype=bool)
            r_, c_, up = ev[0, :n_ev], ev[1, :n_ev], ev[2, :n_ev].astype(bool)
            rise[r_[up], c_[up]] = True
            fall[r_[~up], c_[~up]] = True
            self._log_intervals(rise, fall, k0)
        self.k = k0 + K
        return ScheduleChunk(k0, held, active)
