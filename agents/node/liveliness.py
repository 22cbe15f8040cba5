"""Who is still there: the run's liveliness tokens, lost agents, and whether this client has its router.

Agent loss: every agent follows the run's liveliness tokens. A token that goes
while the run steps, from an agent that had not announced its end, and stays
away :data:`LOSS_GRACE_S` (0.5 s; a client's own outage does not count) is a lost
agent (a SIGKILL, a crash, a pulled cable once the lease ends): with
``on_agent_loss = "continue"`` its neighbours drop its link from their sums (its
edges leave the run on both ends, the lost one computing nothing more) and stop
waiting for it; with ``"stop"`` every agent stops with an error naming it. The
agent's file lists the agents it saw lost (``lost``: id, step, when noticed, when
last heard from).

Router loss: a client's session reconnects to its router by itself
(:func:`agents.transport.session.zenoh_config`), and lockstep's resends bring through what
was lost meanwhile, so an outage shorter than ``timeout_s`` costs only time. An
agent that gives up waiting while it has no router names the router (``router
tcp/... unreachable since t = ... s``, :class:`~agents.node.endings.RouterLost`) rather
than the neighbours it cannot hear; one whose router came back less than
``timeout_s`` ago waits on. Its file holds the intervals it had no router
(``router_outages``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from agents.model.spec import AgentSpec
from agents.model.stepper import AgentStepper
from agents.node.endings import AgentLost, RouterLost
from agents.node.receiver import Receiver
from agents.node.settings import NodeSettings
from agents.node.trajectory import Trajectory
from agents.transport.interface import TOKEN_UP, Delivery, Transport
from agents.wire import messages as wire

# A token gone for less than this is a link that dropped and came back (a client reconnects within
# a fraction of a second), not a lost agent; counted from this client's own link coming back, if it went too.
LOSS_GRACE_S = 0.5


class Liveliness:
    """One agent's view of the others' tokens and of its own link to the router.

    Parameters
    ----------
    spec : AgentSpec
    settings : NodeSettings
    transport : Transport
        Its link to the router: down since when, and the outages so far.
    receiver : Receiver
        A lost neighbour's link is dropped from it, a rejoined one readmitted.
    stepper : AgentStepper
        Its step counter says when a loss was noticed.
    trajectory : Trajectory
        Losses and rejoins are recorded there (the agent's file lists them).
    statuses : dict
        The last :class:`~agents.wire.messages.Status` of every agent (the node's; read
        only): an agent that said it ended is not lost when its token goes.
    say : callable
    """

    def __init__(
        self,
        spec: AgentSpec,
        settings: NodeSettings,
        transport: Transport,
        receiver: Receiver,
        stepper: AgentStepper,
        trajectory: Trajectory,
        statuses: dict[int, wire.Status],
        say: Callable[[str], None],
    ) -> None:
        self._spec, self._settings, self._transport, self._receiver = spec, settings, transport, receiver
        self._stepper, self._trajectory, self._statuses, self._say = stepper, trajectory, statuses, say
        run = settings.run_id
        self._token_of = {wire.alive_key(run, j): j for j in settings.all_ids if j != spec.id}
        self.gone: set[int] = set()  # agents whose token went (for whatever reason) and has not come back
        self.going: dict[int, float] = {}  # tokens gone and not back, not judged yet: id -> when they went

    def on_token(self, d: Delivery) -> None:
        """A liveliness token came or went: an agent that goes mid-run without saying it ended is lost."""
        j = self._token_of.get(d.key)
        if j is None:
            return
        if d.payload == TOKEN_UP:
            self.gone.discard(j)
            if self.going.pop(j, None) is not None:
                return  # back within the grace: a link that dropped and came back, not a lost agent
            k, lost, rejoined = self._stepper.k, self._trajectory.lost, self._trajectory.rejoined
            if self._settings.time_mode == "realtime" and any(x[0] == j for x in lost):
                if not any(x[0] == j and x[1] >= k for x in rejoined):
                    rejoined.append((j, k, d.received))
                if j in self._spec.neighbours:
                    self._receiver.readmit(j, d.received)
                    self._say(
                        f"agent {self._spec.id}: neighbour {j}'s token is back at step {k} of this agent; "
                        "its data count again from its first message"
                    )
            return
        self.gone.add(j)
        self.going.setdefault(j, d.received)

    def judge_going(self, now: float) -> None:
        """Tokens gone for :data:`LOSS_GRACE_S` (counted from this client's own link coming back) are lost agents.

        A client's tokens all go with its own link to the router and come back with
        it (a router restart, a link cut by the network): that is no agent lost.
        """
        if self._settings.session_mode == "client" and self._transport.link_down_since() is not None:
            return
        back = max((b for _, b in self._transport.link_outages() if math.isfinite(b)), default=-math.inf)
        for j, went in list(self.going.items()):
            if now - max(went, back) >= LOSS_GRACE_S:
                del self.going[j]
                self._lose(j, now)

    def _lose(self, j: int, now: float) -> None:
        """Agent ``j``'s token went and stayed away: a lost agent, unless it said it ended."""
        settings, spec, lost, rejoined = self._settings, self._spec, self._trajectory.lost, self._trajectory.rejoined
        st = self._statuses.get(j)
        k = self._stepper.k
        stepping = math.isfinite(self._trajectory.wall_start) and k < settings.n_steps
        again = sum(x[0] == j for x in lost) > sum(x[0] == j for x in rejoined)  # already lost, not back
        if not stepping or (st is not None and st.state in wire.TERMINAL) or again:
            return
        lost.append((j, k, now, self._receiver.last_heard(j)))
        if settings.on_agent_loss == "stop":
            raise AgentLost(
                f"agent {spec.id}: agent {j} lost at step {k} (t = {k * settings.dt:g} s): its liveliness "
                "token went without a status; run.on_agent_loss = 'stop'"
            )
        if j in spec.neighbours:
            self._receiver.drop(j)
            self._say(f"agent {spec.id}: neighbour {j} lost at step {k}; going on without it")

    def router_check(self, where: str) -> bool:
        """Before naming silent agents: raise RouterLost if this client has no router; say whether to wait on.

        True (wait on) when the router came back less than ``timeout_s`` ago: what was
        published without it was lost, and the resends need the time to come through.
        """
        settings = self._settings
        if settings.session_mode != "client":
            return False
        since, now = self._transport.link_down_since(), time.time()
        if since is not None:
            ep = ", ".join(settings.connect) or "(default)"
            raise RouterLost(
                f"agent {self._spec.id}: {where}: router {ep} unreachable since t = "
                f"{since - self._trajectory.origin():.3f} s ({now - since:.3g} s ago); "
                f"gave up after waiting {settings.timeout_s:g} s"
            )
        back = [b for _, b in self._transport.link_outages() if math.isfinite(b)]
        return bool(back) and now - max(back) < settings.timeout_s
