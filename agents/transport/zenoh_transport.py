"""The transport interface on an open ``zenoh.Session``: publishers, FIFO subscribers, liveliness, the link.

:class:`ZenohTransport` implements :class:`agents.transport.interface.Transport`.
Every subscription is a subscriber with a ``zenoh.handlers.FifoChannel`` read by
the step loop, so nothing runs in a callback. Waiting with a deadline, which
lockstep needs to name a silent neighbour instead of hanging, is done without
polling: see :class:`ZenohInbox`. Each publication carries the sender's
wall-clock time and session identity as an attachment; the payload itself is the
msgpack message, untouched. :class:`LinkWatch` follows whether the session has
its router, for :meth:`ZenohTransport.link_down_since` and
:meth:`ZenohTransport.link_outages`.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

from agents.transport.interface import TOKEN_DOWN, TOKEN_UP, Delivery, new_session_id

_STAMP = struct.Struct("<d")
# A resend's attachment: the send time and one byte more, so a receiver counts a resent copy of a step it
# has apart from a duplicate (resends depend on timing, duplicates only on what was put on the wire).
_RESEND_STAMP = struct.Struct("<d?")
# The same with the publishing session's identity after it (a random 64-bit number per transport), so a
# receiver tells two sessions publishing as one agent (a stolen credential, a forger) from one agent.
_STAMP_SID = struct.Struct("<dQ")
_RESEND_STAMP_SID = struct.Struct("<d?Q")


class LinkWatch:
    """Whether a Zenoh session has a link to the network (a client: to its router), and when it had none.

    A transport-events listener with a callback (it only notes the time under a
    lock, so nothing of the step loop runs there) follows the session's
    transports; the session is *down* while it has none. Losing the router is
    seen at once on a host where its process dies (the kernel closes its
    sockets); a router host that vanishes without closing them is seen after
    zenoh's lease (10 s by default).

    Parameters
    ----------
    session : zenoh.Session
    clock : callable
        Wall clock, seconds (``time.time``): outages of different processes are compared.
    """

    def __init__(self, session: Any, clock: Callable[[], float] = time.time) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._links: set[str] = set()
        self._down_at: float | None = None
        self._outages: list[tuple[float, float]] = []
        self._closed = False
        # history=False: zenoh 1.10 panics listing existing low-latency transports from a thread
        # outside its runtime (router/server.py); the links open now are listed here instead.
        self._listener = session.info.declare_transport_events_listener(self._event, history=False)
        now = [str(z) for z in (*session.info.routers_zid(), *session.info.peers_zid())]
        with self._lock:
            self._links.update(now)
            if not self._links:
                self._down_at = clock()

    def _event(self, ev: Any) -> None:
        import zenoh

        zid, up = str(ev.transport.zid), ev.kind == zenoh.SampleKind.PUT
        with self._lock:
            if self._closed:
                return
            if up:
                self._links.add(zid)
                if self._down_at is not None:
                    self._outages.append((self._down_at, self._clock()))
                    self._down_at = None
            else:
                self._links.discard(zid)
                if not self._links and self._down_at is None:
                    self._down_at = self._clock()

    @property
    def up(self) -> bool:
        """Whether the session has a link now."""
        return self.down_since() is None

    def down_since(self) -> float | None:
        """When the session lost its last link (clock seconds), or None while it has one."""
        with self._lock:
            return self._down_at

    def outages(self) -> list[tuple[float, float]]:
        """Every interval without a link so far, ``(start, end)``; end NaN for one that lasts."""
        with self._lock:
            ongoing = [(self._down_at, math.nan)] if self._down_at is not None else []
            return [*self._outages, *ongoing]

    def close(self) -> None:
        """Stop following the session (before it closes: its own closing is no outage)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._listener.undeclare()
        except Exception:
            pass


_WAKE = b"hetdat-wake"
_new_tuple = tuple.__new__


class ZenohInbox:
    """An :class:`Inbox` on a subscriber with a ``zenoh.handlers.FifoChannel``.

    ``FifoChannel.recv`` blocks without a deadline, so a wait with a timeout is a
    plain blocking ``recv`` that the transport's watchdog thread ends, once the
    deadline has passed, by publishing an empty wake-up sample on the same key to
    this session only (``Locality.SESSION_LOCAL``): the inbox returns None for it.
    """

    def __init__(self, transport: ZenohTransport, key_expr: str, subscriber: Any) -> None:
        self.key_expr = key_expr
        self._t = transport
        self._sub = subscriber
        self._fixed = "*" not in key_expr and "$" not in key_expr
        self.wake_key = "/".join("_wake" if "*" in c or "$" in c else c for c in key_expr.split("/"))

    def poll(self) -> Delivery | None:
        """Return the next delivery, or None at once."""
        while True:
            s = self._sub.try_recv()
            if s is None:
                return None
            d = self._delivery(s)
            if d is not None:
                return d

    def recv(self, timeout: float) -> Delivery | None:
        """Return the next delivery, or None once ``timeout`` has passed (to the watchdog's resolution)."""
        s = self._sub.try_recv()
        if s is not None:
            d = self._delivery(s)
            if d is not None:
                return d
        if timeout <= 0:
            return None
        self._t._arm(self.wake_key, time.monotonic() + timeout)
        try:
            s = self._sub.recv()
        finally:
            self._t._disarm()
        return self._delivery(s)

    def _delivery(self, sample: Any) -> Delivery | None:
        now = time.time()
        att = sample.attachment
        sent, resend, source = math.nan, False, 0
        if att is not None:
            raw = att.to_bytes()
            n = len(raw)
            if n == 16:  # the usual stamp: the delivery built at once (no named tuple __new__, a Python call)
                sent, source = _STAMP_SID.unpack(raw)
                key = self.key_expr if self._fixed else str(sample.key_expr)
                return _new_tuple(Delivery, (key, sample.payload.to_bytes(), sent, now, False, source))
            elif n == 17:
                sent, resend, source = _RESEND_STAMP_SID.unpack(raw)
            elif n == 8:
                sent = _STAMP.unpack(raw)[0]
            elif n == 9:
                sent, resend = _RESEND_STAMP.unpack(raw)
            elif raw == _WAKE:
                return None
        key = self.key_expr if self._fixed else str(sample.key_expr)
        return Delivery(key, sample.payload.to_bytes(), sent, now, resend, source)


class ZenohTokenInbox(ZenohInbox):
    """The inbox of a liveliness subscriber: a delivery per token that appears (``+``) or goes (``-``)."""

    def _delivery(self, sample: Any) -> Delivery | None:
        now = time.time()
        gone = sample.kind == self._t._zenoh.SampleKind.DELETE
        return Delivery(str(sample.key_expr), TOKEN_DOWN if gone else TOKEN_UP, now, now)


class ZenohTransport:
    """A :class:`Transport` on an open ``zenoh.Session`` (which the caller opens and closes).

    Publications are reliable and block under congestion (lockstep must not lose
    a message). They are not ``express``: on an ordinary link (to the recorder)
    zenoh's transmission task then batches what is queued, which made lockstep
    faster (docs/decisions.md); the low-latency links between agents and router
    send at once either way. Subscribers use FIFO channels read by the step loop;
    nothing runs in a callback.

    Parameters
    ----------
    session : zenoh.Session
    capacity : int
        Capacity of each subscriber's FIFO channel.

    Attributes
    ----------
    link : LinkWatch
        Whether the session has its router (:meth:`link_down_since`, :meth:`link_outages`).
    """

    def __init__(self, session: Any, capacity: int = 4096) -> None:
        import zenoh

        self._zenoh = zenoh
        self._session = session
        self._capacity = capacity
        self.link = LinkWatch(session)
        self._publishers: dict[str, Any] = {}
        self._subscribers: list[Any] = []
        self._tokens: list[Any] = []
        self._closed = False
        self._armed: tuple[str, float] | None = None
        self._stop = threading.Event()
        self._any_armed = threading.Event()  # set by an arm (and by close): the idle watchdog waits for it
        self._watchdog = threading.Thread(target=self._watch, name="hetdat-transport-watchdog", daemon=True)
        self._watchdog.start()
        self.session_id = new_session_id()

    def publish(self, key: str, payload: bytes, resend: bool = False) -> None:
        """Publish through a publisher declared once per key, with the send time (and a resend's mark) attached."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._declare_publisher(key)
        now, sid = time.time(), self.session_id
        pub.put(payload, attachment=_RESEND_STAMP_SID.pack(now, True, sid) if resend else _STAMP_SID.pack(now, sid))

    def declare_publisher(self, key: str) -> None:
        """Declare the publisher of ``key`` now (a client's first declaration waits on its router)."""
        if key not in self._publishers:
            self._declare_publisher(key)

    def _declare_publisher(self, key: str) -> Any:
        z = self._zenoh
        pub = self._session.declare_publisher(
            key, congestion_control=z.CongestionControl.BLOCK, express=False, reliability=z.Reliability.RELIABLE
        )
        self._publishers[key] = pub
        return pub

    def subscribe(self, key_expr: str) -> ZenohInbox:
        """Declare a subscriber with a FIFO channel; return its inbox."""
        sub = self._session.declare_subscriber(key_expr, self._zenoh.handlers.FifoChannel(self._capacity))
        self._subscribers.append(sub)
        return ZenohInbox(self, key_expr, sub)

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token."""
        self._tokens.append(self._session.liveliness().declare_token(key))

    def watch_tokens(self, key_expr: str) -> ZenohTokenInbox:
        """A liveliness subscriber with a FIFO channel (see :meth:`Transport.watch_tokens`); to poll, not block on."""
        # history: the tokens alive now are reported too. Without it a session is never told of a token
        # declared before its subscriber, and so never of that token going (some agents missed a loss).
        # Two sessions declaring one key are merged by the router (one "+", one "-" when the last goes): a
        # second session as an agent is found by its publications' identity, not here (docs/decisions.md).
        sub = self._session.liveliness().declare_subscriber(
            key_expr, self._zenoh.handlers.FifoChannel(256), history=True
        )
        self._subscribers.append(sub)
        return ZenohTokenInbox(self, key_expr, sub)

    def alive(self, key_expr: str) -> set[str]:
        """Return the live tokens matching ``key_expr``, from a liveliness query (at most 1 s)."""
        out: set[str] = set()
        for reply in self._session.liveliness().get(key_expr, timeout=1.0):
            if reply.ok is not None:
                out.add(str(reply.ok.key_expr))
        return out

    def link_down_since(self) -> float | None:
        """Wall-clock time since which the session has had no link (its router), or None."""
        return self.link.down_since()

    def link_outages(self) -> list[tuple[float, float]]:
        """The session's intervals without a link, wall-clock seconds (see :class:`LinkWatch`)."""
        return self.link.outages()

    def close(self) -> None:
        """Stop the watchdog; undeclare tokens, subscribers and publishers (the session is the caller's)."""
        if self._closed:
            return
        self._closed = True
        self.link.close()
        self._stop.set()
        self._any_armed.set()
        self._watchdog.join(timeout=1.0)
        for ent in [*self._tokens, *self._subscribers, *self._publishers.values()]:
            try:
                ent.undeclare()
            except Exception:
                pass
        self._tokens.clear()
        self._subscribers.clear()
        self._publishers.clear()

    # A blocking recv announces its deadline here; the watchdog wakes it when it passes.
    def _arm(self, wake_key: str, deadline: float) -> None:
        self._armed = (wake_key, deadline)
        # Set only when clear: a set takes the event's lock every time, and a lockstep agent arms at almost every
        # step. The watchdog clears it, then looks at _armed again, so an arm after that clear sees it clear.
        if not self._any_armed.is_set():
            self._any_armed.set()

    def _disarm(self) -> None:
        self._armed = None

    def _watch(self) -> None:
        """Every :data:`WATCH_PERIOD` while a recv is armed, wake it once its deadline has passed.

        After :data:`IDLE_TICKS` ticks in a row with nothing armed it sleeps until
        an arm: a realtime agent's step loop never blocks in a recv once its
        neighbours are heard, and a watchdog ticking 40 times a second in each of
        32 agents was 1,280 wake-ups a second on the machine's two cores. Not at
        the first idle tick: a lockstep agent arms at almost every step, and a
        watchdog woken by each arm would wake far more often than it ticks.
        """
        z = self._zenoh
        idle = 0
        while not self._stop.is_set():
            idle = idle + 1 if self._armed is None else 0
            if idle >= IDLE_TICKS:
                self._any_armed.clear()
                if self._armed is None:  # checked again after the clear: an arm from here on sets it anew
                    self._any_armed.wait()
                idle = 0
                continue
            if self._stop.wait(WATCH_PERIOD):
                return
            armed = self._armed
            if armed is not None and time.monotonic() >= armed[1]:
                try:
                    self._session.put(armed[0], b"", attachment=_WAKE, allowed_destination=z.Locality.SESSION_LOCAL)
                except Exception:
                    return


WATCH_PERIOD = 0.025
IDLE_TICKS = 40  # a second of ticks with nothing armed: the watchdog sleeps until the next arm
