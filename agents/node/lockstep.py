"""Lockstep: a node driven step by step, each step waiting for the neighbour data it holds.

The channel model runs in steps, on the same counter-based draws as the
in-process engine, so the run is deterministic and equal to the engine
(impairments included). Step k waits for every message it holds and for every
neighbour's latest publication at or before k, which keeps neighbours in step
whatever the link does; a neighbour silent for ``timeout_s`` stops the agent with
an error naming it. While it waits longer than ``resend_s`` an agent republishes
its last two messages, which only matters if the transport lost one.

**Lookahead.** A link whose smallest possible delay is D >= 1 steps
(:func:`min_delay_steps`) means the receiver's step k holds the sender's state of a
step <= k - D at the latest, so the sender may run ahead and send several steps'
states in one message (the lookahead of conservative parallel discrete-event
simulation). An agent j sends ``B_j`` consecutive publications per message
(:func:`batch_sizes`: the smallest ``D // period`` over its outgoing links, at least
1, at most what fits :data:`agents.wire.messages.BATCH_MAX_BYTES`); its batches are
aligned on its publications (the n-th batch holds publications ``n B_j`` to
``(n + 1) B_j - 1``, the run's last one maybe fewer), so every receiver knows where
each begins. A receiver's step k then waits for j's latest publication at or before
``k - (B_j - 1) period_j`` instead of k: at most ``D - period_j`` back, so every
message it holds is still awaited, and always in a batch j sends at a step <= k,
so the agent at the smallest step can always go on (no deadlock). The result is
the engine's: what is held at each step, and each message's fate, are the
schedule's, drawn per original step message; only when the bytes travel changes.
A link with D = 0 keeps its sender at one state per message, for all its links
(they share the sender's one key). Off with ``run.lookahead = false``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from agents.channel.draws import delay_steps
from agents.channel.models import Link
from agents.node.endings import NeighbourTimeout, Stopped, few_ids
from agents.node.executor import DrivenNode
from agents.wire import messages as wire


class Lockstep:
    """Runs a node's steps from its current one to ``n_steps`` in lockstep (:meth:`run`).

    Parameters
    ----------
    node : DrivenNode
    """

    def __init__(self, node: DrivenNode) -> None:
        self._node = node
        # The wait asks the receiver after every delivery which inbox is awaited: it names them itself.
        for j, box in node.inboxes.items():
            node.receiver.attach(j, box)

    def run(self) -> None:
        """Take every step; raises what ends the run early (:mod:`agents.node.endings`)."""
        node = self._node
        settings, stepper, receiver = node.settings, node.stepper, node.receiver
        record, executor = node.trajectory, node.executor
        every, tel = settings.sample_every, settings.telemetry_every
        pending = receiver.pending_inbox  # the step begun's first awaited inbox; one call per delivery
        for k in range(settings.n_steps):
            if node.should_stop():
                raise Stopped
            if k % every == 0:
                record.sample()
            record.maybe_flush()
            upd = stepper.updates
            if upd:
                node.publish_step(k)
            if k % tel == 0:
                node.telemetry()
            receiver.begin(k)
            executor.drain()
            executor.wait(pending, self._timeout, settings.timeout_s, resend=True)  # at once if nothing is due
            if upd:
                node.step(receiver.values(k))
                record.updates_done += 1
            else:
                node.step(())

    def _timeout(self) -> None:
        node = self._node
        k = node.stepper.k
        node.executor.drain()  # what the others sent meanwhile
        missing = node.receiver.missing(k)
        if missing and not node.liveliness.router_check(f"lockstep step {k}"):
            raise NeighbourTimeout(
                f"agent {node.spec.id}: lockstep timeout: no message from neighbour(s) {few_ids(missing)} "
                f"for step {k} (t = {k * node.settings.dt:g} s) within {node.settings.timeout_s:g} s"
            )


def min_delay_steps(link: Link, dt: float) -> int:
    """D: the fewest steps any copy of a message on ``link`` (the message or its duplicate) takes to be usable.

    ``ceil(d / dt)`` of the smallest delay the link's distribution can draw (the
    receiver holds message m from step ``m + ceil(d / dt)``): the constant, the
    uniform's low end, the Pareto's scale (or its cap, if lower), the smallest
    empirical sample; 0 for a normal with a spread (truncated at 0, it can draw
    any delay down to 0).
    """
    d = link.model.delay
    if d.zero:
        return 0
    exact = True  # drawn exactly as given (a constant, the uniform's u = 0, a sample)
    if d.kind == "constant":
        low = d.value
    elif d.kind == "uniform":
        low = min(d.low, d.high)
    elif d.kind == "normal":
        low = d.mean if d.std == 0 else 0.0
    elif d.kind == "pareto":
        low, exact = min(d.scale, d.cap), d.cap <= d.scale
    elif d.kind == "empirical":
        low = min(d.samples)
    else:
        return 0
    if not exact:  # computed through exp and log: an ulp below it must not round to a step more
        low *= 1.0 - 1e-12
    return int(delay_steps(np.array([max(0.0, low)]), dt)[0])


def batch_cap(algorithm: int, dim: int) -> int:
    """The most states one batch of ``dim``-dimensional states may carry: within both of the wire's bounds.

    Counted on the largest bytes a batch can have (every number a float64, the
    largest sender and step), so no batch of a run is ever refused for its size.
    """
    x = [1.0] * dim
    state: object = [x, x, 1.0] if algorithm == 2 else x
    n = wire.BATCH_MAX_STEPS
    enc = wire.encode_filters if algorithm == 2 else wire.encode_positions
    while n > 1 and len(enc(2**62, 2**62, 1.0, [state] * n)) > wire.BATCH_MAX_BYTES:
        n -= 1
    return n


def batch_sizes(
    links: Iterable[Link], dt: float, periods: Mapping[int, int], cap: int = wire.BATCH_MAX_STEPS
) -> dict[int, int]:
    """Each agent's states per message in lockstep (see the module docstring): ``{id: B}``.

    Parameters
    ----------
    links : iterable of Link
        Every directed link of the run on the channel its algorithm reads (the
        receivers' :meth:`agents.model.spec.AgentSpec.links`).
    dt : float
    periods : mapping
        Every agent's control period in steps (every agent of the run: one without
        outgoing links gets 1).
    cap : int
        The most states a batch may carry (:func:`batch_cap`).
    """
    out = {i: 0 for i in periods}
    for lk in links:
        b = max(1, min(cap, min_delay_steps(lk, dt) // periods[lk.src]))
        out[lk.src] = b if out[lk.src] == 0 else min(out[lk.src], b)
    return {i: max(1, b) for i, b in out.items()}


def resend_depth(own: int, period: int, neighbours: Iterable[tuple[int, int]]) -> int:
    """How many of its last messages an agent republishes while it waits, so that what a neighbour lacks is among them.

    ``own`` and ``period``: the agent's states per message and control period;
    ``neighbours``: each neighbour's (states per message, period). Two when every
    neighbour batches as the agent does (and with no batching at all): a waiting
    neighbour j at step k lacks the batch holding this agent's step
    ``k - (own - 1) period`` or later, while this agent, stuck on j, is at most
    ``B_j period_j`` steps past k.
    """
    span = own * period
    return 1 + max(((b * per + span - 1) // span for b, per in neighbours), default=1)
