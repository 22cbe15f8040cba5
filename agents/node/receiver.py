"""Where neighbour data enters an agent's step: decode, check, and what a lockstep agent holds of each neighbour.

An agent process has one receiver (:func:`agents.node.realtime_receiver.receiver_for`).
Every delivery on a neighbour's data key goes through :meth:`Receiver.take`, which
decodes it (:func:`agents.wire.messages.decode_record`), checks it and counts what
it drops; what is left is a message of step m from neighbour j. What the agent
then holds of j at its step k is decided by the channel model of the link j -> i
(:mod:`agents.channel`), exactly as the in-process engine decides it:

- **lockstep** (:class:`Receiver`): the :class:`agents.channel.schedule.Schedule` of the
  agent's incoming links, advanced in chunks, names the message held at each step
  and whether it is active; the receiver keeps the messages that can still become
  held and answers :meth:`~Receiver.waiting_for` (a step must wait until it has
  them, and until every neighbour's latest publication at or before the step has
  arrived) and :meth:`~Receiver.values`. The draws are counter-based, so this is
  the schedule the engine computes for the same links, and the run is the engine's.
- **realtime** (:class:`agents.node.realtime_receiver.RealtimeReceiver`, a
  :class:`Receiver` with its own steps): the same draws, in wall-clock seconds:
  a message is held back until its send time plus its drawn delay, a duplicate
  copy has its own delay, lost and unoffered messages are never used, and a held
  message older than ``stale_after`` seconds leaves the sums.

Checks on every delivery, in order (each counted in
:class:`~agents.node.incoming.Counters`): it must decode to the algorithm's record
(else ``malformed``, or ``foreign`` for another message type), come from the
key's owner (``foreign``), have the agent's dimension (``malformed``), a step
within the run (``stale``) and not beyond what the sender can have published yet
(``implausible``: in lockstep, beyond the steps this agent can be waiting for; in
realtime, more than a few control periods ahead of this agent's own clock,
allowing the run's clock skew and jitter), a step at which the sender publishes
(``foreign``: no message of the run has it), and not be a second arrival of a
step (``duplicate``; but ``resend_copies`` when it, or the copy taken first, was
marked a resend by its sender). Two sessions publishing as one agent are a
``conflict``: a message of a step already taken whose bytes differ from the one
taken, or a new step from another session than the one the link's first message
came from (:attr:`agents.transport.interface.Delivery.source`). A conflict is
dropped and logged (:attr:`~agents.node.incoming.Counters.conflicts`); in lockstep
it stops the agent at once (:class:`agents.node.endings.Conflict`), since either
message may be the forgery and a step may already have used it. In lockstep each
of these is a property of the bytes on the wire and of the schedule, not of
timing, except ``resend_copies`` (lockstep resends after waiting ``resend_s``) and
the latencies.
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.counts import LinkCounts
from agents.channel.draws import draw_noise
from agents.channel.ou import OUState
from agents.channel.schedule import Schedule
from agents.channel.streams import ordinals
from agents.channel.table import link_table
from agents.model.spec import AgentSpec
from agents.node.endings import Conflict
from agents.node.incoming import (
    CHUNK,
    CONFLICT_LOG_MAX,
    CONTENT,
    PLAUSIBLE_S,
    RING_MASK,
    SESSION,
    Counters,
    Row,
    publications,
)
from agents.transport.interface import Delivery
from agents.wire import messages as wire


class Receiver:
    """What one agent receives from its neighbours, and what it holds of each at its step k (lockstep).

    Parameters
    ----------
    spec : AgentSpec
        The receiving agent; ``spec.links()`` are its incoming links, one per
        neighbour, in ``neighbours`` order.
    dt : float
    n_steps : int
    counters : Counters, optional
        Where the receiver counts (the agent's own; a new one by default).
    chunk : int
        Steps of schedule drawn at once.

    Attributes
    ----------
    links : tuple of Link
    counters : Counters
    ages : array of float
        Realtime: the age (seconds) of every neighbour value used; empty in lockstep.
    """

    realtime = False

    def __init__(
        self, spec: AgentSpec, dt: float, n_steps: int, counters: Counters | None = None, chunk: int = CHUNK
    ) -> None:
        links = spec.links()
        if [lk.src for lk in links] != list(spec.neighbours) or any(lk.dst != spec.id for lk in links):
            raise ValueError(
                f"agent {spec.id}: incoming links {[(lk.src, lk.dst) for lk in links]} do not match its "
                f"neighbours {list(spec.neighbours)}"
            )
        self.spec = spec
        self.links = links
        self.dt, self.n_steps, self.chunk = float(dt), int(n_steps), int(chunk)
        self.counters = counters if counters is not None else Counters()
        self.tab = link_table(links, dt)
        self.rows = [Row(r, lk, self.dt, self.chunk, self.realtime) for r, lk in enumerate(links)]
        self._row_of = {row.j: row for row in self.rows}
        self._alg = spec.algorithm
        self.decode_record = wire.decode_record  # an attribute, so a step profile can time it (agents.node.stepprofile)
        self._msg_type: type = wire.Position if spec.algorithm == 1 else wire.FilterState
        self._rec_type: type = wire.PositionRecord if spec.algorithm == 1 else wire.FilterRecord
        self._batch_type: type = wire.BATCH_OF[self._msg_type]
        self._ahead = 0  # lockstep lookahead: steps a neighbour may be further ahead, (own batch - 1) period
        self._dim = spec.dim
        self._period, self._offset = spec.period, spec.offset
        self._open = True
        self.ages = array("d")
        self._hz_k, self._hz = 0, self._horizon(0)  # the horizon of the step begun last
        self._need_k = -1  # the step whose rows' ``need`` is set (lockstep: the step begun last)
        # Realtime: this agent's clock (epoch, steps per second at the fastest skew, seconds of slack); set_clock.
        self._epoch, self._rate, self._slack = math.nan, 1.0 / self.dt, PLAUSIBLE_S
        self._ou: OUState | None = None  # OU sensing noise's state (agents.channel.ou), made on first use
        self._init_mode()

    def _init_mode(self) -> None:
        self.sched = Schedule(self.tab, self.dt, self.n_steps)
        self._k0, self._K = 0, 0
        self._cols: list[tuple[Row, list[int], list[bool]]] = []  # each row's held and active of this chunk
        self._noise: dict[tuple[int, int], list[float]] = {}

    def lookahead(self, own: int, of: dict[int, int]) -> None:
        """Lockstep lookahead (:mod:`agents.node.lockstep`): this agent's states per message, and each neighbour's.

        A neighbour j's batches of ``of[j]`` publications make each step wait for j's
        latest publication at or before ``k - (of[j] - 1) period_j``; this agent's own
        let its neighbours be ``(own - 1) period`` steps further ahead (the horizon).
        Called before the first step.
        """
        if own < 1 or any(b < 1 for b in of.values()):
            raise ValueError(f"agent {self.spec.id}: states per message must be >= 1, got {own} and {of}")
        self._ahead = (own - 1) * self._period
        for row in self.rows:
            b = of.get(row.j, 1)
            row.batch, row.lag = b, (b - 1) * row.period
            row.pubs = publications(self.n_steps, row.period, row.offset)
        self._hz = self._horizon(self._hz_k)

    def set_clock(self, epoch_wall: float, max_skew: float = 0.0, max_jitter_s: float = 0.0) -> None:
        """Realtime: the run's epoch (wall clock) and the largest clock skew and jitter of any agent of the run.

        A neighbour's step m is due ``m dt / (1 + skew)`` after the epoch and starts
        at most a few jitter deviations early, so a message received at wall time
        ``now`` can be of a step up to ``(now - epoch + slack) (1 + max_skew) / dt``,
        plus :data:`PLAUSIBLE_PERIODS` of the sender's periods; later steps are ``implausible``.
        """
        self._epoch = float(epoch_wall)
        self._rate = (1.0 + max(0.0, float(max_skew))) / self.dt
        self._slack = PLAUSIBLE_S + 6.0 * max(0.0, float(max_jitter_s))

    def _clock_horizon(self, row: Row, now: float) -> int:
        """Realtime: the latest step of ``row``'s sender that is plausible at wall time ``now``."""
        e = self._epoch
        base = 0 if e != e else int((now - e + self._slack) * self._rate)  # epoch unknown: the run's first steps
        return base + row.ahead

    def _conflict(self, row: Row, m: int, kind: int) -> None:
        """Two sessions publish as ``row``'s sender: count and log it; in lockstep, stop at once."""
        c = self.counters
        c.conflict += 1
        if len(c.conflicts) < CONFLICT_LOG_MAX:
            c.conflicts.append((row.j, m, kind))
        if not self.realtime:
            how = "two different messages of its step" if kind == CONTENT else "a second session's message of step"
            raise Conflict(
                f"agent {self.spec.id}: two sessions publish as agent {row.j} ({how} {m}); lockstep cannot tell "
                "which is the agent's, so the run stops"
            )

    # ------------------------------------------------------------------ intake
    def take(self, j: int, d: Delivery, k: int) -> None:
        """A delivery on neighbour ``j``'s data key while the agent is at step ``k``: check it, keep it or count it."""
        # Once per neighbour and step: the checks are written out rather than called.
        c = self.counters
        msg = self.decode_record(d.payload, self._msg_type)
        if type(msg) is not self._rec_type:
            if type(msg) is self._batch_type:
                self._take_batch(j, msg, d, k)
            elif isinstance(msg, wire.Rejected):
                c.malformed += 1
            else:
                c.foreign += 1
            return
        if msg.sender != j:
            c.foreign += 1
            return
        dim = self._dim
        # A vector of another dimension would break the step, or be cut short.
        if (len(msg.p) != dim or len(msg.q) != dim) if self._alg == 2 else len(msg.x) != dim:
            c.malformed += 1
            return
        row = self._row_of[j]
        m = msg.step
        if row.batch != 1:  # its sender sends batches: a lone state is a batch of one (the run's last, or cut short)
            self._take_run(row, m, (msg,), d, k)
            return
        if m < 0 or m >= self.n_steps:
            c.stale += 1
            return
        if self.realtime:
            if m > self._clock_horizon(row, d.received):
                c.implausible += 1
                return
        elif m > (self._hz if k == self._hz_k else self._horizon(k)):
            c.implausible += 1
            return
        off, per, floor = row.offset, row.period, row.floor
        if m < off or (m - off) % per:  # no message of the run has this step
            c.foreign += 1
            return
        slot = (m - off) // per & RING_MASK
        if not self._admit(row, m, slot, d):
            return
        if m == (off if floor < off else floor + per) and not row.seen:
            row.floor = m  # the next publication, in order: the usual case
        else:
            row.mark(m)
        c.received += 1
        sent = d.sent
        if sent == sent:  # the sender stamped it (not NaN)
            c.latency.append(d.received - sent)
        row.last_arrival = d.received
        if m > row.newest:
            row.newest = m
        if not self._open:
            return
        if not self.realtime:
            fates = row.fates
            i = m - fates.m0  # the newest chunk's keep-until, as keep_until reads it (one call less per message)
            until = fates.until[i] if 0 <= i < len(fates.until) else fates.keep_until(m)
            # Keep what can still become held (it may arrive before step k is begun) or is held.
            if until >= k or m == row.held_m:
                row.buf[m] = (msg, until)
        else:
            self._accept(row, m, msg, d, k)

    def _horizon(self, k: int) -> int:
        """The latest step a neighbour can have published while this agent is at step k.

        A neighbour finishes its step m only once it has this agent's latest
        publication at or before m, so it is at most at this agent's next update
        step after k (one step of margin).
        """
        off, per = self._offset, self._period
        return (off if k < off else k + per - (k - off) % per) + 1 + self._ahead

    def _take_batch(self, j: int, msg: Any, d: Delivery, k: int) -> None:
        """A batch on neighbour ``j``'s key (:class:`agents.wire.messages.FilterStates` or ``Positions``): its records.

        Each state becomes the record its own message would have been, of step
        ``msg.step + n period``; :meth:`_take_run` checks and keeps them.
        """
        c = self.counters
        if msg.sender != j:
            c.foreign += 1
            return
        if self.realtime:  # no realtime sender batches: no message of the run has this form
            c.foreign += 1
            return
        row, dim, dt, m0 = self._row_of[j], self._dim, self.dt, msg.step
        per = row.period
        recs: list[Any] = []
        if self._alg == 2:
            for n, (p, q, beta) in enumerate(msg.states):
                if len(p) != dim or len(q) != dim:
                    c.malformed += 1
                    return
                m = m0 + n * per
                recs.append(wire.FilterRecord(j, m, m * dt, p, q, beta))
        else:
            for n, x in enumerate(msg.xs):
                if len(x) != dim:
                    c.malformed += 1
                    return
                m = m0 + n * per
                recs.append(wire.PositionRecord(j, m, m * dt, x))
        self._take_run(row, m0, recs, d, k)

    def _take_run(self, row: Row, m0: int, recs: Any, d: Delivery, k: int) -> None:
        """Lockstep: the checks of :meth:`take` on a batch of ``row``'s consecutive publications from ``m0``; keep them.

        Beyond a single message's checks, a batch must begin where one of its
        sender's batches begins (``foreign``: no message of the run does otherwise) and
        hold no more states than that batch (``malformed``); one cut short (its sender
        stopped) is taken. Its steps are counted one by one, as their own messages
        would be; duplicates and conflicts are told by the batch's first step and bytes.
        """
        c = self.counters
        per, off, b = row.period, row.offset, row.batch
        last = m0 + (len(recs) - 1) * per
        if m0 < 0 or last >= self.n_steps:
            c.stale += 1
            return
        if last > (self._hz if k == self._hz_k else self._horizon(k)):
            c.implausible += 1
            return
        if m0 < off or (m0 - off) % per or ((m0 - off) // per) % b:
            c.foreign += 1
            return
        idx = (m0 - off) // per
        if len(recs) > min(b, row.pubs - idx):
            c.malformed += 1
            return
        slot = (idx // b) & RING_MASK
        if not self._admit(row, m0, slot, d):
            return
        for n in range(len(recs)):
            row.mark(m0 + n * per)
        c.received += len(recs)  # each state as its own message would count: the engine's per-link counts
        sent = d.sent
        if sent == sent:
            c.latency.append(d.received - sent)  # one per message on the wire
        row.last_arrival = d.received
        if last > row.newest:
            row.newest = last
        if not self._open:
            return
        fates, buf = row.fates, row.buf
        for n, rec in enumerate(recs):
            m = m0 + n * per
            until = fates.keep_until(m)
            if until >= k or m == row.held_m:
                buf[m] = (rec, until)

    def _admit(self, row: Row, m: int, slot: int, d: Delivery) -> bool:
        """Keep ``row``'s message ``m`` (a batch's first step) in its ring slot; False, counted, for a copy."""
        if m <= row.floor or m in row.seen:
            c = self.counters
            if row.ring_m[slot] == m and row.ring_p[slot] != d.payload:
                self._conflict(row, m, CONTENT)
            elif d.resend or m in row.from_resend:
                c.resend_copies += 1
            else:
                c.duplicate += 1
            return False
        src = d.source
        if src != row.source:
            if row.source != -1:
                self._conflict(row, m, SESSION)
                return False
            row.source = src
        row.ring_m[slot], row.ring_p[slot] = m, d.payload
        if d.resend:  # taken from a resend: the original may still come, as a copy that depends on timing too
            row.from_resend.add(m)
        return True

    def _accept(self, row: Row, m: int, msg: Any, d: Delivery, k: int) -> None:
        """Realtime: what the channel does with an accepted message (lockstep's is written into :meth:`take`)."""
        raise NotImplementedError

    def finish(self) -> None:
        """The run is over: go on counting deliveries, but hold and count nothing more on the links."""
        self._open = False

    # ------------------------------------------------------------------ lockstep steps
    def begin(self, k: int, now: float = math.nan) -> None:
        """Enter step k (steps in order from 0): its held messages, and drop the messages no step needs any more."""
        c = k - self._k0
        if c >= self._K:
            ch = self.sched.advance(self.chunk)
            if ch.k0 != k:
                raise ValueError(f"steps must be begun in order: step {k} after the schedule reached {ch.k0}")
            self._k0, self._K, c = ch.k0, ch.held.shape[1], 0
            self._cols = list(zip(self.rows, ch.held.tolist(), ch.active.tolist(), strict=True))
            self._chunk_noise(ch.held)
        self._hz_k, self._hz = k, self._horizon(k)
        self._need_k = k
        for row, held, active in self._cols:
            h = held[c]
            row.held_m, row.act = h, active[c] and not row.lost
            off, kk = row.offset, k - row.lag  # lookahead: the step's need trails it by the sender's batch
            row.need = -1 if kk < off else kk - (kk - off) % row.period
            buf = row.buf
            # A message whose last copy became usable by k is held now or never again.
            if len(buf) == 1:  # the usual case: the message held at the step before
                ((m, (_, until)),) = buf.items()
                if until <= k and m != h:
                    del buf[m]
            elif buf:
                for m in [m for m, (_, until) in buf.items() if until <= k and m != h]:
                    del buf[m]

    def _chunk_noise(self, held: NDArray) -> None:
        """Sensing noise of every message a noisy row holds in this chunk, drawn at once."""
        self._noise = {}
        rows = [r for r, row in enumerate(self.rows) if row.noisy]
        if not rows:
            return
        rr, mm = [], []
        for r in rows:
            ms = np.unique(held[r])
            ms = ms[ms >= 0]
            rr.append(np.full(len(ms), r, dtype=np.int64))
            mm.append(ms)
        r_all, m_all = np.concatenate(rr), np.concatenate(mm)
        noise = self.noise_of(r_all, m_all).tolist()
        self._noise = dict(zip(zip(r_all.tolist(), m_all.tolist(), strict=True), noise, strict=True))

    def noise_of(self, rows: NDArray, m: NDArray) -> NDArray:
        """Sensing noise of the message of step ``m[i]`` on row ``rows[i]`` (each row's steps in order), (n, dim).

        White rows draw it afresh (:func:`draw_noise`); OU rows (:mod:`agents.channel.ou`) filter
        those draws through the state they carry from call to call, as the engine does.
        """
        t = self.tab
        if not t.any_ou:
            return draw_noise(t, rows, m, self._dim)
        if self._ou is None:
            self._ou = OUState(t.n, self._dim)
        out = draw_noise(t, rows, m, self._dim)
        ou = (t.noise_tau[rows] > 0) & (t.noise_std[rows] > 0)
        if ou.any():
            j = ordinals(t.first[rows[ou]], t.spacing[rows[ou]], m[ou])
            out[ou] = self._ou.noise(t.key, t.noise_std, t.ou_a, t.ou_c, rows[ou], j)
        return out

    def waiting_for(self, k: int) -> int | None:
        """The first neighbour (id) whose data step k (begun) still needs, or None when the step can go.

        Step k needs, of every neighbour, the message it holds at k if the link is
        active, and the neighbour's latest publication at or before k (which keeps
        neighbours in step, and is how a lost message is told from a late one).
        """
        if k != self._need_k:  # not the step begun last: its latest publications computed here
            return next((j for j in self.missing(k)), None)
        for row in self.rows:
            if row.lost:
                continue
            if row.floor < row.need or (row.act and row.held_m not in row.buf):
                return row.j
        return None

    def attach(self, j: int, box: Any) -> None:
        """Neighbour ``j``'s data arrive in ``box``: what :meth:`pending_inbox` names."""
        self._row_of[j].box = box

    def pending_inbox(self) -> Any:
        """:meth:`waiting_for` of the step begun last, as the inbox :meth:`attach` gave for that neighbour (or None).

        What a lockstep wait asks after every delivery, in one call. RuntimeError when the
        awaited neighbour has no inbox attached (a wiring error, not a network one).
        """
        for row in self.rows:
            if row.lost:
                continue
            if row.floor < row.need or (row.act and row.held_m not in row.buf):
                if row.box is None:
                    # None means "nothing awaited": an unattached row must not read as that.
                    raise RuntimeError(f"neighbour {row.j}: awaited, but no inbox was attached for it")
                return row.box
        return None

    def missing(self, k: int) -> list[int]:
        """Every neighbour whose data step k still needs (see :meth:`waiting_for`)."""
        return [
            row.j
            for row in self.rows
            if not row.lost and (row.floor < row.last_pub(k - row.lag) or (row.act and row.held_m not in row.buf))
        ]

    def values(self, k: int, now: float = math.nan) -> list[Any]:
        """What the agent holds of each neighbour at step k (begun), None where the link is not active.

        Algorithm 1: the held position plus its sensing noise, as a list of
        floats; Algorithm 2: the held :class:`~agents.wire.messages.FilterRecord`.
        """
        if self._alg == 2:  # the held records themselves: one comprehension, no per-row branches
            return [row.buf[row.held_m][0] if row.act else None for row in self.rows]
        out: list[Any] = []
        for row in self.rows:
            if not row.act:
                out.append(None)
                continue
            msg = row.buf[row.held_m][0]
            if row.noisy:
                out.append([a + n for a, n in zip(msg.x, self._noise[(row.r, row.held_m)], strict=True)])
            else:
                out.append(msg.x)
        return out

    def drop(self, j: int) -> None:
        """Neighbour ``j`` is gone: from the step under way on its link is out of the sums and never waited for.

        The link's counts go on as the channel model says (they describe the
        link, not the sender); the agent's file says when ``j`` was dropped.
        """
        row = self._row_of[j]
        row.lost, row.act = True, False  # the step under way too: it may be waiting for j's message

    def readmit(self, j: int, now: float) -> None:
        """Neighbour ``j`` is back (at wall time ``now``): its link counts again from its next usable message.

        What it held from before the loss is let go (a rejoined agent's state is
        not the one it had), and its silence is counted from now.
        """
        row = self._row_of[j]
        row.lost, row.act = False, False
        row.held_m, row.held_value, row.held_sent = -1, None, math.nan
        row.last_arrival = now
        row.source = -1  # a rejoined agent is a new session

    def newest(self, j: int) -> int:
        """The newest step taken from neighbour ``j`` (-1: none yet, or ``j`` is no neighbour)."""
        row = self._row_of.get(j)
        return row.newest if row is not None else -1

    def last_heard(self, j: int) -> float:
        """Wall time the last message from neighbour ``j`` was taken (NaN if none, or ``j`` is no neighbour)."""
        row = self._row_of.get(j)
        return row.last_arrival if row is not None else math.nan

    @property
    def counts(self) -> LinkCounts:
        """What happened on each incoming link: the schedule's counts (whole chunks drawn so far)."""
        return self.sched.counts

    def stale_log(self) -> NDArray:
        """Stale intervals, shape (n, 3): row, first stale step, first fresh step (-1: still stale); the first few."""
        return self.sched.stale_log_array()
