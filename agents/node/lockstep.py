"""Lockstep: a node driven step by step, each step waiting for the neighbour data it holds.

The channel model runs in steps, on the same counter-based draws as the
in-process engine, so the run is deterministic and equal to the engine
(impairments included). Step k waits for every message it holds and for every
neighbour's latest publication at or before k, which keeps neighbours in step
whatever the link does; a neighbour silent for ``timeout_s`` stops the agent with
an error naming it. While it waits longer than ``resend_s`` an agent republishes
its last two messages, which only matters if the transport lost one.
"""

from __future__ import annotations

from agents.node.endings import NeighbourTimeout, Stopped, few_ids
from agents.node.executor import DrivenNode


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
