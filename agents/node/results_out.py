"""An agent's end: its own files sent to the run's collector over its own session (:mod:`agents.wire.results`).

:func:`send_results` runs after the agent has written its file: it waits (at most
the run's ``timeout_s``) for the collector's token, publishes every chunk of its
bundle on its results key, and waits for the collector's acknowledgements; a
chunk still unacknowledged after :data:`ACK_WAIT_S` is sent again, up to
:data:`RESENDS` times, then the agent gives up saying so. Its local file stays
as it was either way: the collector names the agent it did not get.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from agents.transport.interface import Transport
from agents.wire import results as rw

RESENDS = 3  # rounds of resending what is unacknowledged before giving up
ACK_WAIT_S = 2.0  # how long a round waits for the acknowledgements of what it sent


@dataclass(frozen=True)
class Sent:
    """What :func:`send_results` achieved.

    Attributes
    ----------
    chunks : int
        Chunks of the bundle (0: nothing to send).
    acked : int
        Of those, acknowledged by the collector.
    resent : int
        Chunk publications beyond the first of each.
    detail : str
        One line: delivered, or why not.
    """

    chunks: int
    acked: int
    resent: int
    detail: str

    @property
    def delivered(self) -> bool:
        """Every chunk acknowledged."""
        return self.chunks > 0 and self.acked == self.chunks


def send_results(
    transport: Transport,
    run: str,
    agent_id: int,
    agent_dir: str | Path,
    step: int,
    t: float,
    timeout_s: float,
    say: Callable[[str], None],
    ack_wait_s: float = ACK_WAIT_S,
) -> Sent:
    """Send agent ``agent_id``'s files in ``agent_dir`` to the collector; never raises for a network failure."""
    who = f"agent {agent_id}: results"
    data = rw.bundle(agent_dir, agent_id)
    if data is None:
        say(f"{who}: no file of this agent in {agent_dir} to send")
        return Sent(0, 0, 0, "no file to send")
    if len(data) > rw.MAX_BUNDLE_BYTES:
        say(f"{who}: {len(data)} bytes, more than the collector takes ({rw.MAX_BUNDLE_BYTES}); kept here only")
        return Sent(0, 0, 0, "too large to send")
    pieces = rw.chunks(agent_id, step, t, data)
    acks = transport.subscribe(rw.ack_key(run, agent_id))  # before the first chunk: no ack can come first
    key = rw.results_key(run, agent_id)
    transport.declare_publisher(key)
    if not _await_collector(transport, run, timeout_s):
        say(f"{who}: no collector ({rw.collector_key(run)}) within {timeout_s:g} s; its file stays in {agent_dir}")
        return Sent(len(pieces), 0, 0, "no collector")
    acked: set[int] = set()
    resent = 0
    for rnd in range(1 + RESENDS):
        todo = [c for c in pieces if c.seq not in acked]
        if not todo:
            break
        for c in todo:
            transport.publish(key, rw.encode_chunk(c), resend=rnd > 0)
        resent += len(todo) if rnd else 0
        deadline = time.monotonic() + ack_wait_s
        while len(acked) < len(pieces) and (left := deadline - time.monotonic()) > 0:
            d = acks.recv(min(left, 0.1))
            ack = rw.decode_ack(d.payload) if d is not None else None
            if ack is not None and ack[0] == agent_id and ack[2] == len(pieces) and 0 <= ack[1] < len(pieces):
                acked.add(ack[1])
    if len(acked) == len(pieces):
        return Sent(len(pieces), len(acked), resent, f"{len(data)} bytes delivered in {len(pieces)} chunks")
    missing = len(pieces) - len(acked)
    detail = f"{missing} of {len(pieces)} chunks unacknowledged after {RESENDS} resends; giving up"
    say(f"{who}: {detail} (its file stays in {agent_dir})")
    return Sent(len(pieces), len(acked), resent, detail)


def _await_collector(transport: Transport, run: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    key = rw.collector_key(run)
    while True:
        if key in transport.alive(key):
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
