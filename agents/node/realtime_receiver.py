"""The realtime receiver: what an agent holds of each neighbour, the channel model's draws in wall-clock seconds.

:class:`RealtimeReceiver` takes deliveries as the lockstep
:class:`agents.node.receiver.Receiver` does (the same checks, the same counts)
and applies the same fates in seconds: a message is held back until its send
time plus its drawn delay, a duplicate copy has its own delay, lost and
unoffered messages are never used, and a held message older than
``stale_after`` seconds leaves the sums. :func:`receiver_for` makes the
receiver of a run's time mode.
"""

from __future__ import annotations

import heapq
import itertools
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.counts import LinkCounts, delay_histogram
from agents.channel.schedule import STALE_LOG_MAX
from agents.model.spec import AgentSpec
from agents.node import incoming
from agents.node.incoming import Counters, Row
from agents.node.receiver import Receiver
from agents.transport.interface import Delivery

# Delays binned into a link's histogram at once (integer counts: the same totals in any batching); a few
# hundred cost a few dozen microseconds, where a chunk's worth, in the step that draws the next chunk, costs ms.
_DELAY_FLUSH = 512
# The per-row tally: the LinkCounts fields it counts, in this order (the last is a float).
_TALLY = ("offered", "lost", "delivered", "duplicated", "discarded_old", "stale_intervals", "stale_steps",
          "delay_sum_ns", "delay_max")  # fmt: skip
_OFFERED, _LOST, _DELIVERED, _DUPLICATED, _DISCARDED_OLD, _STALE_INTERVALS, _STALE_STEPS, _DELAY_SUM_NS, _DELAY_MAX = (
    range(len(_TALLY))
)


class RealtimeReceiver(Receiver):
    """What one agent holds of each neighbour in realtime: the channel model's draws in wall-clock seconds.

    A message of step m sent at ``sent`` (the sender's stamp) is usable from
    ``sent + delay`` (its drawn delay, on top of the transport's own latency);
    a duplicate copy from ``sent + dup_delay``. At each step the agent holds, per
    neighbour, the newest usable message (with ``reorder``: the one released
    last), and uses it while ``now - sent <= stale_after``. Counts as
    :class:`agents.channel.counts.LinkCounts`, with ``stale_steps`` the agent steps
    during which a link's held message was too old.
    """

    realtime = True

    def _init_mode(self) -> None:
        self._counts = LinkCounts.zeros(len(self.rows))
        # The counts as Python numbers, one list per row (:data:`_TALLY`), copied into ``_counts`` when read:
        # an element of a numpy array costs about half a microsecond to add to, and there are a few per message.
        self._tally = [[0] * (len(_TALLY) - 1) + [0.0] for _ in self.rows]
        self._seq = itertools.count()
        self._stale_log: list[list[int]] = []
        self._open_stale: dict[int, int] = {}
        self._all_heard = False  # every link has delivered a message (``newest`` never goes back): see unheard

    def _horizon(self, k: int) -> int:
        """Unused in realtime: a step is judged against this agent's clock (:meth:`_clock_horizon`)."""
        return self.n_steps

    def _accept(self, row: Row, m: int, msg: Any, d: Delivery, k: int) -> None:
        f = row.fates.get(m)
        if f is None or not f[0]:  # no longer known, or not an offered step (a measurement not taken)
            return
        tally = self._tally[row.r]
        tally[_OFFERED] += 1
        if f[1]:
            tally[_LOST] += 1
            return
        sent = d.sent if math.isfinite(d.sent) else d.received
        heapq.heappush(row.queue, (sent + f[2], next(self._seq), m, 0, f[2], sent, msg))
        if f[4]:
            heapq.heappush(row.queue, (sent + f[5], next(self._seq), m, 1, f[5], sent, msg))

    def begin(self, k: int, now: float = math.nan) -> None:
        """Enter step k at wall-clock time ``now``: release the copies due, hold, and judge freshness."""
        tallies = self._tally
        for r, row in enumerate(self.rows):
            q = row.queue
            if q and q[0][0] <= now:
                n, best = 0, None
                tally = tallies[r]
                while q and q[0][0] <= now:
                    _, _, m, copy, delay, sent, msg = heapq.heappop(q)
                    n += 1
                    tally[_DUPLICATED if copy else _DELIVERED] += 1
                    tally[_DELAY_SUM_NS] += round(delay * 1e9)  # as the schedule sums them: whole nanoseconds
                    if delay > tally[_DELAY_MAX]:
                        tally[_DELAY_MAX] = delay
                    row.delays.append(delay)
                    if best is None or m > best[0]:
                        best = (m, sent, msg)
                assert best is not None
                used = 0
                if row.reorder or best[0] > row.held_m:
                    self._hold(r, row, *best)
                    used = 1
                tally[_DISCARDED_OLD] += n - used
                if len(row.delays) >= _DELAY_FLUSH:
                    self._flush(r, row)
            if row.held_m >= 0:
                fresh = now - row.held_sent <= row.stale_after
                if not fresh:
                    tally = tallies[r]
                    tally[_STALE_STEPS] += 1
                    if not row.was_stale:
                        tally[_STALE_INTERVALS] += 1
                        if len(self._stale_log) < STALE_LOG_MAX:
                            self._open_stale[r] = len(self._stale_log)
                            self._stale_log.append([r, k, -1])
                elif row.was_stale and r in self._open_stale:
                    self._stale_log[self._open_stale.pop(r)][2] = k
                row.was_stale = not fresh
                row.act = fresh and not row.lost

    def _hold(self, r: int, row: Row, m: int, sent: float, msg: Any) -> None:
        row.held_m, row.held_sent = m, sent
        if self._alg == 2:
            row.held_value = msg
        elif row.noisy:
            noise = self.noise_of(np.array([r]), np.array([m]))[0].tolist()
            row.held_value = [a + n for a, n in zip(msg.x, noise, strict=True)]
        else:
            row.held_value = msg.x

    def _flush(self, r: int, row: Row) -> None:
        if row.delays:
            self._counts.delay_hist[r] += delay_histogram(np.array(row.delays))
            row.delays.clear()

    def values(self, k: int, now: float = math.nan) -> list[Any]:
        """What the agent uses of each neighbour at step k (None where not active); records the data's ages."""
        out: list[Any] = []
        ages = self.ages
        for row in self.rows:
            if row.act:
                out.append(row.held_value)
                ages.append(now - row.held_sent)
            else:
                out.append(None)
        return out

    def unheard(self, k: int) -> list[int]:
        """Neighbours that publish by step k (from their offset on) and from which nothing has come yet."""
        if self._all_heard:  # asked at every step: once each link has been heard, the answer stays empty
            return []
        rows = self.rows
        self._all_heard = all(row.newest >= 0 for row in rows)
        return [row.j for row in rows if row.newest < 0 and k >= row.offset and not row.lost]

    def silent(self, now: float, timeout_s: float) -> tuple[int, float, int] | None:
        """(neighbour, seconds since its last message, its last step) of the first one silent beyond ``timeout_s``."""
        for row in self.rows:
            if row.newest >= 0 and now - row.last_arrival > timeout_s and not row.lost:
                return row.j, now - row.last_arrival, row.newest
        return None

    @property
    def counts(self) -> LinkCounts:
        """What happened on each incoming link so far."""
        cnt = self._counts
        for r, row in enumerate(self.rows):
            self._flush(r, row)
            for name, val in zip(_TALLY, self._tally[r], strict=True):
                getattr(cnt, name)[r] = val
        return cnt

    def stale_log(self) -> NDArray:
        """Stale intervals, shape (n, 3): row, first stale step, first fresh step (-1: still stale); the first few."""
        return np.array(self._stale_log, dtype=np.int64).reshape(-1, 3)


def receiver_for(
    spec: AgentSpec, dt: float, n_steps: int, time_mode: str, counters: Counters | None = None
) -> Receiver:
    """The receiver of ``time_mode`` (``lockstep`` or ``realtime``).

    It draws :data:`agents.node.incoming.CHUNK` steps at a time, read at the call.
    """
    cls = RealtimeReceiver if time_mode == "realtime" else Receiver
    return cls(spec, dt, n_steps, counters, chunk=incoming.CHUNK)  # read now, so a test can shorten it


__all__ = ["RealtimeReceiver", "receiver_for"]
