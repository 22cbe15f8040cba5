"""The one wait of an agent: what reads its inboxes, as rclpy's executor is what reads a node's subscriptions.

Everything an agent waits for (the start barrier, a lockstep step's neighbour
data, a realtime neighbour's first message, the neighbours' farewells) goes
through :meth:`Executor.wait`, which reads the inboxes, hands neighbour data to
the agent's :class:`~agents.node.receiver.Receiver`, statuses to the node and tokens
to its :class:`~agents.node.liveliness.Liveliness`, and checks the stop flag and the
timeout in one place. The loops that drive a node through its steps
(:mod:`agents.node.lockstep`, :mod:`agents.node.realtime`) see the node as a
:class:`DrivenNode`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from agents.model.spec import AgentSpec
from agents.model.stepper import AgentStepper
from agents.node.endings import Stopped
from agents.node.liveliness import Liveliness
from agents.node.receiver import Receiver
from agents.node.settings import NodeSettings
from agents.node.trajectory import Trajectory
from agents.transport.interface import Delivery, Inbox

WAIT_SLICE = 0.05  # longest single wait, so a stop request is seen within it
_BUSY_CHECK = 64  # deliveries handled in a row before the stop flag and the clock are looked at


class Executor:
    """Reads one agent's inboxes: neighbour data, the run's statuses, the run's liveliness tokens.

    Parameters
    ----------
    receiver : Receiver
        Takes every neighbour delivery, at the agent's current step.
    stepper : AgentStepper
        Its step counter is the step a delivery is taken at.
    liveliness : Liveliness
        Takes every token delivery.
    should_stop : callable
        Polled at every idle slice; True raises :class:`~agents.node.endings.Stopped`.
    resend : callable
        Republishes the agent's last messages (lockstep, while it waits).
    resend_s : float
        Seconds of waiting between resends.
    """

    def __init__(
        self,
        receiver: Receiver,
        stepper: AgentStepper,
        liveliness: Liveliness,
        should_stop: Callable[[], bool],
        resend: Callable[[], None],
        resend_s: float,
    ) -> None:
        self._receiver, self._stepper, self._liveliness = receiver, stepper, liveliness
        self._should_stop, self._resend, self._resend_s = should_stop, resend, resend_s
        self._data: list[tuple[int, Inbox]] = []  # (neighbour, inbox), neighbours ascending
        self._owner: dict[int, int | None] = {}  # id(inbox) -> neighbour, None for the statuses
        self._statuses: Inbox | None = None
        self._on_status: Callable[[Delivery], None] = lambda d: None
        self._tokens: Inbox | None = None
        self._after_tokens: Callable[[], None] = lambda: None

    def add_data(self, j: int, box: Inbox) -> None:
        """Read neighbour ``j``'s data from ``box``; call in ascending neighbour order."""
        self._data.append((j, box))
        self._owner[id(box)] = j

    def add_statuses(self, box: Inbox, on_status: Callable[[Delivery], None]) -> None:
        """Read the run's statuses from ``box``, each delivery handed to ``on_status``."""
        self._statuses, self._on_status = box, on_status
        self._owner[id(box)] = None

    def add_tokens(self, box: Inbox, after: Callable[[], None] | None = None) -> None:
        """Read the run's liveliness tokens from ``box`` (polled, never blocked on); ``after`` each read of them."""
        self._tokens = box
        if after is not None:
            self._after_tokens = after

    def wait(
        self,
        pending: Callable[[], Inbox | None],
        on_timeout: Callable[[], None],
        timeout_s: float,
        *,
        since: float | None = None,
        resend: bool = False,
        slice_s: float = WAIT_SLICE,
    ) -> None:
        """Read the inboxes until ``pending()`` returns None; the one place the agent waits.

        Parameters
        ----------
        pending : callable
            The inbox to block on next (the one whose delivery is awaited), or None
            once there is nothing left to wait for.
        on_timeout : callable
            Called once ``timeout_s`` has passed (from ``since``, default now) at
            every idle slice; it raises to give up, or returns to go on waiting.
        resend : bool
            Lockstep: republish the last two messages every ``resend_s`` of waiting.
        slice_s : float
            Longest single blocking read: a stop request, a status or the timeout is
            seen within it.
        """
        box = pending()
        if box is None:
            return
        start = time.monotonic() if since is None else since
        give_up, resend_at = start + timeout_s, start + self._resend_s
        busy = 0
        owner, rx, stepper = self._owner, self._receiver, self._stepper
        while box is not None:
            d = box.recv(slice_s)
            if d is not None:
                j = owner[id(box)]  # _dispatch, written out: once per delivery
                if j is None:
                    self._on_status(d)
                else:
                    rx.take(j, d, stepper.k)
                busy += 1
                if busy < _BUSY_CHECK:  # a steady stream still lets the stop flag and the clock be seen
                    box = pending()
                    continue
            busy = 0
            self.drain()
            if self._should_stop():
                raise Stopped
            now = time.monotonic()
            if now >= give_up:
                on_timeout()
            if resend and now >= resend_at:
                self._resend()
                resend_at = now + self._resend_s
            box = pending()

    def _dispatch(self, box: Inbox, d: Delivery) -> None:
        j = self._owner[id(box)]
        if j is None:
            self._on_status(d)
        else:
            self._receiver.take(j, d, self._stepper.k)

    def drain(self) -> None:
        """Take everything queued now: every neighbour's data (so no FIFO fills), the statuses, then the tokens.

        Statuses before tokens: an agent says it ended before its token goes, so a
        token that goes with no end said is a lost agent.
        """
        take, k = self._receiver.take, self._stepper.k
        for j, box in self._data:
            while (d := box.poll()) is not None:
                take(j, d, k)
        statuses = self._statuses
        assert statuses is not None
        while (d := statuses.poll()) is not None:
            self._on_status(d)
        if self._tokens is not None:
            live = self._liveliness
            while (d := self._tokens.poll()) is not None:
                live.on_token(d)
            if live.going:
                live.judge_going(time.time())
            self._after_tokens()


class DrivenNode(Protocol):
    """What a time-mode loop needs of the node it drives; :class:`agents.node.process.Node` is one."""

    spec: AgentSpec
    settings: NodeSettings
    stepper: AgentStepper
    receiver: Receiver
    trajectory: Trajectory
    liveliness: Liveliness
    executor: Executor
    inboxes: dict[int, Inbox]  # neighbour -> its data inbox
    status_inbox: Inbox | None
    ready_at: dict[int, float]  # agent -> its wall-clock ready time (realtime start barrier)
    should_stop: Callable[[], bool]

    def publish_step(self, k: int) -> None:
        """Publish the message of step k."""

    def telemetry(self) -> None:
        """Publish telemetry of the state now."""

    def step(self, vals: Sequence[Any]) -> None:
        """Take one step on the neighbour values held (none when the agent does not update)."""

    def publish_status(self, state: str, detail: str = "") -> None:
        """Say a lifecycle state on the agent's status key."""
