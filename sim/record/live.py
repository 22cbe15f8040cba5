"""The live recorder of a networked run: ``python -m sim.record live``, subscribed to ``hetdat/<run>/**``.

``python -m sim.record live --run RUN --connect ENDPOINT --out DIR
[--credentials FILE] [--tls-ca/--tls-cert/--tls-key FILE]`` (:func:`main`,
:func:`live`) subscribes to ``hetdat/<run>/**`` during a networked run and
streams what the agents' telemetry says into ``DIR/recording.rrd`` (in an
authenticated run, as the user ``recorder``, which may only listen), drawn as
:mod:`sim.record.draw` says.

It writes ``DIR/recorder-stats.json`` when it stops (see :func:`live`; that file
and its disk budget: :mod:`sim.record.disk`); it
exits 0 on SIGTERM/SIGINT and when every agent it knows of has reported
``done``, ``diverged``, ``stopped`` or ``error`` (or lost its liveliness
token), 1 when the Zenoh session cannot be opened. It imports rerun, zenoh,
numpy and msgpack only.

When its router goes away the recorder waits for it (its client session
reconnects by itself, :func:`agents.transport.session.zenoh_config`) and goes on
recording: every agent's token vanishes with the router, so a token that went
away counts as an agent gone only once the recorder has had its router for
:attr:`LiveRecorder.LOST_GRACE_S` and the token has not come back. It notes its
own outages, and counts the telemetry samples it recorded, so the launcher can
say how much of the run the recording covers.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from agents.node.endings import stop_on_signals
from agents.transport.session import Security, zenoh_config
from agents.transport.zenoh_transport import LinkWatch
from agents.wire import messages as msg
from agents.wire.results import recorder_key
from router.security import SecurityError, add_security_args, security_from_args
from sim.record import EXIT_BAD_INPUT
from sim.record.disk import DiskBudget, Ending, empty_stats, reason, write_failure, write_json
from sim.record.draw import (
    RRD_NAME,
    Trail,
    close_recording,
    log_agent,
    log_agent_style,
    log_average,
    log_average_style,
    log_scalars,
    log_series_names,
    log_text,
    open_recording,
)
from sim.zenoh_args import add_zenoh_args

if TYPE_CHECKING:
    import rerun as rr

STATS_NAME = "recorder-stats.json"
# Unlike agents.wire.messages.TERMINAL, not "timeout": an agent that timed out is finished once its token is gone.
FINAL_STATES = (msg.DONE, msg.DIVERGED, msg.STOPPED, msg.ERROR)


@dataclass
class _AgentBuffer:
    kind: str = ""
    t: list[float] = field(default_factory=list)
    x: list[tuple[float, ...]] = field(default_factory=list)
    own_err: list[float] = field(default_factory=list)
    theta: list[tuple[float, ...]] = field(default_factory=list)
    err_t: list[float] = field(default_factory=list)
    err: list[float] = field(default_factory=list)
    counters: list[tuple[int, int, int]] = field(default_factory=list)
    status_t: list[float] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    trail: Trail = field(default_factory=Trail)
    last_t: float = 0.0
    last_step: int = -1
    shape: tuple[int, int] | None = None  # (dimension, theta_hat width) of its first telemetry


class LiveRecorder:
    """What the live recorder does with each sample; Zenoh-free, so it can be driven directly.

    Parameters
    ----------
    rec : rerun.RecordingStream
    run : str
        The run id; keys are ``hetdat/<run>/...``.
    expected : int, optional
        Number of agents to wait for before :meth:`finished` can be true.
    clock : callable
        Wall clock, seconds (``time.monotonic``).

    Attributes
    ----------
    telemetry_samples : int
        Telemetry messages recorded, one per agent and step.
    outages : list of (float, float)
        Intervals without a router, seconds since the recorder started (:meth:`on_link`).
    """

    RATE_PERIOD_S = 1.0
    # Each flush is one rerun chunk per entity: rarely enough that chunks hold many rows (decisions.md).
    FLUSH_PERIOD_S = 5.0
    # ... or sooner, once an agent has this many samples waiting (memory, and a long flush stalls the drain).
    MAX_BUFFERED_ROWS = 2_000
    MAX_PENDING_STEPS = 10_000
    # Longer than zenoh takes to re-declare tokens on a new link, and than a token's going precedes its link's.
    LOST_GRACE_S = 1.0

    def __init__(
        self,
        rec: rr.RecordingStream,
        run: str,
        expected: int | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rec, self.run, self.expected, self.clock = rec, run, expected, clock
        self.start = clock()
        self.wall_start = time.time()
        self.agents: dict[int, _AgentBuffer] = {}
        self.alive: set[int] = set()
        self.lost: set[int] = set()
        self._lost_at: dict[int, float] = {}
        self.link_up = True
        self._link_since = self.start
        self.outages: list[tuple[float, float]] = []
        self.telemetry_samples = 0
        self._unflushed_samples = 0  # of telemetry_samples, those not yet flushed (a discard takes them back)
        self.final: dict[int, str] = {}
        self.by_key: dict[str, int] = defaultdict(int)
        self.by_type: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.received = 0
        self._window: dict[tuple[int, str], int] = defaultdict(int)
        self._rates: dict[tuple[int, str], list[tuple[float, float, float]]] = defaultdict(list)
        self._last_rate = self.start
        self._last_flush = self.start
        self._pending: dict[int, dict[int, tuple[float, tuple[float, ...], tuple[float, ...]]]] = {}
        self._avg_t: list[float] = []
        self._avg_r: list[NDArray] = []
        self._avg_trail = Trail()
        self._prefix = f"{msg.KEY_ROOT}/{run}/"
        log_average_style(rec)

    # -- input
    def on_sample(self, key: str, payload: bytes) -> None:
        """One sample received on ``key``: decode, count, buffer."""
        self.received += 1
        self.by_key[key] += 1
        decoded = msg.decode(payload)
        agent, channel = self._parse(key)
        if agent is not None:
            self._window[(agent, channel)] += 1
        if isinstance(decoded, msg.Rejected):
            self.rejected[decoded.reason] += 1
            return
        # Only an agent's own key speaks for it, with that key's message type (as the agents judge it).
        if agent != decoded.sender or channel != msg.channel_of(decoded):  # a batch travels on its states' key
            self.rejected["foreign"] += 1
            return
        if isinstance(decoded, msg.Telemetry):
            # One shape per agent: a telemetry of another dimension would break every later flush.
            shape = (len(decoded.x), len(decoded.theta_hat))
            known = self.agents[agent].shape if agent in self.agents else None
            if {len(decoded.v), len(decoded.r)} != {shape[0]} or (known is not None and shape != known):
                self.rejected["malformed"] += 1
                return
        self.by_type[decoded.TYPE] += 1
        sender = decoded.sender
        buf = self._buffer(sender)
        buf.last_t = max(buf.last_t, decoded.t)
        if isinstance(decoded, msg.Telemetry):
            self._on_telemetry(buf, decoded)
        elif isinstance(decoded, msg.Status):
            buf.status_t.append(decoded.t)
            buf.status.append(f"{decoded.state}: {decoded.detail}" if decoded.detail else decoded.state)
            if decoded.state in FINAL_STATES:
                self.final[sender] = decoded.state

    def on_liveliness(self, key: str, alive: bool) -> None:
        """Take note that the liveliness token ``hetdat/<run>/alive/<id>`` appeared (``alive``) or went away."""
        tail = key.rsplit("/", 1)[-1]
        if not key.startswith(self._prefix) or not tail.isdigit():
            return
        agent = int(tail)
        self._buffer(agent)
        if alive:
            self.alive.add(agent)
            self.lost.discard(agent)
        elif agent in self.alive:
            self.alive.discard(agent)
            self.lost.add(agent)
            self._lost_at[agent] = self.clock()

    def on_link(self, up: bool, at: float | None = None) -> None:
        """Take note that the recorder's session lost its router (``up`` False) or has it again.

        ``at`` is when that happened, on :attr:`clock` (default: now).
        """
        if up == self.link_up:
            return
        now = self.clock() if at is None else at
        if not up:
            self._link_since = now
        else:
            self.outages.append((self._link_since - self.start, now - self.start))
            self._link_since = now
        self.link_up = up

    def _parse(self, key: str) -> tuple[int | None, str]:
        parts = key[len(self._prefix) :].split("/") if key.startswith(self._prefix) else []
        if len(parts) == 3 and parts[0] == "agent" and parts[1].isdigit():
            return int(parts[1]), parts[2]
        return None, ""

    def _buffer(self, agent: int) -> _AgentBuffer:
        if agent not in self.agents:
            self.agents[agent] = _AgentBuffer()
        return self.agents[agent]

    def _on_telemetry(self, buf: _AgentBuffer, m: msg.Telemetry) -> None:
        if buf.shape is None:
            buf.shape = (len(m.x), len(m.theta_hat))
        if not buf.kind:
            buf.kind = m.kind
            rank = sum(1 for other in self.agents.values() if other is not buf and other.kind == m.kind)
            log_agent_style(self.rec, m.sender, m.kind, rank, len(m.theta_hat))
            log_series_names(self.rec, f"network/{m.sender}", ("sent", "received", "dropped"))
            log_series_names(self.rec, f"agent_error/{m.sender}", (f"{m.sender}: own error estimate",))
        if m.step > buf.last_step:
            self.telemetry_samples += 1
            self._unflushed_samples += 1
            buf.last_step = m.step
        buf.t.append(m.t)
        buf.x.append(m.x)
        buf.own_err.append(m.tracking_error)
        buf.theta.append(m.theta_hat)
        buf.counters.append((m.sent, m.received, m.dropped))
        # The true tracking error needs every agent's reference at the same step.
        step = self._pending.setdefault(m.step, {})
        step[m.sender] = (m.t, m.x, m.r)
        if len(step) >= self._n_expected():
            del self._pending[m.step]
            if len({len(x) for _, x, _ in step.values()} | {len(r) for _, _, r in step.values()}) == 1:
                r_avg = np.mean([r for _, _, r in step.values()], axis=0)
                self._avg_t.append(m.t)
                self._avg_r.append(r_avg)
                for sender, (t, x, _) in step.items():
                    self.agents[sender].err_t.append(t)
                    self.agents[sender].err.append(float(np.linalg.norm(np.asarray(x) - r_avg)))
        while len(self._pending) > self.MAX_PENDING_STEPS:
            del self._pending[min(self._pending)]

    def _n_expected(self) -> int:
        return max(self.expected or 0, len(self.alive | self.lost), sum(1 for b in self.agents.values() if b.kind))

    # -- output
    def tick(self, force: bool = False) -> None:
        """Take the message rates and flush buffered samples to rerun, each when its period has passed.

        Samples are flushed every :attr:`FLUSH_PERIOD_S`, or sooner once an agent has
        :attr:`MAX_BUFFERED_ROWS` waiting: rerun makes one chunk of every ``send_columns``,
        so a flush of a few rows per entity makes a recording of mostly chunk headers.
        """
        now = self.clock()
        if force or now - self._last_rate >= self.RATE_PERIOD_S:
            self._take_rates(now)
        if force or now - self._last_flush >= self.FLUSH_PERIOD_S or self._buffered_rows() >= self.MAX_BUFFERED_ROWS:
            self._flush()
            self._last_flush = now

    def discard(self) -> None:
        """Drop what is buffered and not yet flushed (the recording must not grow any more)."""
        for buf in self.agents.values():
            buf.t, buf.x, buf.own_err, buf.theta, buf.counters = [], [], [], [], []
            buf.err_t, buf.err, buf.status_t, buf.status = [], [], [], []
        self._avg_t, self._avg_r = [], []
        self._rates.clear()
        self.telemetry_samples -= self._unflushed_samples  # they are not in the recording
        self._unflushed_samples = 0

    def _buffered_rows(self) -> int:
        return max((len(b.t) + len(b.err_t) for b in self.agents.values()), default=0)

    def _flush(self) -> None:
        self._unflushed_samples = 0
        for agent, buf in sorted(self.agents.items()):
            if buf.t:
                widths = {len(th) for th in buf.theta}
                theta = np.asarray(buf.theta, dtype=np.float64) if widths != {0} and len(widths) == 1 else None
                # One trail row per flush: a row is the whole path so far (up to TRAIL_POINTS points).
                log_agent(self.rec, agent, buf.t, np.asarray(buf.x), None, theta, buf.trail, len(buf.t))
                log_scalars(self.rec, f"agent_error/{agent}", buf.t, buf.own_err)
                log_scalars(self.rec, f"network/{agent}", buf.t, np.asarray(buf.counters, dtype=np.float64))
                buf.t, buf.x, buf.own_err, buf.theta, buf.counters = [], [], [], [], []
            if buf.err_t:
                log_scalars(self.rec, f"tracking_error/{agent}", buf.err_t, buf.err)
                buf.err_t, buf.err = [], []
            if buf.status:
                log_text(self.rec, f"status/{agent}", buf.status_t, buf.status)
                buf.status_t, buf.status = [], []
        if self._avg_t:
            log_average(self.rec, self._avg_t, np.asarray(self._avg_r), self._avg_trail, len(self._avg_t))
            self._avg_t, self._avg_r = [], []
        for (agent, channel), rows in sorted(self._rates.items()):
            if rows:
                t, wall, rate = (list(c) for c in zip(*rows, strict=True))
                log_scalars(self.rec, f"messages/{agent}/{channel}", t, rate, wall=wall)
        self._rates.clear()

    def _take_rates(self, now: float) -> None:
        """Messages per second on each key since the last look, buffered for the next flush."""
        elapsed = max(now - self._last_rate, 1e-9)
        wall = now - self.start
        for (agent, channel), count in sorted(self._window.items()):
            t = self.agents[agent].last_t if agent in self.agents else 0.0
            self._rates[(agent, channel)].append((t, wall, count / elapsed))
            self._window[(agent, channel)] = 0
        self._last_rate = now

    # -- state
    def known(self) -> set[int]:
        """Return the agent ids seen so far (liveliness tokens, any decoded message)."""
        return set(self.agents)

    def finished(self) -> bool:
        """Every known agent (at least ``expected`` of them, at least one) is done, in error or gone."""
        known = self.known()
        if not known or len(known) < (self.expected or 0):
            return False
        return known <= (set(self.final) | self._gone())

    def _gone(self) -> set[int]:
        """The agents whose tokens went away and stayed away while the recorder had its router."""
        if not self.lost or not self.link_up:
            return set()
        now = self.clock()
        if now - self._link_since < self.LOST_GRACE_S:
            return set()
        return {a for a in self.lost if now - self._lost_at.get(a, -math.inf) >= self.LOST_GRACE_S}

    def stats(self, stopped_by: str) -> dict[str, Any]:
        """Return the summary written to ``recorder-stats.json``."""
        return {
            "run": self.run,
            "stopped_by": stopped_by,
            "received": self.received,
            "rejected_total": sum(self.rejected.values()),
            "rejected": dict(self.rejected),
            "by_type": dict(self.by_type),
            "by_key": dict(sorted(self.by_key.items())),
            "agents": sorted(self.known()),
            "final": {str(k): v for k, v in sorted(self.final.items())},
            "lost": sorted(self.lost),
            "wall_time_s": round(self.clock() - self.start, 3),
            "wall_start": self.wall_start,
            "telemetry_samples": self.telemetry_samples,
            "router_outages": [[round(a, 3), None if b is None else round(b, 3)] for a, b in self._outages_now()],
            "rrd": RRD_NAME,
        }

    def _outages_now(self) -> list[tuple[float, float | None]]:
        ongoing = [] if self.link_up else [(self._link_since - self.start, None)]
        return [*self.outages, *ongoing]  # type: ignore[list-item]


@dataclass(frozen=True)
class LiveSettings:
    """What the live recorder needs.

    Parameters
    ----------
    run : str
        Run id: the recorder subscribes to ``hetdat/<run>/**``.
    connect : tuple of str
        Zenoh endpoints to connect to, e.g. ``("tcp/127.0.0.1:7447",)``.
    out : Path
        Folder for ``recording.rrd`` and ``recorder-stats.json`` (created).
    expected : int, optional
        Number of agents; when given, "all done" needs at least that many.
    mode : {"client", "peer"}
        Zenoh session mode.
    security : agents.transport.session.Security, optional
        Its credentials (``--credentials``, ``--tls-*``), in an authenticated run.
    max_bytes : int
        The recording's size budget: at this size the recorder stops recording.
    reserve_bytes : int
        Free disk space kept for the run's results: with less left, it stops too.
    """

    run: str
    connect: tuple[str, ...]
    out: Path
    expected: int | None = None
    mode: str = "client"
    security: Security | None = None
    max_bytes: int = 1 << 30
    reserve_bytes: int = 256 << 20


def recorder_token_key(run: str) -> str:
    """Return the key of the token the live recorder holds once subscribed: ``hetdat/<run>/recorder/alive``.

    Agents started with ``--await-recorder`` wait for it at their start barrier
    (:func:`agents.wire.results.recorder_key`, the same key).
    """
    return recorder_key(run)


def live(settings: LiveSettings, stop: threading.Event | None = None) -> int:
    """Record a networked run until stopped; write ``recording.rrd`` and ``recorder-stats.json``.

    Stops when ``stop`` is set (the command line sets it on SIGTERM/SIGINT) or
    when :meth:`LiveRecorder.finished`. Once subscribed it declares the
    liveliness token :func:`recorder_token_key`: a launcher that waits for it
    before starting the agents loses no message (samples queue while rerun is
    imported); a publisher's matching status is no substitute (it can turn true
    before the recorder has subscribed).

    The disk budget (:class:`sim.record.disk.DiskBudget`) is honoured from the first byte: with
    less free space than the reserve at the start, no recording is opened (only the
    statistics are written), and once it is exceeded nothing more is flushed.

    ``recorder-stats.json`` is a JSON object (see :meth:`LiveRecorder.stats`):
    ``run``, ``stopped_by`` ("signal", "all-done", "disk-budget", "write-error" (no file could be
    opened) or "error"), ``received``,
    ``rejected_total``, ``rejected`` (by reason), ``by_type``, ``by_key``,
    ``agents``, ``final`` (id -> its last state: "done", "diverged", "stopped" or "error"), ``lost``, ``wall_time_s``,
    ``wall_start`` (``time.time()`` at its start), ``telemetry_samples`` (one per agent and step),
    ``router_outages`` (``[start, end]`` seconds since its start, end null if it never came back),
    ``rrd`` (null when no recording was opened); ``budget`` (why) when it stopped at its disk budget
    (``stopped_by`` "disk-budget"); ``write_errors``, a list of ``{who, what, errno, error}`` (who is
    "recorder", what the file, errno its name such as "ENOSPC") when the recording could not be written;
    and ``error`` when the session could not be opened.

    Returns
    -------
    int
        0 when stopped or finished (a recording it could not write included: the stats say why), 1 when
        the Zenoh session could not be opened or the folder cannot be created.
    """
    import zenoh

    stop = stop if stop is not None else threading.Event()
    out = Path(settings.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"hetdat recorder: cannot create {out} ({reason(exc.errno, exc.strerror)})", file=sys.stderr)
        return 1
    disk = DiskBudget(out / RRD_NAME, settings.max_bytes, settings.reserve_bytes)
    note = disk.exceeded(time.monotonic())
    if note is not None:
        # Not one byte of recording when the disk is already below the reserve kept for the results.
        print(f"hetdat recorder: not recording: {note}", file=sys.stderr, flush=True)
        write_json(out / STATS_NAME, {**empty_stats(settings.run, "disk-budget"), "budget": note, "rrd": None})
        return 0
    key = f"{msg.KEY_ROOT}/{settings.run}/**"
    alive_keys = f"{msg.KEY_ROOT}/{settings.run}/alive/*"
    try:
        # The ordinary transport, with its transmit queue: a recorder that falls behind
        # should not push back on the routing of the agents' messages sooner than it must.
        conf = zenoh_config(settings.mode, settings.connect, lowlatency=False, security=settings.security)
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"hetdat recorder: cannot open a Zenoh session to {', '.join(settings.connect)}: {exc}", file=sys.stderr)
        write_json(out / STATS_NAME, {"run": settings.run, "stopped_by": "error", "error": str(exc)})
        return 1
    # Subscribe first: samples queue in the FIFO while rerun is imported and the file opened.
    with (
        session,
        session.declare_subscriber(key, zenoh.handlers.FifoChannel(1 << 16)) as sub,
        session.liveliness().declare_subscriber(alive_keys, zenoh.handlers.FifoChannel(1024), history=True) as lsub,
        session.liveliness().declare_token(recorder_token_key(settings.run)),
    ):
        link = LinkWatch(session, clock=time.monotonic)  # LiveRecorder's clock
        try:
            rec = open_recording(out / RRD_NAME, live=True)
        except RuntimeError as exc:  # rerun's file sink could not create the file
            link.close()
            failed = write_failure(out / RRD_NAME, exc)
            print(f"hetdat recorder: cannot write {out / RRD_NAME}: {failed['error']}", file=sys.stderr, flush=True)
            stats = {**empty_stats(settings.run, "write-error"), "write_errors": [failed], "rrd": None}
            write_json(out / STATS_NAME, stats)
            return 0
        recorder = LiveRecorder(rec, settings.run, settings.expected)
        ending = Ending()
        print(f"hetdat recorder: subscribed to {key}, writing {out / RRD_NAME}", file=sys.stderr, flush=True)
        write_errors: list[dict[str, Any]] = []
        try:
            _record_until_stopped(sub, lsub, recorder, link, disk, settings.connect, stop, ending)
        finally:
            link.close()
            if ending.stopped_by == "disk-budget":
                recorder.discard()  # over the budget: nothing more goes to the disk (bar rerun's footer)
            try:
                recorder.tick(force=True)
                close_recording(rec)
            except RuntimeError as exc:  # rerun's file writer stopped: the disk is full, or the file went
                write_errors.append(write_failure(out / RRD_NAME, exc))
                print(f"hetdat recorder: {RRD_NAME} is incomplete: {write_errors[-1]['error']}", file=sys.stderr)
            stats = recorder.stats(ending.stopped_by)
            if ending.budget_note is not None:
                stats["budget"] = ending.budget_note
            if write_errors:
                stats["write_errors"] = write_errors
            write_json(out / STATS_NAME, stats)
    return 0


def _record_until_stopped(
    sub: Any,
    lsub: Any,
    recorder: LiveRecorder,
    link: LinkWatch,
    disk: DiskBudget,
    connect: Sequence[str],
    stop: threading.Event,
    ending: Ending,
) -> None:
    """Feed the samples and tokens to ``recorder`` until stopped, noting in ``ending`` why it stopped.

    What is still queued is drained for at most half a second after.
    """
    while not stop.is_set():
        _follow_link(link, recorder, connect)
        got = _drain(sub, lsub, recorder, budget=10_000)
        # The budget before the flush: once it is exceeded, nothing more is written.
        ending.budget_note = disk.exceeded(time.monotonic())
        if ending.budget_note is not None:
            ending.stopped_by = "disk-budget"
            print(f"hetdat recorder: stopped recording: {ending.budget_note}", file=sys.stderr, flush=True)
            break
        recorder.tick()
        if recorder.finished():
            ending.stopped_by = "all-done"
            break
        if not got:
            stop.wait(0.01)
    deadline = time.monotonic() + 0.5
    while _drain(sub, lsub, recorder, budget=10_000) and time.monotonic() < deadline:
        pass


def _follow_link(link: LinkWatch, recorder: LiveRecorder, connect: Sequence[str]) -> None:
    """Pass the link's new outages on to the recorder (each at the time the link saw it); say so on stderr.

    An outage that began and ended between two looks is passed on too.
    """
    where = ", ".join(connect)
    for a, b in link.outages()[len(recorder.outages) :]:
        if recorder.link_up:
            recorder.on_link(False, at=a)
            print(f"hetdat recorder: lost {where}; waiting for it", file=sys.stderr, flush=True)
        if math.isfinite(b):
            recorder.on_link(True, at=b)
            print(f"hetdat recorder: {where} is back after {b - a:.2f} s; recording on", file=sys.stderr, flush=True)


def _drain(sub: Any, lsub: Any, recorder: LiveRecorder, budget: int) -> int:
    import zenoh

    n = 0
    while n < budget:
        live_sample = lsub.try_recv()
        if live_sample is None:
            break
        recorder.on_liveliness(str(live_sample.key_expr), live_sample.kind == zenoh.SampleKind.PUT)
        n += 1
    while n < budget:
        sample = sub.try_recv()
        if sample is None:
            break
        recorder.on_sample(str(sample.key_expr), sample.payload.to_bytes())
        n += 1
    return n


def build_parser() -> argparse.ArgumentParser:
    """Build the recorder's own command line: ``python -m sim.record live ...``."""
    parser = argparse.ArgumentParser(prog="python -m sim.record", description="rerun recorder of a networked run")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("live", help="record hetdat/<run>/** from a Zenoh network into OUT/recording.rrd")
    p.add_argument("--run", required=True, help="run id: keys are hetdat/<run>/...")
    add_zenoh_args(
        p, ("connect",), required=True, connect_help="router or peer endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)"
    )
    p.add_argument("--out", required=True, help="folder for recording.rrd and recorder-stats.json")
    p.add_argument("--agents", type=int, default=None, help="number of agents to wait for before stopping on 'done'")
    add_zenoh_args(p, ("mode",))
    p.add_argument(
        "--max-mb", type=float, default=1024.0, help="stop recording once recording.rrd is this large (default 1024)"
    )
    p.add_argument(
        "--reserve-mb",
        type=float,
        default=256.0,
        help="stop recording once the disk has less than this free, kept for the results (default 256)",
    )
    add_security_args(p, credentials=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sim.record``; SIGTERM and SIGINT stop the recorder cleanly."""
    args = build_parser().parse_args(argv)
    stop = threading.Event()
    try:
        security = security_from_args(args)
    except SecurityError as exc:
        print(f"hetdat recorder: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    previous = stop_on_signals(stop, (signal.SIGTERM, signal.SIGINT))  # once: a second signal cannot deadlock set()
    try:
        settings = LiveSettings(
            args.run,
            tuple(args.connect),
            Path(args.out),
            args.agents,
            args.mode,
            security,
            max_bytes=int(args.max_mb * 1e6),
            reserve_bytes=int(args.reserve_mb * 1e6),
        )
        return live(settings, stop)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


if __name__ == "__main__":
    sys.exit(main())
