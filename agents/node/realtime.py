"""Realtime: a node driven by its own clock from a common epoch, using the latest neighbour data it holds.

Every agent steps on its own monotonic clock from a common epoch (the latest
"ready" time of all agents plus a margin, :func:`agree_epoch`): its step k is due
at ``k dt / (1 + clock_skew)`` and starts a normal draw of standard deviation
``jitter`` later or earlier (seeded by run seed, agent and step; never before the
previous step). A message is held back by its drawn delay in seconds after its
send time, and the latest usable one is held (zero-order hold). The agent records
per step how late it started (``lateness``, against its jittered target;
``start_error``, against the unjittered clock), the age of each neighbour value it
used, its update rate and the deadline misses (a step that ends after the next one
was due).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from agents.channel.normal import normal_array
from agents.channel.streams import link_keys, purpose_stream
from agents.node.endings import NeighbourTimeout, NodeError, Stopped, few_ids
from agents.node.executor import WAIT_SLICE, DrivenNode
from agents.transport.interface import Inbox
from agents.wire import messages as wire

_READY_FIRST_S, _READY_MAX_S = 0.05, 0.8  # first and longest interval between repeated readies
_CLOCK_CHANNEL = -1  # not a channel: the key of an agent's clock jitter draws (links use 0 and 1)


class ClockJitter:
    """Realtime start-time jitter of one agent's steps: a normal draw per (run seed, agent, step), seconds.

    Counter-based like the link draws (:func:`agents.channel.streams.uniforms` on a key
    of the seed and the agent), so a rerun jitters the same way; drawn in chunks.

    Parameters
    ----------
    seed, agent_id : int
    std : float
        Standard deviation, seconds (0: no jitter).
    chunk : int
        Steps drawn at once.
    """

    def __init__(self, seed: int, agent_id: int, std: float, chunk: int = 4096) -> None:
        self.std, self.chunk = float(std), int(chunk)
        self._key = link_keys(np.int64(seed), np.int64(_CLOCK_CHANNEL), np.int64(agent_id), np.int64(agent_id))
        self._k0 = 0
        self._vals: list[float] = []

    def __call__(self, k: int) -> float:
        """The jitter of step k, seconds."""
        if self.std == 0:
            return 0.0
        c = k - self._k0
        if not 0 <= c < len(self._vals):
            self._vals = self.draw(k, self.chunk).tolist()
            self._k0, c = k, 0
        return self._vals[c]

    def draw(self, k0: int, K: int) -> np.ndarray:
        """The jitter of steps ``k0 .. k0 + K - 1``, shape (K,): the channel's exact normal (the same on any CPU)."""
        ks = np.arange(k0, k0 + K, dtype=np.uint64)
        return self.std * normal_array(purpose_stream(self._key, 0), ks)


class StepClock:
    """Realtime: when an agent's step k is due on its own clock and when it is meant to start.

    The agent's clock runs ``1 + skew`` times as fast as real time, so step k is
    due ``k dt / (1 + skew)`` seconds after the common epoch; it is meant to start
    ``jitter(k)`` later (earlier if negative), but never before the previous step.

    Parameters
    ----------
    epoch : float
        Monotonic time of step 0.
    dt : float
    skew : float
    jitter : callable, optional
        Seconds of jitter of step k (:class:`ClockJitter`); none by default.
    """

    def __init__(
        self, epoch: float, dt: float, skew: float = 0.0, jitter: Callable[[int], float] | None = None
    ) -> None:
        self.epoch, self.tick = epoch, dt / (1.0 + skew)
        self._jitter = jitter
        self._last = -math.inf

    def due(self, k: int) -> float:
        """When step k is due (unjittered)."""
        return self.epoch + k * self.tick

    def target(self, k: int) -> float:
        """When step k is meant to start; call for k = 0, 1, 2, ... in order."""
        t = self.due(k) + (self._jitter(k) if self._jitter is not None else 0.0)
        self._last = t = max(t, self._last)
        return t


def agree_epoch(node: DrivenNode, start: float) -> None:
    """The start barrier's second half in realtime: exchange ready times, set the common epoch.

    Each agent says ``ready`` with its wall-clock time until every agent's ready
    time is known and the margin after the latest has passed; the epoch (the
    trajectory's ``epoch_wall``) is that latest time plus ``start_margin_s``.

    Parameters
    ----------
    node : DrivenNode
    start : float
        Monotonic time the barrier started: its timeout counts from there.
    """
    settings, ready_at, me = node.settings, node.ready_at, node.spec.id
    mine = time.time()
    ready_at[me] = mine
    detail = repr(mine)
    # Said again in case one went missing, at growing intervals: n agents saying it at a fixed short interval
    # until the last one is ready make n^2 deliveries each time, a backlog in the router that delays the run.
    next_pub, every = [0.0], [_READY_FIRST_S]

    def everyone_ready() -> bool:
        return len(ready_at) == len(settings.all_ids)

    def not_yet() -> Inbox | None:
        now = time.monotonic()
        if now >= next_pub[0]:
            node.publish_status(wire.READY, detail)
            next_pub[0] = now + every[0]
            every[0] = min(2.0 * every[0], _READY_MAX_S)
        if everyone_ready() and time.time() >= max(ready_at.values()) + settings.start_margin_s - 0.01:
            return None
        return node.status_inbox

    def no_ready() -> None:
        if everyone_ready():
            return  # the epoch is set: only its margin is left to wait
        if node.liveliness.router_check("start barrier"):
            return
        missing = sorted(set(settings.all_ids) - set(ready_at))
        raise NodeError(f"agent {me}: start barrier: no ready from agent(s) {few_ids(missing)}")

    node.executor.wait(not_yet, no_ready, settings.timeout_s, since=start, slice_s=0.01)
    node.trajectory.epoch_wall = max(ready_at.values()) + settings.start_margin_s
    node.receiver.set_clock(node.trajectory.epoch_wall, settings.max_clock_skew, settings.max_jitter_s)


class Realtime:
    """Runs a node's steps from its current one to ``n_steps`` on its own clock (:meth:`run`).

    Parameters
    ----------
    node : DrivenNode
        Its trajectory's ``epoch_wall`` is set (:func:`agree_epoch`, or a rejoin).
    """

    def __init__(self, node: DrivenNode) -> None:
        self._node = node
        # What the wait asks after every delivery, looked up once.
        self._receiver, self._stepper, self._inboxes = node.receiver, node.stepper, node.inboxes

    def run(self) -> None:
        """Take every step when due; raises what ends the run early (:mod:`agents.node.endings`)."""
        node = self._node
        settings, stepper, receiver, spec = node.settings, node.stepper, node.receiver, node.spec
        record, executor, liveliness = node.trajectory, node.executor, node.liveliness
        every, tel = settings.sample_every, settings.telemetry_every
        receiver.set_clock(record.epoch_wall, settings.max_clock_skew, settings.max_jitter_s)
        epoch = time.monotonic() + (record.epoch_wall - time.time())
        clock = StepClock(epoch, settings.dt, spec.clock_skew, ClockJitter(settings.seed, spec.id, spec.jitter))
        if stepper.k % tel == 0:
            node.telemetry()
        for k in range(stepper.k, settings.n_steps):
            due, target = clock.due(k), clock.target(k)
            self._sleep_until(target)
            started = time.monotonic()
            record.start_error.append(started - due)
            record.lateness.append(started - target)
            if k % every == 0:
                record.sample()
            upd = stepper.updates
            if upd:
                node.publish_step(k)
            executor.drain()
            executor.wait(self._pending, self._timeout, settings.timeout_s)
            now = time.time()
            quiet = receiver.silent(now, settings.timeout_s)
            if quiet is not None and not liveliness.router_check(f"realtime step {k}"):
                j, age, last = quiet
                raise NeighbourTimeout(
                    f"agent {spec.id}: realtime: neighbour {j} silent for {age:.3g} s "
                    f"(last step {last}), more than timeout {settings.timeout_s:g} s"
                )
            receiver.begin(k, now)
            if upd:
                node.step(receiver.values(k, now))
                record.updates_done += 1
            else:
                node.step(())
            if time.monotonic() > clock.due(k + 1):
                record.deadline_misses += 1
            # In the step's slack, after its message went out and its state was stepped: the telemetry of
            # step k + 1 (the state it starts from, as step k + 1 sent it before) and the part file.
            if (k + 1) % tel == 0 and k + 1 < settings.n_steps:
                node.telemetry()
            record.maybe_flush()

    def _sleep_until(self, target: float) -> None:
        """Sleep until the monotonic time ``target``, checking for a stop request."""
        should_stop = self._node.should_stop
        while True:
            if should_stop():
                raise Stopped
            wait = target - time.monotonic()
            if wait <= 0:
                return
            time.sleep(min(wait, WAIT_SLICE))

    def _pending(self) -> Inbox | None:
        """A neighbour that should have published by now and was never heard is waited for."""
        unheard = self._receiver.unheard(self._stepper.k)  # type: ignore[attr-defined]
        return self._inboxes[unheard[0]] if unheard else None

    def _timeout(self) -> None:
        node = self._node
        if node.liveliness.router_check(f"realtime step {node.stepper.k}"):
            return
        missing = node.receiver.unheard(node.stepper.k)  # type: ignore[attr-defined]
        raise NeighbourTimeout(
            f"agent {node.spec.id}: realtime: no message from neighbour(s) {few_ids(missing)} "
            f"within {node.settings.timeout_s:g} s"
        )
