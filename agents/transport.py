"""The small transport interface an agent talks to, over Zenoh or in memory.

An agent needs four things of the network: publish bytes on a key, subscribe
to keys and read what arrived (with a deadline), declare its liveliness token
and see which tokens are alive. :class:`Transport` and :class:`Inbox` name them;
:class:`ZenohTransport` implements them on an open ``zenoh.Session`` and
:class:`MemoryTransport` on an in-process :class:`MemoryBus` for tests (several
agents in threads of one process). Impairment models wrap this interface rather
than living in the agent.

Every subscription is a queue (an :class:`Inbox`) that the agent's step loop
reads; over Zenoh it is a subscriber with a ``zenoh.handlers.FifoChannel``, so
nothing runs in a callback. Waiting with a deadline, which lockstep needs to
name a silent neighbour instead of hanging, is done without polling: see
:class:`ZenohInbox`.

Each publication carries the sender's wall-clock time as an 8-byte attachment,
so a receiver can measure the message's latency and, in realtime mode, the age of
the data it uses; the payload itself is the msgpack message, untouched.

Router loss: a client session (:func:`zenoh_config`) reconnects to its router by
itself, retrying every 100-500 ms for as long as the session is open, and zenoh
re-declares its subscriptions and liveliness tokens on the new link. What was
published while it had no router is lost (the publication is dropped at once, it
does not block). :class:`LinkWatch` tells a process whether it has its router and
since when it has not; :meth:`Transport.link_down_since` and
:meth:`Transport.link_outages` pass that on to the agent.
"""

from __future__ import annotations

import math
import os
import queue
import secrets
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

_STAMP = struct.Struct("<d")
# A resend's attachment: the send time and one byte more, so a receiver counts a resent copy of a step it
# has apart from a duplicate (resends depend on timing, duplicates only on what was put on the wire).
_RESEND_STAMP = struct.Struct("<d?")
# The same with the publishing session's identity after it (a random 64-bit number per transport), so a
# receiver tells two sessions publishing as one agent (a stolen credential, a forger) from one agent.
_STAMP_SID = struct.Struct("<dQ")
_RESEND_STAMP_SID = struct.Struct("<d?Q")


def new_session_id() -> int:
    """A random nonzero 64-bit session identity (0 is what a publication without one carries)."""
    return secrets.randbits(64) | 1


TOKEN_UP, TOKEN_DOWN = b"+", b"-"  # payloads of :meth:`Transport.watch_tokens` deliveries


class Delivery(NamedTuple):
    """One received publication.

    Attributes
    ----------
    key : str
        The concrete key it was published on.
    payload : bytes
    sent : float
        Sender's ``time.time()`` at publication (NaN if it carried none).
    received : float
        Receiver's ``time.time()`` when its step loop took it (from a Zenoh FIFO,
        when it was read; on the memory bus, when it was queued). ``received -
        sent`` is the latency as the agent experiences it.
    resend : bool
        The sender marked it a resend (``publish(..., resend=True)``).
    source : int
        The publishing session's identity (:func:`new_session_id`); 0 when the
        publication carried none (an outsider's put, an older sender).
    """

    key: str
    payload: bytes
    sent: float
    received: float
    resend: bool = False
    source: int = 0


class Inbox(Protocol):
    """The queue of one subscription, read by the step loop."""

    def recv(self, timeout: float) -> Delivery | None:
        """Return the next delivery, waiting at most about ``timeout`` seconds (None if none came)."""
        ...

    def poll(self) -> Delivery | None:
        """Return the next delivery, or None at once."""
        ...


class Transport(Protocol):
    """What an agent needs of the network."""

    def publish(self, key: str, payload: bytes, resend: bool = False) -> None:
        """Publish ``payload`` on the concrete key ``key`` (reliably, in order per key); ``resend``: marked so."""
        ...

    def declare_publisher(self, key: str) -> None:
        """Make ready to publish on ``key`` now, so that the first :meth:`publish` there costs no more than the rest."""
        ...

    def subscribe(self, key_expr: str) -> Inbox:
        """Subscribe to ``key_expr``; what arrives is queued in the returned inbox."""
        ...

    def declare_token(self, key: str) -> None:
        """Declare this process's liveliness token ``key`` (withdrawn when the transport closes)."""
        ...

    def alive(self, key_expr: str) -> set[str]:
        """Return the keys of the liveliness tokens matching ``key_expr`` that are alive now."""
        ...

    def watch_tokens(self, key_expr: str) -> Inbox:
        """Follow the liveliness tokens matching ``key_expr``: a delivery per change, from now on.

        Each delivery's ``key`` is the token's and its payload :data:`TOKEN_UP` or
        :data:`TOKEN_DOWN`; a process that dies, however, has its tokens withdrawn
        by the network (zenoh: when its session's link closes or its lease ends).
        """
        ...

    def close(self) -> None:
        """Withdraw tokens and subscriptions; idempotent."""
        ...

    def link_down_since(self) -> float | None:
        """Wall-clock time (``time.time()``) since which this process has had no link (its router), or None."""
        ...

    def link_outages(self) -> list[tuple[float, float]]:
        """Every interval without a link so far, ``(start, end)`` in wall-clock seconds; end NaN while it lasts."""
        ...


# --------------------------------------------------------------------------- key matching
def key_matches(key_expr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches ``key_expr`` (``*`` one chunk, ``**`` any number)."""
    return _match(key_expr.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_match(pat[1:], key[n:]) for n in range(len(key) + 1))
    if not key:
        return False
    if head == "*" or head == key[0]:
        return _match(pat[1:], key[1:])
    return False


# --------------------------------------------------------------------------- in memory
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


# --------------------------------------------------------------------------- Zenoh
@dataclass(frozen=True)
class Security:
    """How one process authenticates on a Zenoh network; the default authenticates nothing.

    Paths are strings (they go into the Zenoh configuration as they are). What is
    set is what is used: ``user`` and ``password`` are sent on every link this
    process opens (zenoh's ``transport/auth/usrpwd``: the accepting side checks them,
    the opening side checks nothing); ``users_file`` is the ``user:password``
    dictionary that links this process accepts are checked against (the router,
    and peers, which accept their peers' links); the TLS files make every ``tls/``
    link mutually authenticated: the certificate is shown on links this process
    opens and on those it accepts, and the other side's must be signed by ``tls_ca``.

    Attributes
    ----------
    user, password : str or None
    users_file : str or None
    tls_ca, tls_cert, tls_key : str or None
        The CA's certificate, and this process's certificate and private key (PEM).
    """

    user: str | None = None
    # Settings end up in logs and tracebacks: their repr never shows the password.
    password: str | None = field(default=None, repr=False)
    users_file: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    @property
    def tls(self) -> bool:
        """Whether TLS files are given."""
        return self.tls_ca is not None


def apply_security(conf: Any, security: Security | None) -> Any:
    """Write ``security`` into the ``zenoh.Config`` ``conf`` (in place) and return it.

    Used for the agents', recorder's and launcher's sessions (:func:`zenoh_config`)
    and the router's (``router.server.router_config``), so every process states its
    credentials in the same keys.
    """
    import json

    if security is None:
        return conf

    def put(key: str, value: object) -> None:
        conf.insert_json5(key, json.dumps(value))

    if security.user is not None:
        put("transport/auth/usrpwd/user", security.user)
        put("transport/auth/usrpwd/password", security.password or "")
    if security.users_file is not None:
        put("transport/auth/usrpwd/dictionary_file", security.users_file)
    if security.tls_ca is not None:
        put("transport/link/tls/root_ca_certificate", security.tls_ca)
        # One certificate for both ends: a peer both opens and accepts links. With
        # enable_mtls a listener asks for the other side's certificate and an opener
        # sends its own (without it, zenoh 1.10's opener sends none and is refused).
        for side in ("connect", "listen"):
            if security.tls_cert is not None:
                put(f"transport/link/tls/{side}_certificate", security.tls_cert)
            if security.tls_key is not None:
                put(f"transport/link/tls/{side}_private_key", security.tls_key)
        put("transport/link/tls/enable_mtls", True)
    return conf


# A client's reconnection to its router (zenoh's connect/retry): after the link drops, zenoh tries at once,
# then after 100, 200, 400, 500, 500, ... ms, until the session is closed; zenoh's default (1 s doubling to
# 4 s) brought clients back seconds after their router (docs/decisions.md). A try costs one refused TCP
# connection on loopback, nothing worth saving.
CLIENT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2.0}

# How a peer opens (zenoh_config, mode "peer"). zenoh 1.10's default lets zenoh.open return at once and
# connects to the peers from background tasks on its one "net" runtime thread, which take the routing
# lock (ctrl_lock) for each new link and the start-conditions mutex after it; meanwhile a receiving
# thread handling a new link's initial declarations holds ctrl_lock and blocks on that same mutex
# (hat/peer/interests.rs route_declare_final, gossip.rs link_states: block_in_place). When the mutex is
# handed to a net task that the blocked net thread cannot run, the session wedges for good: every
# declaration waits for ctrl_lock (zenoh issue 2581, fixed upstream after 1.10.2; zenoh-c 1308). gdb
# showed a second form of it: the main thread in declare_subscriber (or a liveliness get) holding
# ctrl_lock while blocked in a send over a low-latency link, and the receiving threads and the
# acceptor of a new (redundant) link all waiting for ctrl_lock.
# Gossip's autoconnect tasks are the other net tasks on that mutex, and redundant links besides (a
# peer also lost the others' tokens for good: "came up and left"); a launched mesh is explicit (each
# peer connects to every one before it), so gossip only adds churn. So a peer gossips nothing and
# connects inside zenoh.open, in order, retrying every PEER_RETRY period while the peer it connects
# to is not listening yet: no net task ever takes the mutex, and open returns with every link up.
# A peer still unreachable after PEER_CONNECT_TIMEOUT_MS fails the open (one line, not a hang).
# Only both changes together made every start come up (`hetdat bench starts`; counts in docs/decisions.md).
PEER_RETRY = {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 2.0}
PEER_CONNECT_TIMEOUT_MS = 60_000


def zenoh_config(
    mode: str = "client",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    base: Any = None,
    lowlatency: bool = True,
    security: Security | None = None,
) -> Any:
    """Build a ``zenoh.Config`` for an agent, recorder or router: explicit endpoints, no multicast scouting.

    Parameters
    ----------
    mode : {"client", "peer", "router"}
    connect, listen : iterable of str
        Endpoints such as ``tcp/127.0.0.1:7447`` or ``tls/127.0.0.1:7447``.
    base : zenoh.Config, optional
        Configuration to start from (e.g. read from a file); modified in place.
    lowlatency : bool
        Ask for zenoh's low-latency links (clients and peers only; see below).
    security : Security, optional
        Credentials and certificates (:func:`apply_security`); default none.

    Notes
    -----
    A client opens with one attempt to reach its router (``connect/timeout_ms``
    0, ``connect/exit_on_failure`` true: ``zenoh.open`` fails at once for a
    wrong endpoint or refused credentials, rather than retrying them), and once
    open it never gives its router up: when the link drops, zenoh retries it
    every :data:`CLIENT_RETRY` period until the session closes, and re-declares
    the session's subscriptions and liveliness tokens on the new link.

    A peer connects to every ``connect`` endpoint inside ``zenoh.open``, one
    after the other, retrying each every :data:`PEER_RETRY` period until it
    listens; ``zenoh.open`` returns with every link up, or fails once
    :data:`PEER_CONNECT_TIMEOUT_MS` has passed. Peers gossip nothing: the mesh
    is the one their endpoints name. Both keep zenoh 1.10's peers out of a
    start-up deadlock (see :data:`PEER_RETRY`).
    """
    import json

    import zenoh

    conf = base if base is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")  # no multicast, nothing to scout: open at once, not after 500 ms
    connect, listen = list(connect), list(listen)
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif mode != "router":
        # A client or peer given no endpoint to listen on listens nowhere,
        # rather than on zenoh's default of every interface.
        conf.insert_json5("listen/endpoints", "[]")
    if mode == "client":
        # Stated rather than left to zenoh's defaults, which are mode-dependent and were these in 1.10.
        conf.insert_json5("connect/timeout_ms", "0")
        conf.insert_json5("connect/exit_on_failure", "true")
        conf.insert_json5("connect/retry", json.dumps(CLIENT_RETRY))
    elif mode == "peer":
        # Connect inside zenoh.open, every endpoint in turn, and gossip nothing (see PEER_RETRY).
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("connect/timeout_ms", json.dumps(PEER_CONNECT_TIMEOUT_MS))
        conf.insert_json5("connect/exit_on_failure", "true")
        conf.insert_json5("connect/retry", json.dumps(PEER_RETRY))
    if mode != "router" and lowlatency:
        # The low-latency transport (without QoS priorities, which it cannot have) sends
        # from the publishing thread instead of waking zenoh's transmission task: fewer
        # context switches per message, more lockstep steps per second (docs/decisions.md).
        # Our router asks for it too (router/server.py);
        # a node that does not (the recorder, a realtime agent: agents.node.process.agent_zenoh_config) negotiates
        # the ordinary transport with us.
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return apply_security(conf, security)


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
        except Exception:  # noqa: BLE001, S110 - the session may already be closing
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
            except Exception:  # noqa: BLE001, S110 - the session may already be closing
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
                except Exception:  # noqa: BLE001 - the session is closing; nothing left to wake
                    return


WATCH_PERIOD = 0.025
IDLE_TICKS = 40  # a second of ticks with nothing armed: the watchdog sleeps until the next arm
# What a process gives zenoh's session close once its work is done: closing while every process of a run
# stops at once (a SIGKILLed launcher's children get SIGTERM together) hung zenoh 1.10's close of the
# router in about one stop in ten, and a process left running is a process left behind.
CLOSE_GRACE_S = 3.0


def exit_unless_closed(closed: threading.Event, grace_s: float, code: list[int], who: str) -> None:
    """End the process with ``code[0]`` unless ``closed`` is set within ``grace_s``: a session close that hangs.

    Run in a daemon thread started just before the close (:func:`guard_close`);
    the caller sets ``closed`` once the close returned (or failed), so a process,
    or a test running the code in-process, that closed in time is never ended by it.
    """
    if not closed.wait(grace_s):
        print(f"hetdat {who}: the Zenoh session did not close within {grace_s:g} s; exiting", file=sys.stderr)
        sys.stderr.flush()
        os._exit(code[0])


def guard_close(closed: threading.Event, code: list[int], who: str) -> None:
    """Start :func:`exit_unless_closed` with :data:`CLOSE_GRACE_S` in a daemon thread: call it just before a close."""
    guard = (closed, CLOSE_GRACE_S, code, who)
    threading.Thread(target=exit_unless_closed, args=guard, name="close-grace", daemon=True).start()
