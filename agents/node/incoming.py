"""An agent's incoming links at its receiver: the fates of their messages, what arrived, the counters.

What the lockstep receiver (:mod:`agents.node.receiver`) and the realtime one
(:mod:`agents.node.realtime_receiver`) share: :class:`Counters` (every delivery
taken or dropped), :class:`FateStream` (the channel model's fates of one link's
messages, drawn chunk by chunk from :func:`agents.channel.message_fates`, the
draws the engine makes), :class:`Row` (one incoming link: who publishes when,
what arrived, what is kept), :func:`link_ends`, and the bounds both apply.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.fates import message_fates
from agents.channel.models import Link
from agents.channel.table import link_table

CHUNK = 4096  # steps of schedule (and messages of fates) drawn at once
# The last publications of each link kept (step and bytes), to tell a second, different message of a step.
RING = 16
RING_MASK = RING - 1
# Realtime: a neighbour's step may be this many of its control periods ahead of this agent's clock...
PLAUSIBLE_PERIODS = 4
# ... plus this many seconds (the hosts' wall clocks may differ by a few ms) and 6 jitter deviations.
PLAUSIBLE_S = 0.01
CONFLICT_LOG_MAX = 16  # conflicts logged per agent (every one is counted)
# Kinds of conflict logged: two different messages of a step; a second session; a status that its
# sender's data, or a later status of it, contradict (the node's).
CONTENT, SESSION, INCONSISTENT = 0, 1, 2


@dataclass
class Counters:
    """Message statistics of one agent.

    ``sent`` counts the messages published (data, telemetry; a lockstep batch is
    one), ``states_sent`` the data states they carried (a batch counts each of its
    steps: what the engine counts per link). ``received`` counts the neighbour
    states accepted (valid, new, within the run; each step of a batch is one),
    whatever the channel model then does with them; every dropped payload
    is counted once, in ``malformed``, ``stale``, ``implausible``, ``foreign``,
    ``duplicate``, ``conflict`` or ``resend_copies`` (a second copy of a step
    where either copy was a resend: the one count that depends on timing).
    ``resent`` counts the agent's own resends. ``inconsistent`` counts statuses
    not honoured because they contradict what their sender still publishes (the
    node's); ``conflicts`` logs the first conflicts: (sender, step, kind), kind
    :data:`CONTENT`, :data:`SESSION` or :data:`INCONSISTENT`.
    """

    sent: int = 0
    states_sent: int = 0
    bytes_sent: int = 0
    received: int = 0
    malformed: int = 0
    stale: int = 0
    foreign: int = 0
    duplicate: int = 0
    resend_copies: int = 0
    resent: int = 0
    implausible: int = 0
    conflict: int = 0
    inconsistent: int = 0
    latency: array = field(default_factory=lambda: array("d"))
    conflicts: list[tuple[int, int, int]] = field(default_factory=list)

    @property
    def dropped(self) -> int:
        """Every payload dropped: malformed, stale, implausible, foreign, duplicate, conflict, resent copy."""
        return (
            self.malformed
            + self.stale
            + self.implausible
            + self.foreign
            + self.duplicate
            + self.conflict
            + self.resend_copies
        )


# --------------------------------------------------------------------------- message fates
class FateStream:
    """The fates of one link's messages in increasing message order, drawn chunk by chunk as messages come.

    The current and the previous chunk are kept, as plain lists: a message is
    looked up once, when it arrives. Realtime (``full``) keeps the seven fates as
    seven lists and builds a message's tuple when it is looked up: a tuple per
    message of the chunk, built at once, cost several times the draw itself, a
    pause of milliseconds in one step every ``chunk`` messages.

    Attributes
    ----------
    m0 : int
        The first message of the newest chunk.
    until : list of int
        Lockstep: the newest chunk's :meth:`keep_until` of each message, which the
        receiver's hot path reads directly (one call less per message).
    """

    def __init__(self, link: Link, dt: float, chunk: int, full: bool) -> None:
        self.tab = link_table([link], dt)
        self.dt, self.chunk, self.full = dt, chunk, full
        self.bad = np.zeros(1, dtype=bool)
        self.m_end = 0
        self._chunks: list[tuple[int, tuple[list[Any], ...], list[int]]] = []
        self.m0, self.until = 0, []  # the newest chunk's keep-until steps
        if full:  # realtime: the first chunk before the run starts, not in its first step (the same draws)
            self._draw()

    def _draw(self) -> None:
        f = message_fates(self.tab, self.m_end, self.chunk, self.dt, self.bad)
        self.bad = f.bad
        cols: tuple[list[Any], ...] = ()
        until: list[int] = []
        if self.full:  # realtime reads every fate; lockstep only how long to keep a message
            cols = tuple(a[0].tolist() for a in (f.offered, f.lost, f.delay, f.usable, f.duplicate, f.dup_delay,
                                                 f.dup_usable))  # fmt: skip
        else:
            until = np.where(f.offered[0] & ~f.lost[0], np.maximum(f.usable[0], f.dup_usable[0]), -1).tolist()
        self._chunks = [*self._chunks[-1:], (self.m_end, cols, until)]
        self.m0, self.until = self.m_end, until
        self.m_end += self.chunk

    def get(self, m: int) -> tuple[bool, bool, float, int, bool, float, int] | None:
        """(offered, lost, delay, usable, duplicate, dup_delay, dup_usable) of message m; None if no longer kept."""
        assert self.full
        while m >= self.m_end:
            self._draw()
        for m0, cols, _ in reversed(self._chunks):
            if m >= m0:
                i = m - m0
                offered, lost, delay, usable, dup, dup_delay, dup_usable = cols
                return offered[i], lost[i], delay[i], usable[i], dup[i], dup_delay[i], dup_usable[i]
        return None

    def keep_until(self, m: int) -> int:
        """Last step at which a copy of message m becomes usable (-1: lost, not offered or no longer known)."""
        assert not self.full
        i = m - self.m0
        if 0 <= i < len(self.until):
            return self.until[i]
        while m >= self.m_end:
            self._draw()
        for m0, _, until in reversed(self._chunks):
            if m >= m0:
                return until[m - m0]
        return -1


# --------------------------------------------------------------------------- one incoming link
class Row:
    """One incoming link, at its receiver: who publishes when, what arrived, what is kept."""

    __slots__ = (
        "r",
        "j",
        "link",
        "period",
        "offset",
        "noisy",
        "floor",
        "seen",
        "from_resend",
        "newest",
        "last_arrival",
        "buf",
        "held_m",
        "act",
        "fates",
        "lost",
        # realtime
        "queue",
        "held_sent",
        "held_value",
        "was_stale",
        "stale_after",
        "reorder",
        "delays",
        # who publishes as j
        "source",
        "ring_m",
        "ring_p",
        "ahead",
        "need",
        "box",
        # lockstep lookahead (agents.node.lockstep)
        "batch",
        "lag",
        "pubs",
    )

    def __init__(self, r: int, link: Link, dt: float, chunk: int, realtime: bool) -> None:
        self.r = r
        self.j = link.src
        self.link = link
        self.period, self.offset = link.src_period, link.src_offset
        self.noisy = link.model.noise_std > 0
        # Every publication of j up to ``floor`` has arrived; ``seen``: those after it that have too.
        self.floor = -1
        self.seen: set[int] = set()
        self.from_resend: set[int] = set()  # steps first taken from a resend (rare: the original went missing)
        self.newest = -1
        self.last_arrival = math.nan
        self.buf: dict[int, tuple[Any, int]] = {}  # message step -> (record, last step it can become usable)
        self.held_m = -1  # the message held at the current step (-1: none)
        self.act = False  # whether it is active (enters the sums)
        self.fates = FateStream(link, dt, chunk, full=realtime)
        self.lost = False  # the sender is gone (its liveliness token went): out of the sums, not waited for
        self.queue: list[tuple[Any, ...]] = []
        self.held_sent = math.nan
        self.held_value: Any = None
        self.was_stale = False
        self.stale_after = link.model.stale_after
        self.reorder = link.model.reorder
        self.delays: list[float] = []
        self.source = -1  # the session identity of the link's first message (-1: none yet)
        self.ring_m = [-1] * RING  # the last publications taken, by publication index modulo RING ...
        self.ring_p: list[bytes | None] = [None] * RING  # ... and their bytes
        self.ahead = PLAUSIBLE_PERIODS * self.period + 1  # realtime: steps a message may be ahead of the clock
        self.need = -1  # lockstep: the sender's last publication at or before the step begun (-1: none)
        self.box: Any = None  # the inbox the sender's data arrive in (Receiver.attach), what pending_inbox names
        self.batch = 1  # lockstep: the sender's states per message (Receiver.lookahead)
        self.lag = 0  # lockstep: steps the need trails the step, (batch - 1) period
        self.pubs = 0  # lockstep: the sender's publications in the whole run (set with the batch)

    def last_pub(self, k: int) -> int:
        """The sender's last publication step at or before k (-1: none yet)."""
        off = self.offset
        return -1 if k < off else k - (k - off) % self.period

    def mark(self, m: int) -> None:
        """Record the arrival of publication m (not seen before)."""
        nxt = self.offset if self.floor < self.offset else self.floor + self.period
        if m != nxt:
            self.seen.add(m)
            return
        self.floor = m
        seen = self.seen
        while seen:
            nxt = self.floor + self.period
            if nxt not in seen:
                break
            seen.discard(nxt)
            self.floor = nxt


def publications(n_steps: int, period: int, offset: int) -> int:
    """How many steps of a run of ``n_steps`` an agent updating every ``period`` steps from ``offset`` publishes at."""
    return 0 if n_steps <= offset else (n_steps - 1 - offset) // period + 1


def link_ends(links: Sequence[Link]) -> tuple[NDArray, NDArray]:
    """``(src, dst)`` of each link, int64 arrays (the agent file's ``link_src``, ``link_dst``)."""
    return (
        np.array([lk.src for lk in links], dtype=np.int64),
        np.array([lk.dst for lk in links], dtype=np.int64),
    )


__all__ = [
    "CHUNK",
    "CONFLICT_LOG_MAX",
    "CONTENT",
    "INCONSISTENT",
    "PLAUSIBLE_PERIODS",
    "PLAUSIBLE_S",
    "RING",
    "RING_MASK",
    "SESSION",
    "Counters",
    "FateStream",
    "Row",
    "link_ends",
    "publications",
]
