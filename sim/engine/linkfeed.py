"""What every receiver of a batch holds of its neighbours, step by step: the engine's side of the channel.

The engine's one place where neighbour data enters a step under impairments.
A :class:`LinkFeed` owns the :class:`agents.channel.schedule.LoopSchedule` (the
:class:`agents.channel.schedule.Schedule`, its loops compiled) of every directed
link of every variant (row ``e * B + b`` for internal edge ``e``, variant
``b``), a ring buffer of the senders' published values (``x`` under Algorithm
1; ``z = p + q`` and the gain beta under Algorithm 2) long enough for the
longest delay drawn so far, and each row's held value. At each step it writes
the senders' values of that step into the ring, then copies the value of every
message that becomes held at that step (plus its sensing noise) into the held
values; the laws read those, masked by the schedule's ``active``. The schedule
is drawn here a chunk at a time (the draws, the held messages and their layout compiled); the compiled loop
(:func:`sim.engine.compiled.run_chunk`) does the per-step copies, variant by
variant, from :meth:`LinkFeed.arrays`.

An agent process computes the same schedule for its own incoming links with
the same functions, so both sides hold the same messages at every step.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from agents.channel.counts import LinkCounts
from agents.channel.models import Link
from agents.channel.schedule import LoopSchedule
from agents.channel.table import link_table
from sim.engine import compiled
from sim.engine.records import HeldChanges, LinkArrays, RingLayout
from sim.scenario.budget import CHUNK_STEPS


class LinkFeed:
    """Schedule, ring buffer and held values of every link row of a batch.

    Parameters
    ----------
    links : sequence of Link
        Row ``e * B + b``: internal edge ``e`` (receiver ``recv[e]``, sender
        ``send[e]``) of variant ``b``.
    recv, send : ndarray of int, shape (M,)
        Internal agent indices of each edge's receiver and sender.
    n_agents, n_variants : int
    width : int
        Values per agent in the ring (p under Algorithm 1, p + 1 under Algorithm 2).
    noise_dim : int
        Components that get sensing noise (the first ``noise_dim`` of the width; 0 for none).
    dt : float
    n_steps : int
    """

    def __init__(
        self,
        links: Sequence[Link],
        recv: NDArray,
        send: NDArray,
        n_agents: int,
        n_variants: int,
        width: int,
        noise_dim: int,
        dt: float,
        n_steps: int,
    ) -> None:
        self.M, self.B, self.N, self.W = len(recv), n_variants, n_agents, width
        self.tab = link_table(links, dt)
        self.dt = dt
        # Schedule's, compiled; its stale log capped per variant (row e * B + b), as each variant's alone.
        groups = np.tile(np.arange(self.B, dtype=np.int64), self.M)
        self.sched = LoopSchedule(self.tab, dt, n_steps, compiled.CHANNEL_LOOPS, log_groups=groups)
        self.noise_dim = noise_dim if bool((self.tab.noise_std > 0).any()) else 0
        self._streams = compiled.noise_streams(self.tab.key, self.noise_dim)  # draw_noise's, once per table
        # OU sensing noise (agents.channel.ou): each row's last ordinal drawn and its value, across chunks.
        self._ou = self.tab.any_ou and self.noise_dim > 0
        self._ou_done = np.full(self.tab.n, -1, dtype=np.int64)
        self._ou_state = np.zeros((self.tab.n, max(self.noise_dim, 1)))
        R = self.M * self.B
        self._row_sender = (np.repeat(send, self.B) * self.B + np.tile(np.arange(self.B), self.M)).astype(np.int64)
        self.L = 1
        self.ring = np.zeros((self.L * self.N * self.B, width))
        self.held = np.zeros((R, width))
        self._rows = np.zeros(0, dtype=np.int64)
        self._src_idx = np.zeros(0, dtype=np.int64)
        self._msg = np.zeros(0, dtype=np.int64)
        none = np.zeros(0, dtype=np.int64)  # no chunk yet: the changes of zero steps
        self._changes = HeldChanges(np.zeros((self.B, 1), dtype=np.int64), none, none, none,
                                    np.ones((0, R), dtype=bool), np.ones(0, dtype=bool))  # fmt: skip
        self._noise = np.zeros((0, width))
        self._stale_log: NDArray | None = None

    @staticmethod
    def idle(width: int) -> _Idle:
        """What the compiled loop takes in place of a feed when every link is ideal (it reads none of it)."""
        return _Idle(width)

    def start_chunk(self, K: int, diverged: NDArray) -> None:
        """Draw the schedule of the next ``K`` steps and lay out the held-value changes per variant and step.

        The schedule and its counts cover every variant; a ``diverged`` variant, which the
        compiled loop no longer steps, gets no held-value changes, so no sensing noise is drawn
        for it (each draw is indexed by its link and message, so the others' are the same).
        """
        prev = self.sched.held.copy()
        k0 = self.sched.k
        ch = self.sched.advance(K)
        K = ch.held.shape[1]
        # A copy drawn now is read on arrival from the ring: keep that many steps of the senders.
        self._grow(self.sched.last_max_delay_steps + 1, k0)
        R = self.M * self.B
        if len(self._rows) < R * K:  # room for a change on every row at every step; reused chunk after chunk
            self._rows, self._src_idx, self._msg = (np.empty(R * K, dtype=np.int64) for _ in range(3))
        vbounds = np.empty((self.B, K + 1), dtype=np.int64)
        active = np.empty((K, R), dtype=bool)
        all_active = np.empty(K, dtype=bool)
        # The changes in (variant, step, row) order, each with the ring row of its message: compiled, as the
        # numpy layout (changes, a stable sort by variant and step) took as long as the draws.
        ring = RingLayout(self.B, self.N * self.B, self.L, self._row_sender)
        changes = HeldChanges(vbounds, self._rows, self._src_idx, self._msg, active, all_active)
        n = compiled.lay_out_chunk(ch.held, prev, ch.active, diverged, ring, changes)
        rows, msg = self._rows[:n], self._msg[:n]
        noise = np.zeros((n if self.noise_dim else 0, self.W))
        if self.noise_dim:
            drawn = noise if self.noise_dim == self.W else np.empty((n, self.noise_dim))
            t = self.tab
            if self._ou:
                compiled.CHANNEL_LOOPS["ou_noise_loop"](
                    self._streams, t.noise_std, t.ou_a, t.ou_c, t.first, t.spacing, rows, msg, self._ou_done,
                    self._ou_state, drawn,
                )  # fmt: skip
            else:
                compiled.noise_loop(self._streams, t.noise_std, t.first, t.spacing, rows, msg, drawn)  # draw_noise's
            if drawn is not noise:
                noise[:, : self.noise_dim] = drawn
        self._changes, self._noise = changes, noise

    def arrays(self) -> LinkArrays:
        """The chunk as :func:`sim.engine.compiled.run_chunk` takes it: the ring, the held values, their changes.

        The changes of variant b at chunk step c are ``changes.bounds[b, c]:changes.bounds[b, c + 1]``
        of ``changes.rows`` (held rows), ``changes.ring_rows`` (where their message is) and
        ``noise`` (empty without sensing noise).
        """
        return LinkArrays(self.ring, self.L, self.held, self._changes, self._noise)

    def _grow(self, need: int, k: int) -> None:
        """Make the ring at least ``need`` steps long, keeping the steps before ``k`` that it holds."""
        if need <= self.L:
            return
        L_new = max(need, 2 * self.L)
        NB = self.N * self.B
        old = self.ring.reshape(self.L, NB, self.W)
        new = np.zeros((L_new, NB, self.W))
        s = np.arange(max(0, k - self.L), k)
        new[s % L_new] = old[s % self.L]
        self.L, self.ring = L_new, new.reshape(L_new * NB, self.W)

    def end_variants(self, steps: NDArray) -> None:
        """Count each variant over its own steps: one that stopped early (diverged) as the run of that many steps.

        The schedule is drawn a chunk at a time for every variant, so a variant that
        stopped inside a chunk has counts and stale intervals past its stop. Its rows
        are drawn again, alone, as a run of ``steps[b]`` steps (each row's draws are
        its own, and the schedule's counts do not depend on its chunks): what a batch
        counts of a variant is then what that variant counts run alone, whatever the
        batch and its chunks, and nothing after its last step (a copy that would
        arrive after it is not delivered).
        """
        redo = [b for b in range(self.B) if int(steps[b]) < self.sched.k]
        if not redo:
            return
        cnt = self.sched.counts
        log = self.sched.stale_log_array()
        var = log[:, 0] % self.B
        keep = [log[~np.isin(var, redo)]]
        for b in redo:
            rows = np.arange(self.M, dtype=np.int64) * self.B + b
            k = int(steps[b])
            alone = LoopSchedule(link_table([self.tab.links[r] for r in rows.tolist()], self.dt), self.dt, k,
                                 compiled.CHANNEL_LOOPS)  # fmt: skip
            while alone.k < k:
                alone.advance(min(CHUNK_STEPS, k - alone.k))
            for f in LinkCounts.FIELDS:
                getattr(cnt, f)[rows] = getattr(alone.counts, f)
            own = alone.stale_log_array()
            own[:, 0] = rows[own[:, 0]]
            keep.append(own)
        merged = np.concatenate(keep)
        # The log's order: by first stale step, then row (as the schedule logs the rises).
        self._stale_log = merged[np.lexsort((merged[:, 0], merged[:, 1]))]

    def stale_log(self) -> NDArray:
        """The stale intervals logged, shape (n, 3): row, first stale step, first fresh step (-1: still stale)."""
        return self._stale_log if self._stale_log is not None else self.sched.stale_log_array()

    @property
    def counts(self) -> LinkCounts:
        """What happened on every row so far (each variant over its own steps after :meth:`end_variants`)."""
        return self.sched.counts


class _Idle:
    """Placeholder arrays of a run whose links are all ideal, shaped as :meth:`LinkFeed.arrays`."""

    def __init__(self, width: int) -> None:
        none = np.zeros(0, dtype=np.int64)
        changes = HeldChanges(np.zeros((1, 2), dtype=np.int64), none, none.copy(), none.copy(),
                              np.ones((1, 1), dtype=bool), np.ones(1, dtype=bool))  # fmt: skip
        self._arrays = LinkArrays(np.zeros((1, width)), 1, np.zeros((1, width)), changes, np.zeros((0, width)))

    def arrays(self) -> LinkArrays:
        """The placeholders."""
        return self._arrays


__all__ = ["LinkFeed"]
