"""The agent process: one agent's plant, reference and controller, and nothing else but the wire.

``main(spec, settings)`` opens a Zenoh session (``with zenoh.open(conf) as
session:``), wraps it in a :class:`agents.transport.zenoh_transport.ZenohTransport` and runs a
:class:`Node` on it; tests run the same :class:`Node` on an in-memory transport.

The node is what one agent is, as a node is in rclpy: its settings, its state
(:class:`~agents.model.stepper.AgentStepper`), its subscriptions and publications, what
it does with a status. How it is driven lives beside it, as rclpy's executor
does: the one wait (:mod:`agents.node.executor`), the two time modes
(:mod:`agents.node.lockstep`, :mod:`agents.node.realtime`), who is still there and whether
the router is (:mod:`agents.node.liveliness`), and its own file (:mod:`agents.node.trajectory`).

What goes on the wire (keys of :mod:`agents.wire.messages`):

- ``hetdat/<run>/agent/<i>/pos``: :class:`~agents.wire.messages.Position`, published
  at every update step (every ``period`` steps from ``offset``) under Algorithm 1
  only (what a neighbour's sensor sees);
- ``hetdat/<run>/agent/<i>/filter``: :class:`~agents.wire.messages.FilterState`
  (p_i, q_i, beta_i), at every update step under Algorithm 2 only;
- ``hetdat/<run>/agent/<i>/telemetry``: :class:`~agents.wire.messages.Telemetry` every
  ``telemetry_every`` steps, for the recorder. Its ``tracking_error`` is the
  agent's own view, the only one it has: ``|x_i - p_i|`` (distance to its filter,
  its estimate of the average) under Algorithm 2, ``|e_i|`` (disagreement with
  its neighbours) under Algorithm 1; the recorder computes the true tracking
  error from every agent's x and r;
- ``hetdat/<run>/agent/<i>/status``: :class:`~agents.wire.messages.Status` ``ready``,
  ``done``, ``diverged``, ``stopped``, ``timeout`` (a silent or absent agent,
  named in the detail) or ``error`` (:data:`agents.wire.messages.STATES`); an agent
  stops when another reports ``diverged``, ``stopped`` or ``error``, but not on
  ``timeout`` (see :class:`~agents.node.endings.NeighbourTimeout`). A ``diverged`` is
  honoured once its sender's token has gone (a diverged agent ends at once),
  and never while the sender's data go on: a neighbour's data of the step it
  diverged at or later, or a later status of it, make it ``inconsistent``
  (counted, logged, the run goes on);
- the liveliness token ``hetdat/<run>/alive/<i>``, declared once the agent's
  subscriptions are.

An agent under Algorithm 1 subscribes to its neighbours' ``pos`` only and
publishes no filter; under Algorithm 2 it subscribes to their ``filter`` only.

Start barrier: no agent takes step 0 before the tokens of every agent of the run
are alive (a token is declared after its agent's subscriptions, so seeing it
means the agent hears what is published), and, when asked to
(``await_recorder``, ``send_results``), the recorder's and the collector's
tokens (declared once they are subscribed: the recording misses no step, the
results have somewhere to go). Whoever is still missing after ``timeout_s`` is
named in the error. At its end, with ``send_results``, the agent sends its
written files to the collector (:mod:`agents.node.results_out`).

Neighbour data enters only through the agent's :class:`~agents.node.receiver.Receiver`,
which decodes and checks every delivery and knows, from the channel model of
each incoming link (:mod:`agents.channel`: delay, loss, duplication, reordering,
sensing noise, staleness, the sender's period), which message of each neighbour
the agent holds at each step; a link that is not active (nothing usable yet, or
too old) contributes a zero term. With ideal links this is every neighbour's
message of the current step.

A payload that fails to decode, has the wrong version or non-finite numbers is
dropped and counted as malformed; a foreign, far-future (stale) or duplicate
message is dropped and counted too. Neither is ever fatal. Latency is measured
per received message from the sender's publication to the moment this agent's
step loop takes it (see :class:`agents.transport.interface.Delivery`).
"""

from __future__ import annotations

import gc
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.model.spec import AgentSpec
from agents.model.stepper import AgentStepper
from agents.node.endings import Diverged, NeighbourTimeout, NodeError, Stopped, few_ids, stop_on_signals
from agents.node.executor import Executor
from agents.node.incoming import CONFLICT_LOG_MAX, INCONSISTENT, Counters, publications
from agents.node.liveliness import Liveliness
from agents.node.lockstep import Lockstep, resend_depth
from agents.node.realtime import Realtime, agree_epoch
from agents.node.realtime_receiver import receiver_for
from agents.node.results_out import send_results
from agents.node.settings import NodeSettings
from agents.node.startline import up_line
from agents.node.stepprofile import StepProfile, enabled
from agents.node.trajectory import Trajectory, cpu_time
from agents.transport.closing import guard_close
from agents.transport.interface import Delivery, Inbox, Transport
from agents.transport.session import zenoh_config
from agents.transport.zenoh_transport import ZenohTransport
from agents.wire import messages as wire
from agents.wire import results as results_wire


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
        return 0 if self.status in wire.FINISHED else 130 if self.status == wire.STOPPED else 1


class _GiveUp(Exception):
    """The farewell waited long enough."""


def _give_up() -> None:
    raise _GiveUp


def _say_on_stderr(line: str) -> None:
    print(f"hetdat {line}", file=sys.stderr, flush=True)


class Node:
    """One agent on a :class:`~agents.transport.interface.Transport`: its subscriptions, publications and state.

    :meth:`run` is its whole life: subscribe, pass the start barrier, be driven
    through its steps (:class:`agents.node.lockstep.Lockstep` or
    :class:`agents.node.realtime.Realtime`), say goodbye, write its file. Everything it
    waits for goes through its :class:`~agents.node.executor.Executor`; neighbour data
    enters only through its :class:`~agents.node.receiver.Receiver`.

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
        self.settings = settings
        self.transport = transport
        self.should_stop = should_stop or (lambda: False)
        self.say = say or (lambda line: None)
        self.stepper = AgentStepper(spec, settings.dt)
        self.algorithm = spec.algorithm
        self.channel = "pos" if self.algorithm == 1 else "filter"
        run = settings.run_id
        self.own_key = wire.key(run, spec.id, self.channel)
        self.neighbour_of_key = {wire.key(run, j, self.channel): j for j in spec.neighbours}
        self.status_key = wire.key(run, spec.id, "status")
        self.telemetry_key = wire.key(run, spec.id, "telemetry")
        self.inboxes: dict[int, Inbox] = {}
        self.status_inbox: Inbox | None = None
        self.token_inbox: Inbox | None = None
        self.statuses: dict[int, wire.Status] = {}
        self.pending_ends: dict[int, wire.Status] = {}  # ``diverged`` statuses of others, not honoured yet
        self.ready_at: dict[int, float] = {}
        self.counters = Counters()
        self.receiver = receiver_for(spec, settings.dt, settings.n_steps, settings.time_mode, self.counters)
        self._last_sent: list[bytes] = []
        # Lockstep lookahead (agents.node.lockstep): states per message, the batch being filled and its first step.
        self.batch, self._pending, self._pending_k = 1, [], -1
        self._last_pub = publications(settings.n_steps, spec.period, spec.offset) - 1  # its publication index
        self._keep = 2  # messages republished while waiting (resend_depth)
        if settings.time_mode == "lockstep":
            self._lookahead(spec, settings)
        self.trajectory = Trajectory(spec, settings, self.stepper, self.counters, self.receiver, transport, self.say)
        self.liveliness = Liveliness(
            spec, settings, transport, self.receiver, self.stepper, self.trajectory, self.statuses, self.say
        )
        self.executor = Executor(
            self.receiver, self.stepper, self.liveliness, self.should_stop, self._resend, settings.resend_s
        )

    def _lookahead(self, spec: AgentSpec, settings: NodeSettings) -> None:
        """Lockstep: this agent's and its neighbours' states per message, told to the receiver."""
        self.batch = settings.batch_of(spec.id)
        links = spec.links()
        of = {lk.src: settings.batch_of(lk.src) for lk in links}
        self.receiver.lookahead(self.batch, of)
        self._keep = resend_depth(self.batch, spec.period, [(of[lk.src], lk.src_period) for lk in links])

    # ------------------------------------------------------------------ entry
    def run(self) -> Outcome:
        """Subscribe, pass the barrier, step, say goodbye; always write the agent's file."""
        settings, record = self.settings, self.trajectory
        status, detail = wire.ERROR, ""
        try:
            record.reserve_end()  # while there is room: what a full disk at the end needs to say so
            self._subscribe()
            # What start-up made (modules, the session) is never scanned again: a full collection in the step
            # loop would otherwise go through all of it, a pause of milliseconds. Collected before the barrier,
            # not after it: after it every agent of the run collects at the same instant, and on a machine with
            # fewer cores than agents the first steps of a realtime run start late.
            gc.collect()
            gc.freeze()
            if settings.rejoin:
                record.resume()
            else:
                self._barrier()
                n, mode = len(settings.all_ids), settings.time_mode
                self.say(up_line(self.spec.id, n, mode))
            gc.freeze()  # what the barrier made; a freeze alone takes microseconds
            profile = StepProfile() if enabled() else None
            if profile is not None:  # wrapped now: the barrier's waits are not the step's
                profile.install(self)
            record.start()
            t0, cpu0 = time.perf_counter(), cpu_time()
            if profile is not None:
                profile.start()
            try:
                (Lockstep if settings.time_mode == "lockstep" else Realtime)(self).run()
                record.sample()
                status = wire.DONE
            finally:
                record.wall_time_s = time.perf_counter() - t0
                record.cpu_time_s = cpu_time() - cpu0
                if profile is not None:
                    profile.stop()
                    record.extra.update(profile.arrays())
                self.receiver.finish()
            self.publish_status(wire.DONE)
            self._farewell()
        except Stopped as exc:
            status, detail = wire.STOPPED, str(exc) or "stop requested"
            self.publish_status(wire.STOPPED, detail)
        except Diverged as exc:
            status, detail = wire.DIVERGED, str(exc)
            if exc.who == self.spec.id:
                self.publish_status(wire.DIVERGED, detail)
        except NodeError as exc:
            status, detail = wire.ERROR, str(exc)
            self.publish_status(wire.TIMEOUT if isinstance(exc, NeighbourTimeout) else wire.ERROR, detail)
        except Exception as exc:
            status, detail = wire.ERROR, f"{type(exc).__name__}: {exc}"
            self.publish_status(wire.ERROR, detail)
            self._write(status, detail)
            raise
        path = self._write(status, detail)
        if settings.send_results and settings.out_dir is not None:
            step, t = self.stepper.k, self.stepper.t
            send_results(self.transport, settings.run_id, self.spec.id, settings.out_dir, step, t,
                         settings.timeout_s, self.say)  # fmt: skip
        if record.write_error is not None and path is None:
            after = f" (after: {detail})" if detail else ""
            status, detail = wire.ERROR, f"agent {self.spec.id}: {record.write_error}{after}"
        return Outcome(status, self.stepper.k, detail, path)

    def _write(self, status: str, detail: str) -> Path | None:
        """Write the agent's whole file (:meth:`agents.node.trajectory.Trajectory.write`); None if that failed."""
        return self.trajectory.write(status, detail)

    # ------------------------------------------------------------------ setup
    def _subscribe(self) -> None:
        transport, executor, run = self.transport, self.executor, self.settings.run_id
        for key, j in self.neighbour_of_key.items():
            self.inboxes[j] = transport.subscribe(key)
        for j in self.spec.neighbours:
            executor.add_data(j, self.inboxes[j])
        self.status_inbox = transport.subscribe(wire.key(run, "*", "status"))
        executor.add_statuses(self.status_inbox, self._handle)
        # Declared before the barrier: declared at its first publication, each would cost one of a realtime
        # run's first steps (step 0, and the first telemetry) a delay the step cannot afford.
        for key in (self.own_key, self.telemetry_key, self.status_key):
            transport.declare_publisher(key)
        self.token_inbox = transport.watch_tokens(wire.alive_key(run, "*"))
        executor.add_tokens(self.token_inbox, self._judge_ends)
        transport.declare_token(wire.alive_key(run, self.spec.id))

    def _barrier(self) -> None:
        """Wait for every agent's token; in realtime also agree a common epoch from their ready times."""
        settings = self.settings
        run = settings.run_id
        expected = {wire.alive_key(run, j): j for j in settings.all_ids}
        start = time.monotonic()
        seen: set[int] = set()
        up: set[int] = set()
        services = barrier_services(settings)  # the recorder's, the collector's token: each asked for until seen

        def tokens() -> Inbox | None:
            alive = self.transport.alive(wire.alive_key(run, "*"))
            up.clear()
            up.update(j for k, j in expected.items() if k in alive)
            seen.update(up)
            for name, k in list(services.items()):
                if k in self.transport.alive(k):
                    del services[name]
            return None if len(up) == len(expected) and not services else self.status_inbox

        def no_tokens() -> None:
            if self.liveliness.router_check("start barrier"):
                return
            never, gone = sorted(set(settings.all_ids) - seen), sorted(seen - up)
            left = f"; agent(s) {few_ids(gone)} came up and left" if gone else ""
            missing = [f"agent(s) {few_ids(never)}"] if never or gone else []
            missing += [f"the {name} ({k})" for name, k in services.items()]
            raise NeighbourTimeout(
                f"agent {self.spec.id}: start barrier: {' and '.join(missing) or 'nobody'} did not come up within "
                f"{settings.timeout_s:g} s (run {run!r}){left}"
            )

        self.executor.wait(tokens, no_tokens, settings.timeout_s, since=start, slice_s=0.02)
        if settings.time_mode == "realtime":
            agree_epoch(self, start)

    def _farewell(self) -> None:
        """Stay until every neighbour is finished, so none waits for a message this session still holds."""
        nbrs, statuses, gone = self.spec.neighbours, self.statuses, self.liveliness.gone

        def unfinished() -> Inbox | None:
            done = all((j in statuses and statuses[j].state in wire.TERMINAL) or j in gone for j in nbrs)
            return None if done else self.status_inbox

        try:
            self.executor.wait(unfinished, _give_up, min(self.settings.timeout_s, 10.0))
        except (NodeError, Diverged, Stopped, _GiveUp):
            return

    # ------------------------------------------------------------------ one step
    def step(self, vals: Sequence[Any]) -> None:
        """Take one step on the neighbour values held (none when the agent does not update at this step)."""
        if self.algorithm == 1:
            self.stepper.step_alg1(vals)
        else:
            self.stepper.step_alg2(vals)  # a FilterRecord has the p, q, beta a NeighbourFilter has
        self.trajectory.watch.check()  # the engine's per-step check and running max, on the new state

    def publish_step(self, k: int) -> None:
        """Publish the message of step k: Algorithm 1's position or Algorithm 2's filter and gain.

        With lookahead (``batch`` > 1) the state joins the batch being filled, sent once
        it holds ``batch`` states or this is the run's last publication.
        """
        st, fin = self.stepper, math.isfinite
        t = k * self.settings.dt
        b = self.batch
        # A sum is finite if every term is (one test per message); the exact test only when it is not.
        if self.algorithm == 1:
            x = st.x
            if not fin(sum(x)) and not all(map(fin, x)):
                self._flush()  # the states before it, as they would have gone one by one
                self.trajectory.diverged_between_samples(k)
            if b != 1:
                self._batch(k, list(x))
                return
            payload = wire.encode_position(self.spec.id, k, t, x)
        else:
            p, q, beta = st.p, st.q, st.filter_gain(k)
            if not fin(sum(p) + sum(q) + beta) and not all(map(fin, (*p, *q, beta))):  # type: ignore[arg-type]
                self._flush()
                self.trajectory.diverged_between_samples(k)
            if b != 1:
                self._batch(k, [list(p), list(q), beta])
                return
            payload = wire.encode_filter(self.spec.id, k, t, p, q, beta)
        self._send(payload, 1)

    def _batch(self, k: int, state: list[Any]) -> None:
        """Add step k's state to the batch; send the batch when it is full or k is the run's last publication."""
        pending = self._pending
        if not pending:
            self._pending_k = k
        pending.append(state)
        spec = self.spec
        if len(pending) == self.batch or (k - spec.offset) // spec.period == self._last_pub:
            self._flush()

    def _flush(self) -> None:
        """Send the batch being filled, if any (a batch cut short when the agent stops publishing)."""
        pending = self._pending
        if not pending:
            return
        k0 = self._pending_k
        enc = wire.encode_positions if self.algorithm == 1 else wire.encode_filters
        payload = enc(self.spec.id, k0, k0 * self.settings.dt, pending)
        self._pending = []
        self._send(payload, len(pending))

    def _send(self, payload: bytes, states: int) -> None:
        """Publish a data message of ``states`` states; keep it for a resend."""
        self.transport.publish(self.own_key, payload)
        c = self.counters
        c.sent += 1
        c.states_sent += states
        c.bytes_sent += len(payload)
        last = self._last_sent
        last.append(payload)
        if len(last) > self._keep:
            del last[0]

    def _resend(self) -> None:
        """Republish the last messages published (two without lookahead): what a waiting neighbour most likely lacks."""
        for payload in self._last_sent:
            self.transport.publish(self.own_key, payload, resend=True)
            self.counters.resent += 1

    def telemetry(self) -> None:
        """Publish telemetry of the state now (none for a diverging state, which would be dropped)."""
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
        self.transport.publish(self.telemetry_key, payload)
        c.sent += 1
        c.bytes_sent += len(payload)

    def publish_status(self, state: str, detail: str = "") -> None:
        """Say ``state`` (one of :data:`agents.wire.messages.STATES`) on the agent's status key; best effort."""
        try:
            payload = wire.encode(wire.Status(self.spec.id, self.stepper.k, self.stepper.t, state, detail))
            self.transport.publish(self.status_key, payload)
        except Exception:
            pass

    # ------------------------------------------------------------------ statuses
    def _handle(self, d: Delivery) -> None:
        """Decode one delivery of the status subscription; act on a status, count and drop everything else."""
        c = self.counters
        msg = wire.decode(d.payload)
        if isinstance(msg, wire.Rejected):
            c.malformed += 1
            return
        if isinstance(msg, wire.Status):
            if not d.key.endswith("/status") or d.key != wire.key(self.settings.run_id, msg.sender, "status"):
                c.foreign += 1
                return
            self._on_status(msg)
            return
        c.foreign += 1

    def _judge_ends(self) -> None:
        """Honour a pending ``diverged`` whose sender's token went; drop one its sender's data contradict."""
        if not self.pending_ends:
            return
        gone = self.liveliness.gone
        for who, msg in list(self.pending_ends.items()):
            if self.receiver.newest(who) >= msg.step:
                self._inconsistent(who)
            elif who in gone:
                del self.pending_ends[who]
                self.statuses[who] = msg
                raise Diverged(who, msg.step)

    def _inconsistent(self, who: int) -> None:
        msg = self.pending_ends.pop(who)
        self.counters.inconsistent += 1
        self._log_inconsistent(who, msg.step)

    def _log_inconsistent(self, who: int, step: int) -> None:
        c = self.counters
        if len(c.conflicts) < CONFLICT_LOG_MAX:
            c.conflicts.append((who, step, INCONSISTENT))
        self.say(f"agent {self.spec.id}: agent {who} said diverged at step {step} but goes on: not honoured")

    def _on_status(self, msg: wire.Status) -> None:
        who, settings = msg.sender, self.settings
        if who not in settings.all_ids:
            self.counters.foreign += 1
            return
        if msg.state == wire.READY:
            try:
                when = float(msg.detail)
            except ValueError:
                when = math.nan
            # A ready time that is not finite or not near our clock would put the common
            # realtime epoch out of reach, so every agent would wait for it forever.
            if not math.isfinite(when) or abs(when - time.time()) > settings.timeout_s:
                self.counters.malformed += 1
                return
            self.ready_at.setdefault(who, when)
            # A late "ready" (a resend) never hides an end already said: the farewell waits for ends.
            if who not in self.statuses or self.statuses[who].state not in wire.TERMINAL:
                self.statuses[who] = msg
            return
        if who in self.pending_ends and msg.state != wire.DIVERGED:  # it says something else since: it went on
            self._inconsistent(who)
        if who != self.spec.id and msg.state == wire.DIVERGED:
            if self.receiver.newest(who) >= msg.step:  # its data of that step or later came: it did not diverge
                self.counters.inconsistent += 1
                self._log_inconsistent(who, msg.step)
                return
            self.pending_ends[who] = msg
            self._judge_ends()
            return
        self.statuses[who] = msg
        if who == self.spec.id:
            return
        if msg.state == wire.STOPPED and self.stepper.k < settings.n_steps:
            raise Stopped(f"agent {who} stopped at step {msg.step}")
        if msg.state == wire.ERROR and self.stepper.k < settings.n_steps:
            detail = f": {msg.detail}" if msg.detail else ""
            raise NodeError(f"agent {self.spec.id}: agent {who} reported {msg.state} at step {msg.step}{detail}")


def barrier_services(settings: NodeSettings) -> dict[str, str]:
    """The tokens besides the agents' the start barrier waits for: the recorder's, the collector's (by name)."""
    out = {}
    if settings.await_recorder:
        out["recorder"] = results_wire.recorder_key(settings.run_id)
    if settings.send_results:
        out["collector"] = results_wire.collector_key(settings.run_id)
    return out


def agent_zenoh_config(settings: NodeSettings) -> Any:
    """The Zenoh configuration of an agent's session (:func:`agents.transport.session.zenoh_config`).

    Low-latency links in lockstep, where every step waits on a round trip; the
    ordinary, batching transport in realtime, where it missed fewer deadlines,
    with less CPU and younger data (docs/decisions.md).
    """
    return zenoh_config(
        settings.session_mode,
        settings.connect,
        settings.listen,
        lowlatency=settings.time_mode == "lockstep",
        security=settings.security,
    )


def await_peer_links(
    session: Any, n: int, timeout_s: float, stop: threading.Event, say: Callable[[str], None] | None = None
) -> bool:
    """Peer to peer: wait (at most ``timeout_s``) until this session has links to ``n`` peers; whether it has.

    ``n`` is the number of peers we connect to; a peer that connected to us
    counts too (zenoh does not say which link is whose), so this waits for the
    mesh to be under way rather than for those very links. On expiry it says so
    through ``say`` and returns False; the start barrier then names who is missing.

    Since a peer connects inside ``zenoh.open`` (:func:`agents.transport.session.zenoh_config`),
    the links to the peers it connects to are up when this is called, so it returns
    at once; it stays as a check. Declaring late did not keep agents out of zenoh
    1.10's start-up deadlock (zenoh issue 2581, zenoh-c 1308), which is the whole
    session's: a thread holding the routing lock blocks inside zenoh
    (``block_in_place``: on the start-conditions mutex, or on a send over a low-latency
    link) while the threads that would let it go on wait for that lock (the
    receiving threads, the acceptor of a new link, the one "net" thread), so an
    agent still hung at its first subscription, or in a liveliness query, now and
    then. What keeps peers out of it is how they open: no gossip, no background
    connects (:data:`agents.transport.session.PEER_RETRY`).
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
        previous = stop_on_signals(stop, (signal.SIGTERM, signal.SIGINT))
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
