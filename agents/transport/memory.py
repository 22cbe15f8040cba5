"""The in-memory transport the tests use: a bus in one process, shared by the agents of its threads.

A :class:`MemoryBus` stands in for a Zenoh network (subscriptions, liveliness
tokens, a router that can be taken away); each agent gets a
:class:`MemoryTransport` on it. Publications are delivered synchronously and in
order, and as they were published: like Zenoh's, the bus impairs nothing.
"""

from __future__ import annotations

import math
import queue
import threading
import time

from agents.transport.interface import TOKEN_DOWN, TOKEN_UP, Delivery, key_matches, new_session_id


class MemoryInbox:
    """An :class:`Inbox` on a ``queue.SimpleQueue``."""

    def __init__(self, key_expr: str) -> None:
        self.key_expr = key_expr
        self._queue: queue.SimpleQueue[Delivery] = queue.SimpleQueue()

    def recv(self, timeout: float) -> Delivery | None:
        """Return the next delivery within ``timeout`` seconds, else None."""
        try:
            return self._queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None

    def poll(self) -> Delivery | None:
        """Return the next delivery, or None at once."""
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def put(self, d: Delivery) -> None:
        """Queue ``d``."""
        self._queue.put(d)


class MemoryBus:
    """An in-process stand-in for a Zenoh network: shared subscriptions and tokens.

    Every :class:`MemoryTransport` made from one bus sees the others'
    publications and tokens, synchronously and in order. Thread-safe.

    Attributes
    ----------
    log : list of (str, bytes)
        Every publication, in order (what a tap on the wire would see).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[tuple[MemoryInbox, MemoryTransport]] = []
        self._tokens: dict[str, int] = {}
        self._watchers: list[tuple[MemoryInbox, MemoryTransport]] = []
        self.log: list[tuple[str, bytes]] = []
        self._down_at: float | None = None
        self._outages: list[tuple[float, float]] = []

    def transport(self) -> MemoryTransport:
        """Make a new endpoint on this bus."""
        return MemoryTransport(self)

    @property
    def subscriptions(self) -> list[str]:
        """Key expressions subscribed to now, by every endpoint."""
        with self._lock:
            return [box.key_expr for box, _ in self._subs]

    def set_link(self, up: bool) -> None:
        """Take the bus's router away (``up=False``) or bring it back, for every endpoint at once.

        While it is away a publication is lost and no token is seen, as a Zenoh
        client sees it; subscriptions and tokens come back with it.
        """
        with self._lock:
            now = time.time()
            if not up and self._down_at is None:
                self._down_at = now
            elif up and self._down_at is not None:
                self._outages.append((self._down_at, now))
                self._down_at = None

    def _link_down_since(self) -> float | None:
        with self._lock:
            return self._down_at

    def _link_outages(self) -> list[tuple[float, float]]:
        with self._lock:
            return [*self._outages, *([(self._down_at, math.nan)] if self._down_at is not None else [])]

    def deliver(self, key: str, payload: bytes, sent: float, resend: bool = False, source: int = 0) -> None:
        """Hand ``payload`` to every subscriber whose key expression matches ``key`` (nothing while the bus is down)."""
        with self._lock:
            if self._down_at is not None:
                return
            self.log.append((key, payload))
            targets = [box for box, _ in self._subs if key_matches(box.key_expr, key)]
        now = time.time()
        for box in targets:
            box.put(Delivery(key, payload, sent, now, resend, source))

    def _subscribe(self, box: MemoryInbox, t: MemoryTransport) -> None:
        with self._lock:
            self._subs.append((box, t))

    def _unsubscribe(self, t: MemoryTransport) -> None:
        with self._lock:
            self._subs = [(b, s) for b, s in self._subs if s is not t]
            self._watchers = [(b, s) for b, s in self._watchers if s is not t]

    def _watch(self, box: MemoryInbox, t: MemoryTransport) -> None:
        with self._lock:
            self._watchers.append((box, t))

    def _token(self, key: str, delta: int) -> None:
        with self._lock:
            before = self._tokens.get(key, 0)
            n = before + delta
            if n > 0:
                self._tokens[key] = n
            else:
                self._tokens.pop(key, None)
            change = TOKEN_UP if before == 0 and n > 0 else TOKEN_DOWN if before > 0 and n <= 0 else None
            targets = [b for b, _ in self._watchers if key_matches(b.key_expr, key)] if change else []
        now = time.time()
        for box in targets:
            box.put(Delivery(key, change, now, now))  # type: ignore[arg-type]

    def _alive(self, expr: str) -> set[str]:
        with self._lock:
            if self._down_at is not None:
                return set()
            return {k for k in self._tokens if key_matches(expr, k)}


class MemoryTransport:
    """A :class:`Transport` on a :class:`MemoryBus`; the fake the node tests use.

    Parameters
    ----------
    bus : MemoryBus

    Attributes
    ----------
    subscriptions : list of str
        What this endpoint subscribed to, in order.
    """

    def __init__(self, bus: MemoryBus, session_id: int | None = None) -> None:
        self._bus = bus
        self._tokens: list[str] = []
        self._inboxes: list[MemoryInbox] = []
        self._pending: list[Delivery] = []
        self.subscriptions: list[str] = []
        self._closed = False
        self.session_id = new_session_id() if session_id is None else session_id

    def publish(self, key: str, payload: bytes, resend: bool = False) -> None:
        """Publish to every matching subscription on the bus, with this endpoint's session identity."""
        if self._closed:
            raise RuntimeError("transport is closed")
        self._bus.deliver(key, bytes(payload), time.time(), resend, self.session_id)

    def declare_publisher(self, key: str) -> None:
        """Nothing to make ready on the bus."""

    def subscribe(self, key_expr: str) -> MemoryInbox:
        """Subscribe to ``key_expr`` (injected deliveries that match are queued first)."""
        box = MemoryInbox(key_expr)
        for d in self._pending:
            if key_matches(key_expr, d.key):
                box.put(d)
        self._pending = [d for d in self._pending if not key_matches(key_expr, d.key)]
        self.subscriptions.append(key_expr)
        self._inboxes.append(box)
        self._bus._subscribe(box, self)
        return box

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token on the bus."""
        self._tokens.append(key)
        self._bus._token(key, +1)

    def alive(self, key_expr: str) -> set[str]:
        """Return the live tokens matching ``key_expr``."""
        return self._bus._alive(key_expr)

    def watch_tokens(self, key_expr: str) -> MemoryInbox:
        """Follow the bus's tokens matching ``key_expr`` (see :meth:`Transport.watch_tokens`)."""
        box = MemoryInbox(key_expr)
        self._bus._watch(box, self)  # the tokens alive now are reported too, as zenoh's history=True does
        now = time.time()
        for key in sorted(self._bus._alive(key_expr)):
            box.put(Delivery(key, TOKEN_UP, now, now))
        return box

    def inject(self, key: str, payload: bytes, sent: float | None = None, source: int = 0) -> None:
        """Deliver ``payload`` on ``key`` to this endpoint alone, as if from the wire (tests of bad input).

        Before a matching subscription exists the delivery waits for it. ``source``
        is the session identity it claims (0: none, as an outsider's put carries).
        """
        now = time.time()
        d = Delivery(key, bytes(payload), now if sent is None else sent, now, False, source)
        boxes = [b for b in self._inboxes if key_matches(b.key_expr, key)]
        if not boxes:
            self._pending.append(d)
        for b in boxes:
            b.put(d)

    def close(self) -> None:
        """Withdraw this endpoint's tokens and subscriptions."""
        if self._closed:
            return
        self._closed = True
        for k in self._tokens:
            self._bus._token(k, -1)
        self._tokens.clear()
        self._bus._unsubscribe(self)

    def link_down_since(self) -> float | None:
        """When the bus's router went away (:meth:`MemoryBus.set_link`), or None."""
        return self._bus._link_down_since()

    def link_outages(self) -> list[tuple[float, float]]:
        """The bus's router outages so far (see :meth:`Transport.link_outages`)."""
        return self._bus._link_outages()
