"""The agent process: one agent's plant, reference and controller, and nothing else but the wire.

``main(spec, settings)`` opens a Zenoh session (``with zenoh.open(conf) as
session:``), wraps it in a :class:`agents.transport.ZenohTransport` and runs a
:class:`Node` on it; tests run the same :class:`Node` on an in-memory transport.

What goes on the wire (keys of :mod:`agents.messages`):

- ``hetdat/<run>/agent/<i>/pos``: :class:`~agents.messages.Position`, published
  every step under Algorithm 1 only (what a neighbour's sensor sees);
- ``hetdat/<run>/agent/<i>/filter``: :class:`~agents.messages.FilterState`
  (p_i, q_i, beta_i), every step under Algorithm 2 only;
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

Time modes:

- ``lockstep``: step k waits for every neighbour's message of step k, so the run
  is deterministic and equal to the in-process engine. A neighbour silent for
  ``timeout_s`` stops the agent with an error naming it. While it waits longer
  than ``resend_s`` an agent republishes its last two messages (a neighbour is
  never more than one step apart), which only matters if a message was lost.
- ``realtime``: every agent steps at 1/dt Hz on its own monotonic clock from a
  common epoch (the latest "ready" time of all agents plus a margin) with the
  latest message of each neighbour (zero-order hold); it records, per step, how
  late the step started, the age of each neighbour's data it used, and counts
  deadline misses (a step that ends after the next one was due).

A payload that fails to decode, has the wrong version or non-finite numbers is
dropped and counted as malformed; a stale, duplicate, foreign or far-future
message is dropped and counted too. Neither is ever fatal. Latency is measured
per received message from the sender's publication to the moment this agent's
step loop takes it (see :class:`agents.transport.Delivery`).

Each agent writes its own trajectory file ``agent-<id>.npz`` (atomically:
temporary file, then ``os.replace``) when it finishes, fails or is stopped by
SIGTERM/SIGINT, so a run's result never depends on the recorder.
"""

from __future__ import annotations

import math
import os
import resource
import signal
import sys
import tempfile
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents import messages as wire
from agents.agent import AgentStepper
from agents.spec import TIME_MODES, AgentSpec
from agents.transport import Delivery, Inbox, Security, Transport

SESSION_MODES = ("client", "peer")
TERMINAL = ("done", "diverged", "stopped", "error", "timeout")
_WAIT_SLICE = 0.05  # longest single wait, so a stop request is seen within it


class NodeError(RuntimeError):
    """A run that cannot go on (a silent or missing agent, another agent's failure); one line, naming who."""


class NeighbourTimeout(NodeError):
    """An agent stayed silent (or absent) for ``timeout_s``; announced as status ``timeout``.

    Other agents do not stop on a ``timeout`` status: a silent agent blocks its
    neighbours, which block theirs, so every blocked agent times out on its own
    and names its own silent neighbours; the agents next to the culprit name it.
    """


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
        if not self.run_id or any(c in self.run_id for c in "/*$?#"):
            raise ValueError(f"run_id must be a non-empty key chunk without / * $ ? #, got {self.run_id!r}")

    def agent_file(self, agent_id: int) -> Path | None:
        """Path of agent ``agent_id``'s trajectory file, or None."""
        return None if self.out_dir is None else Path(self.out_dir) / f"agent-{agent_id}.npz"


@dataclass
class Counters:
    """Message statistics of one agent."""

    sent: int = 0
    bytes_sent: int = 0
    received: int = 0
    malformed: int = 0
    stale: int = 0
    foreign: int = 0
    resent: int = 0
    latency: array = field(default_factory=lambda: array("d"))

    @property
    def dropped(self) -> int:
        """Every payload that was dropped: malformed (bad bytes, version, non-finite), stale or foreign."""
        return self.malformed + self.stale + self.foreign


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


class _Diverged(Exception):
    def __init__(self, who: int, step: int) -> None:
        super().__init__(f"agent {who} diverged at step {step}")
        self.who, self.step = who, step


def _say_on_stderr(line: str) -> None:
    print(f"hetdat {line}", file=sys.stderr, flush=True)


class Node:
    """One agent's step loop on a :class:`~agents.transport.Transport`.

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
        self.msg_type: type = wire.Position if self.alg == 1 else wire.FilterState
        # What a neighbour's message is decoded to on the hot path: a named tuple, not the dataclass.
        self.rec_type: type = wire.PositionRecord if self.alg == 1 else wire.FilterRecord
        self._lockstep_mode = settings.time_mode == "lockstep"
        self._dim = len(spec.x0)
        run = settings.run_id
        self.own_key = wire.key(run, spec.id, self.channel)
        self.nbr_of_key = {wire.key(run, j, self.channel): j for j in spec.neighbours}
        self.status_key = wire.key(run, spec.id, "status")
        self.tel_key = wire.key(run, spec.id, "telemetry")
        self.inboxes: dict[int, Inbox] = {}
        self.status_inbox: Inbox | None = None
        self.buffers: dict[int, dict[int, Any]] = {j: {} for j in spec.neighbours}
        self.latest: dict[int, tuple[Any, float, float]] = {}  # j -> (msg, sent, received)
        self.statuses: dict[int, wire.Status] = {}
        self.ready_at: dict[int, float] = {}
        self.counters = Counters()
        self._last_sent: list[bytes] = []
        # recorded samples
        self.t_s: list[float] = []
        self.x_s: list[np.ndarray] = []
        self.v_s: list[np.ndarray] = []
        self.th_s: list[np.ndarray] = []
        self.p_s: list[np.ndarray] = []
        self.q_s: list[np.ndarray] = []
        self.lateness = array("d")
        self.ages = array("d")
        self.deadline_misses = 0
        self.diverged_at = math.nan
        self.wall_start = math.nan
        self.wall_time_s = 0.0
        self.cpu_time_s = 0.0

    # ------------------------------------------------------------------ entry
    def run(self) -> Outcome:
        """Subscribe, pass the barrier, step, say goodbye; always write the agent's file."""
        status, detail = "error", ""
        try:
            self._subscribe()
            self._barrier()
            self._say(f"agent {self.spec.id}: all {len(self.s.all_ids)} agents up; stepping ({self.s.time_mode})")
            self.wall_start = time.time()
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
        return Outcome(status, self.stepper.k, detail, path)

    # ------------------------------------------------------------------ setup
    def _subscribe(self) -> None:
        for key, j in self.nbr_of_key.items():
            self.inboxes[j] = self.tr.subscribe(key)
        self.status_inbox = self.tr.subscribe(wire.key(self.s.run_id, "*", "status"))
        self.tr.declare_token(wire.alive_key(self.s.run_id, self.spec.id))

    def _barrier(self) -> None:
        """Wait for every agent's token; in realtime also agree a common epoch from their ready times."""
        run, s = self.s.run_id, self.s
        expected = {wire.alive_key(run, j): j for j in s.all_ids}
        deadline = time.monotonic() + s.timeout_s
        seen: set[int] = set()
        while True:
            alive = self.tr.alive(wire.alive_key(run, "*"))
            up = {j for k, j in expected.items() if k in alive}
            seen |= up
            if len(up) == len(expected):
                break
            if time.monotonic() > deadline:
                never, gone = sorted(set(s.all_ids) - seen), sorted(seen - up)
                left = f"; agent(s) {gone} came up and left" if gone else ""
                raise NeighbourTimeout(
                    f"agent {self.spec.id}: start barrier: agent(s) {never} did not come up within "
                    f"{s.timeout_s:g} s (run {run!r}){left}"
                )
            self._drain(until=time.monotonic() + 0.02)
        if s.time_mode != "realtime":
            return
        mine = time.time()
        self.ready_at[self.spec.id] = mine
        detail = repr(mine)
        next_pub = 0.0
        epoch = math.inf
        while True:
            now = time.monotonic()
            if now >= next_pub:
                self._publish_status("ready", detail)
                next_pub = now + 0.05
            if len(self.ready_at) == len(s.all_ids):
                epoch = max(self.ready_at.values()) + s.start_margin_s
                if time.time() >= epoch - 0.01:
                    break
            elif now > deadline:
                missing = sorted(set(s.all_ids) - set(self.ready_at))
                raise NodeError(f"agent {self.spec.id}: start barrier: no ready from agent(s) {missing}")
            self._drain(until=now + 0.01)
        self.epoch_wall = epoch

    # ------------------------------------------------------------------ loops
    def _lockstep(self) -> None:
        s = self.s
        nbrs = self.spec.neighbours
        every, tel = s.sample_every, s.telemetry_every
        for k in range(s.n_steps):
            if self._should_stop():
                raise _Stopped
            if k % every == 0:
                self._sample()
            self._publish_step(k)
            if k % tel == 0:
                self._telemetry()
            self._await_step(k)
            vals = [self.buffers[j].pop(k) for j in nbrs]
            self._step(vals)

    def _await_step(self, k: int) -> None:
        """Block until every neighbour's message of step k is buffered (or fail naming the silent ones)."""
        bufs = self.buffers
        start = resend_at = give_up = 0.0
        for j in self.spec.neighbours:
            buf = bufs[j]
            inbox = self.inboxes[j]
            while k not in buf:
                d = inbox.recv(_WAIT_SLICE)
                if d is not None:
                    self._take(j, d, k)
                    continue
                # A wait slice passed with nothing from j: look at the statuses, the clock, the stop flag.
                now = time.monotonic()
                if not start:
                    start = now
                    resend_at, give_up = now + self.s.resend_s, now + self.s.timeout_s
                self._poll_statuses()
                if self._should_stop():
                    raise _Stopped
                if now >= give_up:
                    for i, box in self.inboxes.items():  # what the others sent meanwhile
                        while (d := box.poll()) is not None:
                            self._take(i, d, k)
                    missing = [i for i in self.spec.neighbours if k not in bufs[i]]
                    raise NeighbourTimeout(
                        f"agent {self.spec.id}: lockstep timeout: no message from neighbour(s) {missing} "
                        f"for step {k} (t = {k * self.s.dt:g} s) within {self.s.timeout_s:g} s"
                    )
                if now >= resend_at:
                    for payload in self._last_sent:
                        self.tr.publish(self.own_key, payload)
                        self.counters.resent += 1
                    resend_at = now + self.s.resend_s

    def _realtime(self) -> None:
        s = self.s
        nbrs = self.spec.neighbours
        dt, every, tel = s.dt, s.sample_every, s.telemetry_every
        epoch = time.monotonic() + (self.epoch_wall - time.time())
        inboxes = [(j, self.inboxes[j]) for j in nbrs]
        for k in range(s.n_steps):
            due = epoch + k * dt
            while True:
                if self._should_stop():
                    raise _Stopped
                wait = due - time.monotonic()
                if wait <= 0:
                    break
                time.sleep(min(wait, _WAIT_SLICE))
            self.lateness.append(time.monotonic() - due)
            if k % every == 0:
                self._sample()
            self._publish_step(k)
            if k % tel == 0:
                self._telemetry()
            for j, inbox in inboxes:
                while (d := inbox.poll()) is not None:
                    self._take(j, d, k)
            self._poll_statuses()
            if len(self.latest) < len(nbrs):
                self._await_first(k)
            now = time.time()
            vals = []
            for j in nbrs:
                msg, sent, received = self.latest[j]
                if now - received > s.timeout_s:
                    raise NeighbourTimeout(
                        f"agent {self.spec.id}: realtime: neighbour {j} silent for {now - received:.3g} s "
                        f"(last step {msg.step}), more than timeout {s.timeout_s:g} s"
                    )
                self.ages.append(now - sent)
                vals.append(msg)
            self._step(vals)
            if time.monotonic() > due + dt:
                self.deadline_misses += 1

    def _await_first(self, k: int) -> None:
        """Realtime: before the first step, wait for one message of every neighbour."""
        give_up = time.monotonic() + self.s.timeout_s
        for j in self.spec.neighbours:
            while j not in self.latest:
                d = self.inboxes[j].recv(_WAIT_SLICE)
                if d is not None:
                    self._take(j, d, k)
                    continue
                self._poll_statuses()
                if self._should_stop():
                    raise _Stopped
                if time.monotonic() > give_up:
                    missing = sorted(set(self.spec.neighbours) - set(self.latest))
                    raise NeighbourTimeout(
                        f"agent {self.spec.id}: realtime: no message from neighbour(s) {missing} "
                        f"within {self.s.timeout_s:g} s"
                    )

    # ------------------------------------------------------------------ one step
    def _step(self, msgs: list[Any]) -> None:
        if self.alg == 1:
            self.stepper.step_alg1([m.x for m in msgs])
        else:
            self.stepper.step_alg2(msgs)  # FilterState has the p, q, beta a NeighbourFilter has

    def _outgoing(self, k: int) -> bytes:
        """The encoded message of step k (the bytes of ``wire.encode`` of a Position or FilterState)."""
        st = self.stepper
        t = k * self.s.dt
        if self.alg == 1:
            return wire.encode_position(self.spec.id, k, t, st.x)
        return wire.encode_filter(self.spec.id, k, t, st.p, st.q, st.filter_gain(k))

    def _publish_step(self, k: int) -> None:
        payload = self._outgoing(k)
        self.tr.publish(self.own_key, payload)
        c = self.counters
        c.sent += 1
        c.bytes_sent += len(payload)
        last = self._last_sent
        last.append(payload)
        if len(last) > 2:
            del last[0]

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

    def _drain(self, until: float) -> None:
        """Handle status messages until ``until`` (monotonic), checking for a stop request."""
        assert self.status_inbox is not None
        while True:
            left = until - time.monotonic()
            if left <= 0:
                return
            d = self.status_inbox.recv(min(left, _WAIT_SLICE))
            if d is not None:
                self._handle(d)
            elif self._should_stop():
                raise _Stopped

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

    def _take(self, j: int, d: Delivery, k: int) -> None:
        """A delivery on neighbour ``j``'s data key, at step k: decode, check, buffer; count and drop the bad."""
        c = self.counters
        msg = wire.decode_record(d.payload, self.msg_type)
        if type(msg) is not self.rec_type:
            if isinstance(msg, wire.Rejected):
                c.malformed += 1
            else:
                c.foreign += 1
            return
        if msg.sender != j:
            c.foreign += 1
            return
        dim = self._dim
        # A vector of another dimension would break the step, or be cut short.
        if (len(msg.p) != dim or len(msg.q) != dim) if self.alg == 2 else len(msg.x) != dim:
            c.malformed += 1
            return
        c.received += 1
        sent = d.sent
        if math.isfinite(sent):  # the sender stamped it
            c.latency.append(d.received - sent)
        if self._lockstep_mode:
            step, buf = msg.step, self.buffers[j]
            if step < k or step > k + 2 or step in buf:
                c.stale += 1
                return
            buf[step] = msg
        else:
            prev = self.latest.get(j)
            if prev is not None and msg.step <= prev[0].step:
                c.stale += 1
                return
            self.latest[j] = (msg, sent, d.received)

    def _on_status(self, msg: wire.Status) -> None:
        who = msg.sender
        if who not in self.s.all_ids:
            self.counters.foreign += 1
            return
        self.statuses[who] = msg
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
            return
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
        give_up = time.monotonic() + min(self.s.timeout_s, 10.0)
        while any(self.statuses.get(j) is None or self.statuses[j].state not in TERMINAL for j in self.spec.neighbours):
            if time.monotonic() > give_up or self._should_stop():
                return
            d = self.status_inbox.recv(_WAIT_SLICE)  # type: ignore[union-attr]
            if d is not None:
                try:
                    self._handle(d)
                except (NodeError, _Diverged):
                    return

    # ------------------------------------------------------------------ output
    def arrays(self, status: str, detail: str) -> dict[str, Any]:
        """Everything the agent's file holds (see :func:`write_agent_file`)."""
        c = self.counters
        st = self.stepper
        n_s, p_dim, n_th = len(self.t_s), st.dim, len(st.theta_hat)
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
            "wall_time_s": np.float64(self.wall_time_s),
            "cpu_time_s": np.float64(self.cpu_time_s),
            "max_rss_mb": np.float64(_max_rss_mb()),
            "t": np.array(self.t_s, dtype=float),
            "x": np.array(self.x_s, dtype=float).reshape(n_s, p_dim),
            "v": np.array(self.v_s, dtype=float).reshape(n_s, p_dim),
            "theta_hat": np.array(self.th_s, dtype=float).reshape(n_s, n_th),
            "sent": np.int64(c.sent),
            "bytes_sent": np.int64(c.bytes_sent),
            "received": np.int64(c.received),
            "dropped": np.int64(c.dropped),
            "malformed": np.int64(c.malformed),
            "stale": np.int64(c.stale),
            "foreign": np.int64(c.foreign),
            "resent": np.int64(c.resent),
            "latency": np.frombuffer(c.latency, dtype=float).astype(np.float32),
            "lateness": np.frombuffer(self.lateness, dtype=float).astype(np.float32),
            "ages": np.frombuffer(self.ages, dtype=float).astype(np.float32),
            "deadline_misses": np.int64(self.deadline_misses),
        }
        if self.alg == 2:
            out["p"] = np.array(self.p_s, dtype=float).reshape(n_s, p_dim)
            out["q"] = np.array(self.q_s, dtype=float).reshape(n_s, p_dim)
        return out

    def _write(self, status: str, detail: str) -> Path | None:
        path = self.s.agent_file(self.spec.id)
        if path is None:
            return None
        write_agent_file(path, self.arrays(status, detail))
        return path


def _cpu_time() -> float:
    """CPU time of this process so far (all its threads, user and system), in seconds."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _max_rss_mb() -> float:
    """Peak resident memory of this process, in MB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_agent_file(path: Path, arrays: dict[str, Any]) -> None:
    """Write an agent's arrays to ``path`` (``.npz``) atomically: a temporary file, then ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def await_peer_links(
    session: Any, n: int, timeout_s: float, stop: threading.Event, say: Callable[[str], None] | None = None
) -> bool:
    """Peer to peer: wait (at most ``timeout_s``) until this session has links to ``n`` peers; whether it has.

    ``n`` is the number of peers we connect to; a peer that connected to us
    counts too (zenoh does not say which link is whose), so this waits for the
    mesh to be under way rather than for those very links. On expiry it says so
    through ``say`` and returns False; the start barrier then names who is missing.

    Zenoh 1.10 can deadlock a peer that declares a subscriber while its links are
    still being set up (routing-tables lock against ``block_in_place``: zenoh
    issues 2581 and zenoh-c 1308); we saw it hang an agent at its first
    subscription in about one peer-to-peer start in fifteen (5 of 80). Declaring
    once the links are up narrows that window: 0 of 60 since.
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

    from agents.transport import ZenohTransport, zenoh_config

    stop = stop or threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        conf = zenoh_config(settings.session_mode, settings.connect, settings.listen, security=settings.security)
        try:
            session_cm = zenoh.open(conf)
        except zenoh.ZError as exc:
            where = ", ".join(settings.connect or settings.listen) or "the default endpoints"
            print(f"hetdat agent {spec.id}: cannot open a Zenoh session ({where}): {exc}", file=sys.stderr)
            return 1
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
            finally:
                transport.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if outcome.status == "error":
        print(f"hetdat agent {spec.id}: {outcome.detail}", file=sys.stderr)
    return outcome.exit_code
