"""The agent process: one agent's plant, reference and controller, and nothing else but the wire.

``main(spec, settings)`` opens a Zenoh session (``with zenoh.open(conf) as
session:``), wraps it in a :class:`agents.transport.ZenohTransport` and runs a
:class:`Node` on it; tests run the same :class:`Node` on an in-memory transport.

What goes on the wire (keys of :mod:`agents.messages`):

- ``hetdat/<run>/agent/<i>/pos``: :class:`~agents.messages.Position`, published
  at every update step (every ``period`` steps from ``offset``) under Algorithm 1
  only (what a neighbour's sensor sees);
- ``hetdat/<run>/agent/<i>/filter``: :class:`~agents.messages.FilterState`
  (p_i, q_i, beta_i), at every update step under Algorithm 2 only;
- ``hetdat/<run>/agent/<i>/telemetry``: :class:`~agents.messages.Telemetry` every
  ``telemetry_every`` steps, for the recorder. Its ``tracking_error`` is the
  agent's own view, the only one it has: ``|x_i - p_i|`` (distance to its filter,
  its estimate of the average) under Algorithm 2, ``|e_i|`` (disagreement with
  its neighbours) under Algorithm 1; the recorder computes the true tracking
  error from every agent's x and r;
- ``hetdat/<run>/agent/<i>/status``: :class:`~agents.messages.Status` ``ready``,
  ``done``, ``diverged``, ``stopped``, ``timeout`` (a silent or absent agent,
  named in the detail) or ``error``; an agent stops when another reports
  ``diverged``, ``stopped`` or ``error``, but not on ``timeout`` (see
  :class:`NeighbourTimeout`);
- the liveliness token ``hetdat/<run>/alive/<i>``, declared once the agent's
  subscriptions are.

An agent under Algorithm 1 subscribes to its neighbours' ``pos`` only and
publishes no filter; under Algorithm 2 it subscribes to their ``filter`` only.

Start barrier: no agent takes step 0 before the tokens of every agent of the run
are alive (a token is declared after its agent's subscriptions, so seeing it
means the agent hears what is published). An agent still missing after
``timeout_s`` is named in the error.

Neighbour data enters only through the agent's :class:`~agents.receiver.Receiver`,
which decodes and checks every delivery and knows, from the channel model of
each incoming link (:mod:`agents.channel`: delay, loss, duplication, reordering,
sensing noise, staleness, the sender's period), which message of each neighbour
the agent holds at each step; a link that is not active (nothing usable yet, or
too old) contributes a zero term. With ideal links this is every neighbour's
message of the current step.

Time modes:

- ``lockstep``: the channel model runs in steps, on the same counter-based draws
  as the in-process engine, so the run is deterministic and equal to the engine
  (impairments included). Step k waits for every message it holds and for every
  neighbour's latest publication at or before k, which keeps neighbours in step
  whatever the link does; a neighbour silent for ``timeout_s`` stops the agent
  with an error naming it. While it waits longer than ``resend_s`` an agent
  republishes its last two messages, which only matters if the transport lost one.
- ``realtime``: every agent steps on its own monotonic clock from a common epoch
  (the latest "ready" time of all agents plus a margin): its step k is due at
  ``k dt / (1 + clock_skew)`` and starts a normal draw of standard deviation
  ``jitter`` later or earlier (seeded by run seed, agent and step; never before
  the previous step). A message is held back by its drawn delay in seconds after
  its send time, and the latest usable one is held (zero-order hold). The agent
  records per step how late it started (``lateness``, against its jittered
  target; ``start_error``, against the unjittered clock), the age of each
  neighbour value it used, its update rate and the deadline misses (a step that
  ends after the next one was due).

A payload that fails to decode, has the wrong version or non-finite numbers is
dropped and counted as malformed; a foreign, far-future (stale) or duplicate
message is dropped and counted too. Neither is ever fatal. Latency is measured
per received message from the sender's publication to the moment this agent's
step loop takes it (see :class:`agents.transport.Delivery`).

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
(:func:`agents.transport.zenoh_config`), and lockstep's resends bring through what
was lost meanwhile, so an outage shorter than ``timeout_s`` costs only time. An
agent that gives up waiting while it has no router names the router (``router
tcp/... unreachable since t = ... s``, :class:`RouterLost`) rather than the
neighbours it cannot hear; one whose router came back less than ``timeout_s`` ago
waits on. Its file holds the intervals it had no router (``router_outages``).

Each agent keeps its own trajectory file, so a run's result never depends on the
recorder (:mod:`agents.agentfile`): every ``flush_s`` (1 s) of stepping it
flushes what it recorded since to a part file, and when it finishes, fails or is
stopped by SIGTERM/SIGINT it writes the whole ``agent-<id>.npz`` (atomically:
temporary file, then ``os.replace``). A SIGKILL loses what came after the last
flush; a failed write (a full disk) is one line naming the file, and the parts
already written stay readable.
"""

from __future__ import annotations

import gc
import math
import resource
import signal
import sys
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents import messages as wire
from agents.agent import AgentStepper
from agents.agentfile import (
    RUNNING,
    SERIES,
    agent_path,
    describe_write_error,
    load_agent_file,
    part_path,
    parts_of,
    write_part,
    write_whole,
)
from agents.channel import link_keys, uniforms
from agents.receiver import Counters, Receiver, link_ends, receiver_for
from agents.spec import TIME_MODES, AgentSpec
from agents.transport import (
    TOKEN_UP,
    Delivery,
    Inbox,
    Security,
    Transport,
    ZenohTransport,
    guard_close,
    zenoh_config,
)

SESSION_MODES = ("client", "peer")
ON_AGENT_LOSS = ("continue", "stop")
TERMINAL = ("done", "diverged", "stopped", "error", "timeout")
_WAIT_SLICE = 0.05  # longest single wait, so a stop request is seen within it
_READY_FIRST_S, _READY_MAX_S = 0.05, 0.8  # realtime barrier: first and longest interval between repeated readies
_BUSY_CHECK = 64  # deliveries handled in a row before the stop flag and the clock are looked at
# A token gone for less than this is a link that dropped and came back (a client reconnects within
# 0.1-0.5 s), not a lost agent; counted from this client's own link coming back, if it went too.
LOSS_GRACE_S = 0.5
_CLOCK_CHANNEL = -1  # not a channel: the key of an agent's clock jitter draws (links use 0 and 1)


class NodeError(RuntimeError):
    """A run that cannot go on (a silent or missing agent, another agent's failure); one line, naming who."""


class NeighbourTimeout(NodeError):
    """An agent stayed silent (or absent) for ``timeout_s``; announced as status ``timeout``.

    Other agents do not stop on a ``timeout`` status: a silent agent blocks its
    neighbours, which block theirs, so every blocked agent times out on its own
    and names its own silent neighbours; the agents next to the culprit name it.
    """


class AgentLost(NodeError):
    """Another agent's liveliness token went while the run stepped, and ``on_agent_loss`` is ``stop``."""


class RouterLost(NeighbourTimeout):
    """A client waited ``timeout_s`` while it had no router: the router is named, not the neighbours it cannot hear."""


@dataclass(frozen=True)
class NodeSettings:
    """Everything an agent process needs besides its own :class:`~agents.spec.AgentSpec`.

    Parameters
    ----------
    run_id : str
        Key prefix ``hetdat/<run_id>/...``.
    dt : float
        Step size, > 0.
    n_steps : int
        Steps to take.
    sample_every : int
        Steps between recorded samples (the final state is recorded too).
    all_ids : tuple of int
        Every agent of the run (the start barrier waits for them all).
    time_mode : {"lockstep", "realtime"}
    timeout_s : float
        Longest wait for the barrier, a neighbour's message or the end handshake.
    telemetry_every : int
        Steps between telemetry messages.
    out_dir : str or None
        Folder for ``agent-<id>.npz``; None writes no file.
    connect, listen : tuple of str
        Zenoh endpoints (``tcp/127.0.0.1:7447``).
    session_mode : {"client", "peer"}
    security : Security or None
        Credentials and certificates for the Zenoh session (None: a plain session).
    resend_s : float
        Lockstep: republish the last two messages after waiting this long.
    start_margin_s : float
        Realtime: the common epoch is the latest ready time plus this margin.
    seed : int
        The run's seed (``run.seed``): realtime clock jitter is drawn from it.
    flush_s : float
        Wall-clock seconds between flushes of the agent's recording to a part
        file (:mod:`agents.agentfile`): what a SIGKILL can lose.
    on_agent_loss : {"continue", "stop"}
        When another agent's liveliness token goes while the run steps and it
        had not said it ended: go on without it, or stop with an error naming it.
    rejoin : bool
        Realtime: come back into a run under way (see :meth:`Node._resume`)
        instead of passing the start barrier.
    """

    run_id: str
    dt: float
    n_steps: int
    sample_every: int
    all_ids: tuple[int, ...]
    time_mode: str = "lockstep"
    timeout_s: float = 10.0
    telemetry_every: int = 100
    out_dir: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    session_mode: str = "client"
    security: Security | None = None
    resend_s: float = 0.25
    start_margin_s: float = 0.25
    seed: int = 0
    flush_s: float = 1.0
    on_agent_loss: str = "continue"
    rejoin: bool = False

    def __post_init__(self) -> None:
        """Reject settings no run can use."""
        if self.time_mode not in TIME_MODES:
            raise ValueError(f"time_mode must be one of {TIME_MODES}, got {self.time_mode!r}")
        if self.session_mode not in SESSION_MODES:
            raise ValueError(f"session_mode must be one of {SESSION_MODES}, got {self.session_mode!r}")
        if not self.dt > 0 or self.n_steps < 0 or self.sample_every < 1 or self.telemetry_every < 1:
            raise ValueError("dt must be > 0, n_steps >= 0, sample_every >= 1 and telemetry_every >= 1")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s!r}")
        if not self.flush_s > 0:
            raise ValueError(f"flush_s must be > 0, got {self.flush_s!r}")
        if self.rejoin and (self.time_mode != "realtime" or self.out_dir is None):
            raise ValueError("rejoin needs a realtime run and the folder of the agent's earlier file (out_dir)")
        if self.on_agent_loss not in ON_AGENT_LOSS:
            raise ValueError(f"on_agent_loss must be one of {ON_AGENT_LOSS}, got {self.on_agent_loss!r}")
        if not self.run_id or any(c in self.run_id for c in "/*$?#"):
            raise ValueError(f"run_id must be a non-empty key chunk without / * $ ? #, got {self.run_id!r}")

    def agent_file(self, agent_id: int) -> Path | None:
        """Path of agent ``agent_id``'s trajectory file, or None."""
        return None if self.out_dir is None else Path(self.out_dir) / f"agent-{agent_id}.npz"


@dataclass(frozen=True)
class Outcome:
    """How an agent's run ended.

    Attributes
    ----------
    status : {"done", "diverged", "stopped", "error"}
    steps_done : int
    detail : str
        The error or the reason for stopping.
    path : Path or None
        The trajectory file written.
    """

    status: str
    steps_done: int
    detail: str = ""
    path: Path | None = None

    @property
    def exit_code(self) -> int:
        """0 for a finished (or diverged) run, 130 when stopped, 1 on error."""
        return {"done": 0, "diverged": 0, "stopped": 130}.get(self.status, 1)


class _Stopped(Exception):
    pass


class _GiveUp(Exception):
    """The farewell waited long enough."""


def _give_up() -> None:
    raise _GiveUp


class _Diverged(Exception):
    def __init__(self, who: int, step: int) -> None:
        super().__init__(f"agent {who} diverged at step {step}")
        self.who, self.step = who, step


class ClockJitter:
    """Realtime start-time jitter of one agent's steps: a normal draw per (run seed, agent, step), seconds.

    Counter-based like the link draws (:func:`agents.channel.uniforms` on a key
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
        """The jitter of steps ``k0 .. k0 + K - 1``, shape (K,): Box-Muller on two uniform streams."""
        ks = np.arange(k0, k0 + K, dtype=np.int64)
        u1, u2 = uniforms(self._key, 0, ks), uniforms(self._key, 1, ks)
        return self.std * (np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2))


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


def _say_on_stderr(line: str) -> None:
    print(f"hetdat {line}", file=sys.stderr, flush=True)


class Node:
    """One agent's event loop on a :class:`~agents.transport.Transport`.

    Everything the agent waits for (the start barrier, a lockstep step's
    neighbour data, a realtime neighbour's first message, the neighbours'
    farewells) goes through one wait, :meth:`_wait`, which reads the inboxes,
    handles statuses and checks the stop flag and the timeout in one place;
    neighbour data enters only through the agent's :class:`~agents.receiver.Receiver`.

    Parameters
    ----------
    spec : AgentSpec
    settings : NodeSettings
    transport : Transport
    should_stop : callable, optional
        Polled every step and while waiting; True ends the run as ``stopped``.
    say : callable, optional
        Where the node's few lifecycle lines go (the agent process: stderr).
    """

    def __init__(
        self,
        spec: AgentSpec,
        settings: NodeSettings,
        transport: Transport,
        should_stop: Callable[[], bool] | None = None,
        say: Callable[[str], None] | None = None,
    ) -> None:
        if spec.id not in settings.all_ids:
            raise ValueError(f"agent {spec.id} is not among the run's agents {list(settings.all_ids)}")
        self.spec = spec
        self.s = settings
        self.tr = transport
        self._should_stop = should_stop or (lambda: False)
        self._say = say or (lambda line: None)
        self.stepper = AgentStepper(spec, settings.dt)
        self.alg = spec.algorithm
        self.channel = "pos" if self.alg == 1 else "filter"
        run = settings.run_id
        self.own_key = wire.key(run, spec.id, self.channel)
        self.nbr_of_key = {wire.key(run, j, self.channel): j for j in spec.neighbours}
        self.status_key = wire.key(run, spec.id, "status")
        self.tel_key = wire.key(run, spec.id, "telemetry")
        self.inboxes: dict[int, Inbox] = {}
        self.status_inbox: Inbox | None = None
        self.token_inbox: Inbox | None = None
        self._token_of = {wire.alive_key(run, j): j for j in settings.all_ids if j != spec.id}
        self.gone: set[int] = set()  # agents whose token went (for whatever reason) and has not come back
        # Agents lost while this one stepped: (id, step, wall time noticed, wall time last heard from).
        self.lost: list[tuple[int, int, float, float]] = []
        self.rejoined: list[tuple[int, int, float]] = []  # lost agents back (realtime): id, step, wall time
        self._going: dict[int, float] = {}  # tokens gone and not back, not judged yet: id -> when they went
        self._data: list[tuple[int, Inbox]] = []  # (neighbour, inbox), neighbours ascending
        self._owner: dict[int, int | None] = {}  # id(inbox) -> neighbour, None for the statuses
        self.statuses: dict[int, wire.Status] = {}
        self.ready_at: dict[int, float] = {}
        self.counters = Counters()
        self.rx: Receiver = receiver_for(spec, settings.dt, settings.n_steps, settings.time_mode, self.counters)
        self._last_sent: list[bytes] = []
        # recorded samples
        self.t_s: list[float] = []
        self.x_s: list[np.ndarray] = []
        self.v_s: list[np.ndarray] = []
        self.th_s: list[np.ndarray] = []
        self.p_s: list[np.ndarray] = []
        self.q_s: list[np.ndarray] = []
        self.lateness = array("d")
        self.start_error = array("d")
        self.deadline_misses = 0
        self.updates_done = 0
        self.diverged_at = math.nan
        self.wall_start = math.nan
        self.wall_time_s = 0.0
        self.cpu_time_s = 0.0
        self.created = time.time()
        self.epoch_wall = math.nan
        self.write_error: str | None = None  # the last failed write of the agent's file, one line
        self._flushed: dict[str, int] = {}  # series rows already in part files
        self._n_parts = 0
        self._flush_at = math.inf  # set when stepping starts (:meth:`_first_flush_s`)

    def _first_flush_s(self) -> float:
        """Seconds from the start of stepping to the first flush: between half and all of ``flush_s``, by agent.

        The agents of a run start stepping together; with one phase for all, every
        one of them would write its part file in the same step each second, a
        burst that makes a realtime step late on a machine with fewer cores than
        agents. Spread over the second half of the period, no flush is further
        apart than ``flush_s``.
        """
        ids = self.s.all_ids
        return self.s.flush_s * (0.5 + 0.5 * ids.index(self.spec.id) / len(ids))

    @property
    def ages(self) -> array:
        """Realtime: the age (seconds) of every neighbour value a step used."""
        return self.rx.ages

    # ------------------------------------------------------------------ entry
    def run(self) -> Outcome:
        """Subscribe, pass the barrier, step, say goodbye; always write the agent's file."""
        status, detail = "error", ""
        try:
            self._subscribe()
            # What start-up made (modules, the session) is never scanned again: a full collection in the step
            # loop would otherwise go through all of it, a pause of milliseconds. Collected before the barrier,
            # not after it: after it every agent of the run collects at the same instant, tens of milliseconds
            # each, and on a machine with fewer cores than agents the first steps of a realtime run start late.
            gc.collect()
            gc.freeze()
            if self.s.rejoin:
                self._resume()
            else:
                self._barrier()
                self._say(f"agent {self.spec.id}: all {len(self.s.all_ids)} agents up; stepping ({self.s.time_mode})")
            gc.freeze()  # what the barrier made; a freeze alone takes microseconds
            self.wall_start = time.time()
            self._flush_at = time.monotonic() + self._first_flush_s()
            t0, cpu0 = time.perf_counter(), _cpu_time()
            try:
                if self.s.time_mode == "lockstep":
                    self._lockstep()
                else:
                    self._realtime()
                self._sample()
                status = "done"
            finally:
                self.wall_time_s = time.perf_counter() - t0
                self.cpu_time_s = _cpu_time() - cpu0
                self.rx.finish()
            self._publish_status("done")
            self._farewell()
        except _Stopped as exc:
            status, detail = "stopped", str(exc) or "stop requested"
            self._publish_status("stopped", detail)
        except _Diverged as exc:
            status, detail = "diverged", str(exc)
            if exc.who == self.spec.id:
                self._publish_status("diverged", detail)
        except NodeError as exc:
            status, detail = "error", str(exc)
            self._publish_status("timeout" if isinstance(exc, NeighbourTimeout) else "error", detail)
        except Exception as exc:  # noqa: BLE001 - recorded, announced, then re-raised
            status, detail = "error", f"{type(exc).__name__}: {exc}"
            self._publish_status("error", detail)
            self._write(status, detail)
            raise
        path = self._write(status, detail)
        if self.write_error is not None and path is None:
            after = f" (after: {detail})" if detail else ""
            status, detail = "error", f"agent {self.spec.id}: {self.write_error}{after}"
        return Outcome(status, self.stepper.k, detail, path)

    # ------------------------------------------------------------------ the one wait
    def _wait(
        self,
        pending: Callable[[], Inbox | None],
        on_timeout: Callable[[], None],
        timeout_s: float,
        *,
        since: float | None = None,
        resend: bool = False,
        slice_s: float = _WAIT_SLICE,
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
        give_up, resend_at = start + timeout_s, start + self.s.resend_s
        busy = 0
        while box is not None:
            d = box.recv(slice_s)
            if d is not None:
                self._dispatch(box, d)
                busy += 1
                if busy < _BUSY_CHECK:  # a steady stream still lets the stop flag and the clock be seen
                    box = pending()
                    continue
            busy = 0
            self._drain()
            if self._should_stop():
                raise _Stopped
            now = time.monotonic()
            if now >= give_up:
                on_timeout()
            if resend and now >= resend_at:
                self._resend()
                resend_at = now + self.s.resend_s
            box = pending()

    def _dispatch(self, box: Inbox, d: Delivery) -> None:
        j = self._owner[id(box)]
        if j is None:
            self._handle(d)
        else:
            self.rx.take(j, d, self.stepper.k)

    def _drain(self) -> None:
        """Take everything queued now: every neighbour's data (so no FIFO fills), the statuses, then the tokens.

        Statuses before tokens: an agent says it ended before its token goes, so a
        token that goes with no end said is a lost agent.
        """
        take, k = self.rx.take, self.stepper.k
        for j, box in self._data:
            while (d := box.poll()) is not None:
                take(j, d, k)
        self._poll_statuses()
        if self.token_inbox is not None:
            while (d := self.token_inbox.poll()) is not None:
                self._on_token(d)
            if self._going:
                self._judge_going(time.time())

    def _on_token(self, d: Delivery) -> None:
        """A liveliness token came or went: an agent that goes mid-run without saying it ended is lost."""
        j = self._token_of.get(d.key)
        if j is None:
            return
        if d.payload == TOKEN_UP:
            self.gone.discard(j)
            if self._going.pop(j, None) is not None:
                return  # back within the grace: a link that dropped and came back, not a lost agent
            if self.s.time_mode == "realtime" and any(x[0] == j for x in self.lost):
                if not any(x[0] == j and x[1] >= self.stepper.k for x in self.rejoined):
                    self.rejoined.append((j, self.stepper.k, d.received))
                if j in self.spec.neighbours:
                    self.rx.readmit(j, d.received)
                    self._say(f"agent {self.spec.id}: neighbour {j} is back at step {self.stepper.k}")
            return
        self.gone.add(j)
        self._going.setdefault(j, d.received)

    def _judge_going(self, now: float) -> None:
        """Tokens gone for :data:`LOSS_GRACE_S` (counted from this client's own link coming back) are lost agents.

        A client's tokens all go with its own link to the router and come back with
        it (a router restart, a link cut by the network): that is no agent lost.
        """
        if self.s.session_mode == "client" and self.tr.link_down_since() is not None:
            return
        back = max((b for _, b in self.tr.link_outages() if math.isfinite(b)), default=-math.inf)
        for j, went in list(self._going.items()):
            if now - max(went, back) >= LOSS_GRACE_S:
                del self._going[j]
                self._lose(j, now)

    def _lose(self, j: int, now: float) -> None:
        """Agent ``j``'s token went and stayed away: a lost agent, unless it said it ended."""
        st = self.statuses.get(j)
        stepping = math.isfinite(self.wall_start) and self.stepper.k < self.s.n_steps
        again = sum(x[0] == j for x in self.lost) > sum(x[0] == j for x in self.rejoined)  # already lost, not back
        if not stepping or (st is not None and st.state in TERMINAL) or again:
            return
        k = self.stepper.k
        self.lost.append((j, k, now, self.rx.last_heard(j)))
        if self.s.on_agent_loss == "stop":
            raise AgentLost(
                f"agent {self.spec.id}: agent {j} lost at step {k} (t = {k * self.s.dt:g} s): its liveliness "
                "token went without a status; run.on_agent_loss = 'stop'"
            )
        if j in self.spec.neighbours:
            self.rx.drop(j)
            self._say(f"agent {self.spec.id}: neighbour {j} lost at step {k}; going on without it")

    # ------------------------------------------------------------------ setup
    def _subscribe(self) -> None:
        for key, j in self.nbr_of_key.items():
            box = self.tr.subscribe(key)
            self.inboxes[j] = box
            self._owner[id(box)] = j
        self._data = [(j, self.inboxes[j]) for j in self.spec.neighbours]
        self.status_inbox = self.tr.subscribe(wire.key(self.s.run_id, "*", "status"))
        self._owner[id(self.status_inbox)] = None
        # Declared before the barrier: declared at the first publication, each cost a step of the run tens of
        # milliseconds of a realtime run's first steps (step 0, and the first telemetry) with 32 agents on 2 cores.
        for key in (self.own_key, self.tel_key, self.status_key):
            self.tr.declare_publisher(key)
        self.token_inbox = self.tr.watch_tokens(wire.alive_key(self.s.run_id, "*"))
        self.tr.declare_token(wire.alive_key(self.s.run_id, self.spec.id))

    def _barrier(self) -> None:
        """Wait for every agent's token; in realtime also agree a common epoch from their ready times."""
        run, s = self.s.run_id, self.s
        expected = {wire.alive_key(run, j): j for j in s.all_ids}
        start = time.monotonic()
        seen: set[int] = set()
        up: set[int] = set()

        def tokens() -> Inbox | None:
            alive = self.tr.alive(wire.alive_key(run, "*"))
            up.clear()
            up.update(j for k, j in expected.items() if k in alive)
            seen.update(up)
            return None if len(up) == len(expected) else self.status_inbox

        def no_tokens() -> None:
            if self._router_check("start barrier"):
                return
            never, gone = sorted(set(s.all_ids) - seen), sorted(seen - up)
            left = f"; agent(s) {gone} came up and left" if gone else ""
            raise NeighbourTimeout(
                f"agent {self.spec.id}: start barrier: agent(s) {never} did not come up within "
                f"{s.timeout_s:g} s (run {run!r}){left}"
            )

        self._wait(tokens, no_tokens, s.timeout_s, since=start, slice_s=0.02)
        if s.time_mode != "realtime":
            return
        mine = time.time()
        self.ready_at[self.spec.id] = mine
        detail = repr(mine)
        # Said again in case one went missing, at growing intervals: said every 50 ms by every agent until the
        # last one is ready, n agents' readies make n^2 deliveries 20 times a second, a backlog in the router
        # that held up a realtime run's first messages by up to 0.2 s (32 agents on 2 cores).
        next_pub, every = [0.0], [_READY_FIRST_S]

        def everyone_ready() -> bool:
            return len(self.ready_at) == len(s.all_ids)

        def not_yet() -> Inbox | None:
            now = time.monotonic()
            if now >= next_pub[0]:
                self._publish_status("ready", detail)
                next_pub[0] = now + every[0]
                every[0] = min(2.0 * every[0], _READY_MAX_S)
            if everyone_ready() and time.time() >= max(self.ready_at.values()) + s.start_margin_s - 0.01:
                return None
            return self.status_inbox

        def no_ready() -> None:
            if everyone_ready():
                return  # the epoch is set: only its margin is left to wait
            if self._router_check("start barrier"):
                return
            missing = sorted(set(s.all_ids) - set(self.ready_at))
            raise NodeError(f"agent {self.spec.id}: start barrier: no ready from agent(s) {missing}")

        self._wait(not_yet, no_ready, s.timeout_s, since=start, slice_s=0.01)
        self.epoch_wall = max(self.ready_at.values()) + s.start_margin_s

    def _resume(self) -> None:
        """Rejoin a realtime run under way: the epoch and last state from this agent's earlier file.

        The agent takes up its last flushed sample's state at the first step due
        after a short margin on the run's clock (the plant is where it was when
        last recorded: the time between is lost), keeps its earlier samples (its
        file then holds both lives, with the gap between) and starts publishing
        at once; its neighbours take it back when its token reappears.
        """
        assert self.s.out_dir is not None
        f = load_agent_file(self.s.out_dir, self.spec.id)
        where = f"agent {self.spec.id}: --rejoin"
        if f is None or not len(f.get("t", ())):
            raise NodeError(f"{where}: no earlier file or sample of this agent in {self.s.out_dir}")
        epoch = float(f.get("epoch_wall", math.nan))
        if not math.isfinite(epoch):
            raise NodeError(f"{where}: its earlier file has no realtime epoch (was that run realtime?)")
        x, v, th = f["x"][-1], f["v"][-1], f["theta_hat"][-1]
        p, q = (f["p"][-1], f["q"][-1]) if self.alg == 2 and "p" in f else (None, None)
        if not all(np.isfinite(a).all() for a in (x, v, th) if a is not None):
            raise NodeError(f"{where}: its last sample is not finite (it diverged); nothing to resume from")
        tick = self.s.dt / (1.0 + self.spec.clock_skew)
        k = max(int(f["steps_done"]), math.ceil((time.time() + self.s.start_margin_s - epoch) / tick))
        if k >= self.s.n_steps:
            raise NodeError(f"{where}: the run's clock is past its end (step {k} of {self.s.n_steps})")
        self.epoch_wall = epoch
        self.stepper.restore(k, x, v, th, p, q)
        samples = ("t", "x", "v", "theta_hat", "p", "q") if self.alg == 2 and "p" in f else ("t", "x", "v", "theta_hat")
        self.t_s.extend(float(t) for t in f["t"])
        for lst, key in zip((self.x_s, self.v_s, self.th_s, self.p_s, self.q_s), samples[1:], strict=False):
            lst.extend(np.asarray(f[key], dtype=float))
        self._flushed = {key: len(f[key]) for key in samples}  # the earlier life's samples are on disk already
        whole = agent_path(self.s.out_dir, self.spec.id)
        if whole.exists():  # it ended with a whole file: keep that as a part, or it would hide the new parts
            write_part(part_path(self.s.out_dir, self.spec.id, 0), {**f, "status": np.str_(RUNNING)})
            whole.unlink()
        self._n_parts = max((n for n, _ in parts_of(self.s.out_dir, self.spec.id)), default=-1) + 1
        self._say(f"agent {self.spec.id}: rejoining at step {k} from its sample at t = {float(f['t'][-1]):g} s")

    # ------------------------------------------------------------------ loops
    def _lockstep(self) -> None:
        s, st, rx = self.s, self.stepper, self.rx
        every, tel = s.sample_every, s.telemetry_every
        for k in range(s.n_steps):
            if self._should_stop():
                raise _Stopped
            if k % every == 0:
                self._sample()
            self._maybe_flush()
            upd = st.updates
            if upd:
                self._publish_step(k)
            if k % tel == 0:
                self._telemetry()
            rx.begin(k)
            self._drain()
            if rx.waiting_for(k) is not None:
                self._wait(self._lockstep_pending, self._lockstep_timeout, s.timeout_s, resend=True)
            if upd:
                self._step(rx.values(k))
                self.updates_done += 1
            else:
                self._step(())

    def _lockstep_pending(self) -> Inbox | None:
        j = self.rx.waiting_for(self.stepper.k)
        return None if j is None else self.inboxes[j]

    def _lockstep_timeout(self) -> None:
        k = self.stepper.k
        self._drain()  # what the others sent meanwhile
        missing = self.rx.missing(k)
        if missing and not self._router_check(f"lockstep step {k}"):
            raise NeighbourTimeout(
                f"agent {self.spec.id}: lockstep timeout: no message from neighbour(s) {missing} "
                f"for step {k} (t = {k * self.s.dt:g} s) within {self.s.timeout_s:g} s"
            )

    def _realtime(self) -> None:
        s, st, rx, spec = self.s, self.stepper, self.rx, self.spec
        every, tel = s.sample_every, s.telemetry_every
        epoch = time.monotonic() + (self.epoch_wall - time.time())
        clock = StepClock(epoch, s.dt, spec.clock_skew, ClockJitter(s.seed, spec.id, spec.jitter))
        if st.k % tel == 0:
            self._telemetry()
        for k in range(st.k, s.n_steps):
            due, target = clock.due(k), clock.target(k)
            self._sleep_until(target)
            started = time.monotonic()
            self.start_error.append(started - due)
            self.lateness.append(started - target)
            if k % every == 0:
                self._sample()
            upd = st.updates
            if upd:
                self._publish_step(k)
            self._drain()
            self._wait(self._realtime_pending, self._realtime_timeout, s.timeout_s)
            now = time.time()
            quiet = rx.silent(now, s.timeout_s)
            if quiet is not None and not self._router_check(f"realtime step {k}"):
                j, age, last = quiet
                raise NeighbourTimeout(
                    f"agent {spec.id}: realtime: neighbour {j} silent for {age:.3g} s "
                    f"(last step {last}), more than timeout {s.timeout_s:g} s"
                )
            rx.begin(k, now)
            if upd:
                self._step(rx.values(k, now))
                self.updates_done += 1
            else:
                self._step(())
            if time.monotonic() > clock.due(k + 1):
                self.deadline_misses += 1
            # In the step's slack, after its message went out and its state was stepped: the telemetry of
            # step k + 1 (the state it starts from, as step k + 1 sent it before) and the part file.
            if (k + 1) % tel == 0 and k + 1 < s.n_steps:
                self._telemetry()
            self._maybe_flush()

    def _sleep_until(self, target: float) -> None:
        """Realtime: sleep until the monotonic time ``target``, checking for a stop request."""
        while True:
            if self._should_stop():
                raise _Stopped
            wait = target - time.monotonic()
            if wait <= 0:
                return
            time.sleep(min(wait, _WAIT_SLICE))

    def _realtime_pending(self) -> Inbox | None:
        """Realtime: a neighbour that should have published by now and was never heard is waited for."""
        unheard = self.rx.unheard(self.stepper.k)  # type: ignore[attr-defined]
        return self.inboxes[unheard[0]] if unheard else None

    def _realtime_timeout(self) -> None:
        if self._router_check(f"realtime step {self.stepper.k}"):
            return
        missing = self.rx.unheard(self.stepper.k)  # type: ignore[attr-defined]
        raise NeighbourTimeout(
            f"agent {self.spec.id}: realtime: no message from neighbour(s) {missing} within {self.s.timeout_s:g} s"
        )

    # ------------------------------------------------------------------ the router
    def _origin(self) -> float:
        """Wall-clock origin of the agent's times: when it started stepping (before that, when it was made)."""
        return self.wall_start if math.isfinite(self.wall_start) else self.created

    def _router_check(self, where: str) -> bool:
        """Before naming silent agents: raise RouterLost if this client has no router; say whether to wait on.

        True (wait on) when the router came back less than ``timeout_s`` ago: what was
        published without it was lost, and the resends need the time to come through.
        """
        if self.s.session_mode != "client":
            return False
        since, now = self.tr.link_down_since(), time.time()
        if since is not None:
            ep = ", ".join(self.s.connect) or "(default)"
            raise RouterLost(
                f"agent {self.spec.id}: {where}: router {ep} unreachable since t = {since - self._origin():.3f} s "
                f"({now - since:.3g} s ago); gave up after waiting {self.s.timeout_s:g} s"
            )
        back = [b for _, b in self.tr.link_outages() if math.isfinite(b)]
        return bool(back) and now - max(back) < self.s.timeout_s

    # ------------------------------------------------------------------ one step
    def _step(self, vals: Sequence[Any]) -> None:
        if self.alg == 1:
            self.stepper.step_alg1(vals)
        else:
            self.stepper.step_alg2(vals)  # a FilterRecord has the p, q, beta a NeighbourFilter has

    def _publish_step(self, k: int) -> None:
        """Publish the message of step k: Algorithm 1's position or Algorithm 2's filter and gain."""
        st, fin = self.stepper, math.isfinite
        t = k * self.s.dt
        # A sum is finite if every term is (one test per message); the exact test only when it is not.
        if self.alg == 1:
            x = st.x
            if not fin(sum(x)) and not all(map(fin, x)):
                self._diverged_between_samples(k)
            payload = wire.encode_position(self.spec.id, k, t, x)
        else:
            p, q, b = st.p, st.q, st.filter_gain(k)
            if not fin(sum(p) + sum(q) + b) and not all(map(fin, (*p, *q, b))):  # type: ignore[arg-type]
                self._diverged_between_samples(k)
            payload = wire.encode_filter(self.spec.id, k, t, p, q, b)
        self.tr.publish(self.own_key, payload)
        c = self.counters
        c.sent += 1
        c.bytes_sent += len(payload)
        last = self._last_sent
        last.append(payload)
        if len(last) > 2:
            del last[0]

    def _resend(self) -> None:
        """Republish the last two messages published: what a neighbour left waiting most likely lacks."""
        for payload in self._last_sent:
            self.tr.publish(self.own_key, payload, resend=True)
            self.counters.resent += 1

    def _telemetry(self) -> None:
        st, c = self.stepper, self.counters
        r, _, _ = st.reference()
        err = math.dist(st.x, st.p) if st.p is not None else math.hypot(*st.last_e)
        finite = all(math.isfinite(c) for c in (*st.x, *st.v, *st.theta_hat))
        if not finite:
            return  # a diverging agent's telemetry would only be dropped as non-finite
        msg = wire.Telemetry(
            self.spec.id,
            st.k,
            st.t,
            self.spec.kind,
            tuple(st.x),
            tuple(st.v),
            tuple(r),
            tuple(st.theta_hat),
            err if math.isfinite(err) else 0.0,
            c.sent,
            c.received,
            c.dropped,
        )
        payload = wire.encode(msg)
        self.tr.publish(self.tel_key, payload)
        c.sent += 1
        c.bytes_sent += len(payload)

    def _publish_status(self, state: str, detail: str = "") -> None:
        try:
            payload = wire.encode(wire.Status(self.spec.id, self.stepper.k, self.stepper.t, state, detail))
            self.tr.publish(self.status_key, payload)
        except Exception:  # noqa: BLE001 - best effort on the way out; the file says what happened
            pass

    def _sample(self) -> None:
        st = self.stepper
        if st.diverged():
            self.diverged_at = st.t
            nan = np.full(st.dim, np.nan)
            self._record(st.t, nan, nan, np.full(len(st.theta_hat), np.nan), nan, nan)
            raise _Diverged(self.spec.id, st.k)
        p = st.p if st.p is not None else None
        self._record(st.t, st.x, st.v, st.theta_hat, p, st.q)

    def _diverged_between_samples(self, k: int) -> None:
        """The state went non-finite since the last sample: its message would be dropped, and the neighbours hang.

        The engine finds it at the next sample (a non-finite state stays so), so that
        sample is the divergence time recorded; the agent stops now, at step k.
        """
        st, every, n = self.stepper, self.s.sample_every, self.s.n_steps
        t = min((k // every + 1) * every, n) * self.s.dt
        self.diverged_at = t
        nan = np.full(st.dim, np.nan)
        self._record(t, nan, nan, np.full(len(st.theta_hat), np.nan), nan, nan)
        raise _Diverged(self.spec.id, k)

    def _record(self, t: float, x: Any, v: Any, th: Any, p: Any, q: Any) -> None:
        self.t_s.append(t)
        self.x_s.append(np.array(x, dtype=float))
        self.v_s.append(np.array(v, dtype=float))
        self.th_s.append(np.array(th, dtype=float))
        if self.alg == 2:
            self.p_s.append(np.array(p, dtype=float))
            self.q_s.append(np.array(q, dtype=float))

    # ------------------------------------------------------------------ receiving
    def _poll_statuses(self) -> None:
        """Handle every status message queued now."""
        assert self.status_inbox is not None
        while (d := self.status_inbox.poll()) is not None:
            self._handle(d)

    def _handle(self, d: Delivery) -> None:
        """Decode one delivery of the status subscription; act on a status, count and drop everything else."""
        c = self.counters
        msg = wire.decode(d.payload)
        if isinstance(msg, wire.Rejected):
            c.malformed += 1
            return
        if isinstance(msg, wire.Status):
            if not d.key.endswith("/status") or d.key != wire.key(self.s.run_id, msg.sender, "status"):
                c.foreign += 1
                return
            self._on_status(msg)
            return
        c.foreign += 1

    def _on_status(self, msg: wire.Status) -> None:
        who = msg.sender
        if who not in self.s.all_ids:
            self.counters.foreign += 1
            return
        if msg.state == "ready":
            try:
                when = float(msg.detail)
            except ValueError:
                when = math.nan
            # A ready time that is not finite or not near our clock would put the common
            # realtime epoch out of reach, so every agent would wait for it forever.
            if not math.isfinite(when) or abs(when - time.time()) > self.s.timeout_s:
                self.counters.malformed += 1
                return
            self.ready_at.setdefault(who, when)
            # A late "ready" (a resend) never hides an end already said: the farewell waits for ends.
            if who not in self.statuses or self.statuses[who].state not in TERMINAL:
                self.statuses[who] = msg
            return
        self.statuses[who] = msg
        if who == self.spec.id:
            return
        if msg.state == "diverged":
            raise _Diverged(who, msg.step)
        if msg.state == "stopped" and self.stepper.k < self.s.n_steps:
            raise _Stopped(f"agent {who} stopped at step {msg.step}")
        if msg.state == "error" and self.stepper.k < self.s.n_steps:
            detail = f": {msg.detail}" if msg.detail else ""
            raise NodeError(f"agent {self.spec.id}: agent {who} reported {msg.state} at step {msg.step}{detail}")

    def _farewell(self) -> None:
        """Stay until every neighbour is finished, so none waits for a message this session still holds."""
        nbrs = self.spec.neighbours

        def unfinished() -> Inbox | None:
            st, gone = self.statuses, self.gone
            done = all((j in st and st[j].state in TERMINAL) or j in gone for j in nbrs)
            return None if done else self.status_inbox

        try:
            self._wait(unfinished, _give_up, min(self.s.timeout_s, 10.0))
        except (NodeError, _Diverged, _Stopped, _GiveUp):
            return

    # ------------------------------------------------------------------ output
    def arrays(self, status: str, detail: str, since: dict[str, int] | None = None) -> dict[str, Any]:
        """Everything the agent's file holds: its series from row ``since[key]`` on (default 0), and a snapshot.

        The series (:data:`agents.agentfile.SERIES`) are the samples and the
        per-message and per-step logs; everything else (counters, link counts,
        status) is the state now. A part file holds the rows since the last flush.
        """
        c = self.counters
        st = self.stepper
        frm = since or {}
        p_dim, n_th = st.dim, len(st.theta_hat)

        def rows(seq: list[np.ndarray], key: str, width: int) -> np.ndarray:
            new = seq[frm.get(key, 0) :]
            return np.array(new, dtype=float).reshape(len(new), width)

        def log(buf: array, key: str) -> np.ndarray:
            return np.frombuffer(buf, dtype=float)[frm.get(key, 0) :].astype(np.float32)

        out: dict[str, Any] = {
            "id": np.int64(self.spec.id),
            "kind": np.str_(self.spec.kind),
            "algorithm": np.int64(self.alg),
            "status": np.str_(status),
            "detail": np.str_(detail),
            "time_mode": np.str_(self.s.time_mode),
            "steps_done": np.int64(st.k),
            "n_steps": np.int64(self.s.n_steps),
            "diverged_at": np.float64(self.diverged_at),
            "wall_start": np.float64(self.wall_start),
            "wall_time_s": np.float64(self.wall_time_s if status != RUNNING else self._elapsed()),
            "cpu_time_s": np.float64(self.cpu_time_s),
            "max_rss_mb": np.float64(_max_rss_mb()),
            "t": np.array(self.t_s[frm.get("t", 0) :], dtype=float),
            "x": rows(self.x_s, "x", p_dim),
            "v": rows(self.v_s, "v", p_dim),
            "theta_hat": rows(self.th_s, "theta_hat", n_th),
            "sent": np.int64(c.sent),
            "bytes_sent": np.int64(c.bytes_sent),
            "received": np.int64(c.received),
            "dropped": np.int64(c.dropped),
            "malformed": np.int64(c.malformed),
            "stale": np.int64(c.stale),
            "foreign": np.int64(c.foreign),
            "resent": np.int64(c.resent),
            "latency": log(c.latency, "latency"),
            "lateness": log(self.lateness, "lateness"),
            "ages": log(self.ages, "ages"),
            "deadline_misses": np.int64(self.deadline_misses),
            "duplicate": np.int64(c.duplicate),
            "resend_copies": np.int64(c.resend_copies),
            "period": np.int64(self.spec.period),
            "offset": np.int64(self.spec.offset),
            "update_rate_hz": np.float64(self.updates_done / self.wall_time_s if self.wall_time_s > 0 else math.nan),
            "start_error": log(self.start_error, "start_error"),
            "epoch_wall": np.float64(self.epoch_wall),
            # Agents lost while this one stepped: id, step, wall time noticed, wall time last heard from (NaN:
            # not a neighbour).
            "lost": np.array(self.lost, dtype=float).reshape(-1, 4),
            "rejoined": np.array(self.rejoined, dtype=float).reshape(-1, 3),  # id, step, wall time
        }
        src, dst = link_ends(self.rx.links)
        out["link_src"], out["link_dst"] = src, dst
        out.update(self.rx.counts.as_arrays("link_"))
        out["link_stale_log"] = self.rx.stale_log()
        # Intervals without a router, (n, 2), seconds since router_outages_origin (wall clock: when stepping
        # began); an end is NaN for one that lasted to the end. Peers have no router to lose.
        origin = self._origin()
        gaps = self.tr.link_outages() if self.s.session_mode == "client" else []
        out["router_outages"] = np.array([(a - origin, b - origin) for a, b in gaps], dtype=float).reshape(-1, 2)
        out["router_outages_origin"] = np.float64(origin)
        if self.alg == 2:
            out["p"] = rows(self.p_s, "p", p_dim)
            out["q"] = rows(self.q_s, "q", p_dim)
        return out

    def _elapsed(self) -> float:
        return time.time() - self.wall_start if math.isfinite(self.wall_start) else 0.0

    def _maybe_flush(self) -> None:
        """Flush what was recorded since the last flush to a part file, once ``flush_s`` has passed."""
        if time.monotonic() < self._flush_at:
            return
        self._flush_at = time.monotonic() + self.s.flush_s
        if self.s.out_dir is None:
            return
        part = self.arrays(RUNNING, "", self._flushed)
        try:
            write_part(part_path(self.s.out_dir, self.spec.id, self._n_parts), part)
        except OSError as exc:
            if self.write_error is None:  # said once; the next flush tries again
                self._say(f"agent {self.spec.id}: {describe_write_error(exc)}")
            self.write_error = describe_write_error(exc)
            return
        self._n_parts += 1
        for key in SERIES:
            if key in part:
                self._flushed[key] = self._flushed.get(key, 0) + len(part[key])

    def _write(self, status: str, detail: str) -> Path | None:
        """Write the whole file (and remove the parts); None, with ``write_error`` set, if that fails."""
        if self.s.out_dir is None:
            return None
        try:
            return write_whole(self.s.out_dir, self.spec.id, self.arrays(status, detail))
        except OSError as exc:
            self.write_error = describe_write_error(exc)
            return None


def agent_zenoh_config(settings: NodeSettings) -> Any:
    """The Zenoh configuration of an agent's session (:func:`agents.transport.zenoh_config`).

    Low-latency links in lockstep, where every step waits on a round trip; the
    ordinary, batching transport in realtime: 32 agents at 100 Hz on two cores
    missed 0.9-2.8 % of their deadlines with it against 1.8-11.6 % over
    low-latency links (six alternating 10 s pairs; 1.2 and 3.5 % against 6.7
    and 4.1 % in two 60 s pairs), with less CPU and a data age p99 of 18-37 ms
    against 25-175 ms.
    """
    return zenoh_config(
        settings.session_mode,
        settings.connect,
        settings.listen,
        lowlatency=settings.time_mode == "lockstep",
        security=settings.security,
    )


def _cpu_time() -> float:
    """CPU time of this process so far (all its threads, user and system), in seconds."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _max_rss_mb() -> float:
    """Peak resident memory of this process, in MB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def await_peer_links(
    session: Any, n: int, timeout_s: float, stop: threading.Event, say: Callable[[str], None] | None = None
) -> bool:
    """Peer to peer: wait (at most ``timeout_s``) until this session has links to ``n`` peers; whether it has.

    ``n`` is the number of peers we connect to; a peer that connected to us
    counts too (zenoh does not say which link is whose), so this waits for the
    mesh to be under way rather than for those very links. On expiry it says so
    through ``say`` and returns False; the start barrier then names who is missing.

    Since a peer connects inside ``zenoh.open`` (:func:`agents.transport.zenoh_config`),
    the links to the peers it connects to are up when this is called, so it returns
    at once; it stays as a check. Declaring late did not keep agents out of zenoh
    1.10's start-up deadlock (zenoh issue 2581, zenoh-c 1308), which is the whole
    session's: a thread holding the routing lock blocks inside zenoh
    (``block_in_place``: on the start-conditions mutex, or on a send over a low-latency
    link) while the threads that would let it go on wait for that lock (the
    receiving threads, the acceptor of a new link, the one "net" thread), so an
    agent still hung at its first subscription, or in a liveliness query, in 1 of
    50 starts. What keeps peers out of it is how they open: no gossip, no background
    connects (:data:`agents.transport.PEER_RETRY`).
    """
    deadline = time.monotonic() + timeout_s
    while (have := len(session.info.peers_zid())) < n:
        if stop.is_set():
            return False
        if time.monotonic() > deadline:
            if say is not None:
                say(f"links to {have} of the {n} peers to connect to after {timeout_s:g} s; declaring anyway")
            return False
        time.sleep(0.005)
    time.sleep(0.02)  # and the declarations the new links exchange at once
    return True


def main(spec: AgentSpec, settings: NodeSettings, stop: threading.Event | None = None) -> int:
    """Run one agent as this process over Zenoh; returns the exit code.

    SIGTERM and SIGINT set a stop flag (when called from the main thread): the
    agent stops at its next step or wait slice, announces ``stopped``, writes its
    file and closes its session.

    Parameters
    ----------
    spec : AgentSpec
    settings : NodeSettings
    stop : threading.Event, optional
        Set it to stop the agent from another thread.
    """
    import zenoh

    stop = stop or threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        conf = agent_zenoh_config(settings)
        try:
            session_cm = zenoh.open(conf)
        except zenoh.ZError as exc:
            where = ", ".join(settings.connect or settings.listen) or "the default endpoints"
            print(f"hetdat agent {spec.id}: cannot open a Zenoh session ({where}): {exc}", file=sys.stderr)
            return 1
        closed, code = threading.Event(), [1]
        try:
            with session_cm as session:
                if settings.session_mode == "peer":
                    await_peer_links(
                        session,
                        len(settings.connect),
                        min(settings.timeout_s, 5.0),
                        stop,
                        lambda m: _say_on_stderr(f"agent {spec.id}: {m}"),
                    )
                transport = ZenohTransport(session)
                try:
                    outcome = Node(spec, settings, transport, stop.is_set, _say_on_stderr).run()
                    code[0] = outcome.exit_code
                finally:
                    # The agent's file is written: a close that hangs (zenoh 1.10, every process of a run
                    # stopping at once) must not keep the process alive.
                    guard_close(closed, code, f"agent {spec.id}")
                    transport.close()
        finally:
            closed.set()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if outcome.status == "error":
        print(f"hetdat agent {spec.id}: {outcome.detail}", file=sys.stderr)
    return outcome.exit_code
