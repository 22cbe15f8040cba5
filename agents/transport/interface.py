"""The transport interface an agent talks to: a delivery, a subscription's inbox, the transport itself.

:class:`Transport` and :class:`Inbox` name what an agent needs of the network;
:class:`agents.transport.zenoh_transport.ZenohTransport` implements them on an open
``zenoh.Session`` and :class:`agents.transport.memory.MemoryTransport` on an
in-process bus. Every subscription is a queue (an :class:`Inbox`) that the agent's
step loop reads, so nothing of the agent runs in a callback. Keys are Zenoh's
(``*`` one chunk, ``**`` any number): :func:`key_matches` is their matcher.

Each publication carries the sender's wall-clock time, so a receiver can measure
the message's latency and, in realtime mode, the age of the data it uses, and the
publishing session's identity (:func:`new_session_id`), so a receiver tells two
sessions publishing as one agent from one agent.
"""

from __future__ import annotations

import secrets
from typing import NamedTuple, Protocol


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
    """Whether the chunks ``key`` match the chunks ``pat`` (recursive on ``**``)."""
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
