"""Rerun recordings of a run: after the fact, live over Zenoh, and opening them.

Three entry points, one set of logging functions:

- ``hetdat record DIR`` (:func:`record_command`) turns ``DIR/trajectory.npz``
  into ``DIR/recording.rrd``;
- ``python -m sim.record live --run RUN --connect ENDPOINT --out DIR
  [--credentials FILE] [--tls-ca/--tls-cert/--tls-key FILE]``
  (:func:`main`, :func:`live`) subscribes to ``hetdat/<run>/**`` during a
  networked run and streams what the agents' telemetry says into
  ``DIR/recording.rrd`` (in an authenticated run, as the user ``recorder``,
  which may only listen);
- ``hetdat view DIR`` (:func:`view_command`) opens the recording in the rerun
  viewer, or says how to when there is no display.

Both writers call :func:`log_agent`, :func:`log_average` and
:func:`log_scalars` on arrays (the live path on the few rows it buffered since
its last flush), so the two recordings have the same entities:

``world/agents/<id>``
    The agent's position, a 2-D point coloured by kind (single red, double
    blue, Euler-Lagrange green, as in the paper); the first two components of
    x (p = 1 is padded with 0). Rerun's 2-D views draw y downwards.
``world/trails/<id>``, ``world/trails/average``
    The path so far as a line strip, decimated to at most
    :data:`TRAIL_POINTS` points (the stride doubles as the path grows).
``world/average``
    The average of the references, r_avg(t).
``tracking_error/<id>``
    ``|x_i - r_avg|`` (Euclidean norm over the p components); live, computed
    by the recorder once every agent's telemetry of a step is in.
``theta_hat/<id>``
    The components of an Euler-Lagrange agent's parameter estimate.
``messages/<id>/<channel>`` (live only)
    Messages per second of wall time received on ``hetdat/<run>/agent/<id>/<channel>``.
``agent_error/<id>`` (live only)
    The agent's own view of its error, as its telemetry says (``|x_i - p_i|``
    under Algorithm 2, ``|e_i|`` under Algorithm 1).
``network/<id>`` (live only)
    The agent's own counters from its telemetry: sent, received, dropped.
``status/<id>`` (live only)
    The agent's status messages as text.

The timeline is ``sim_time`` (a duration, in seconds of simulation time); live
rates also carry ``wall_time`` (seconds since the recorder started).

The live recorder writes ``DIR/recorder-stats.json`` when it stops (see
:func:`live`); it exits 0 on SIGTERM/SIGINT and when every agent it knows of
has reported ``done``, ``diverged``, ``stopped`` or ``error`` (or lost its
liveliness token), 1 when the
Zenoh session cannot be opened. It imports rerun, zenoh, numpy and msgpack
only.

When its router goes away the recorder waits for it (its client session
reconnects by itself, :func:`agents.transport.zenoh_config`) and goes on
recording: every agent's token vanishes with the router, so a token that went
away counts as an agent gone only once the recorder has had its router for
:attr:`LiveRecorder.LOST_GRACE_S` and the token has not come back. It notes its
own outages, and counts the telemetry samples it recorded, so the launcher can
say how much of the run the recording covers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents import messages as msg
from agents.atomic import atomic_path, write_atomic
from agents.transport import LinkWatch, Security, zenoh_config
from router.security import SecurityError, add_security_args, security_from_args

if TYPE_CHECKING:
    import rerun as rr

RRD_NAME = "recording.rrd"
STATS_NAME = "recorder-stats.json"
TRAJECTORY_NAME = "trajectory.npz"
APPLICATION_ID = "hetdat"
TIMELINE = "sim_time"
WALL_TIMELINE = "wall_time"
TRAIL_POINTS = 256
MAX_TRAIL_ROWS = 2000
KIND_COLORS: dict[str, tuple[int, int, int]] = {
    "single": (220, 50, 47),
    "double": (38, 110, 230),
    "euler-lagrange": (40, 170, 70),
}
UNKNOWN_COLOR = (150, 150, 150)
AVERAGE_COLOR = (240, 190, 20)
EXIT_BAD_INPUT = 2
FINAL_STATES = ("done", "diverged", "stopped", "error")


# --------------------------------------------------------------------------- shared logging
def open_recording(path: str | Path, *, live: bool = False, recording_id: str | None = None) -> rr.RecordingStream:
    """Open a recording stream that writes to the file ``path`` (no viewer, no global state).

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` file, created or truncated.
    live : bool
        Whether to lay out the message-rate plot as well (the live recorder).
    recording_id : str, optional
        Rerun's recording id; a fresh one by default.
    """
    import rerun as rr

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    rec.save(str(path), default_blueprint=_blueprint(live))
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush everything logged to ``rec`` and close its file (with rerun's footer)."""
    rec.flush()
    rec.disconnect()


def _blueprint(live: bool) -> Any:
    import rerun.blueprint as rrb

    plots = [
        rrb.TimeSeriesView(origin="tracking_error", name="tracking error |x_i - r_avg|"),
        rrb.TimeSeriesView(origin="theta_hat", name="theta_hat"),
    ]
    if live:
        plots.append(rrb.TimeSeriesView(origin="agent_error", name="agents' own error estimates"))
        plots.append(rrb.TimeSeriesView(origin="messages", name="messages / s (wall time)"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="world", name="positions"),
            rrb.Vertical(*plots),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def kind_color(kind: str, shade: int = 0) -> tuple[int, int, int]:
    """Return the paper's colour of an agent kind, lightened a little for the ``shade``-th agent of that kind."""
    base = KIND_COLORS.get(kind, UNKNOWN_COLOR)
    f = 0.35 * (1.0 - 0.6**shade)
    return tuple(int(round(c + (255 - c) * f)) for c in base)  # type: ignore[return-value]


def plane(x: ArrayLike) -> NDArray[np.float32]:
    """Return the first two components of positions ``(..., p)`` as ``(..., 2)`` (p = 1 padded with 0)."""
    a = np.asarray(x, dtype=np.float32)
    if a.shape[-1] >= 2:
        return np.ascontiguousarray(a[..., :2])
    return np.concatenate([a, np.zeros_like(a)], axis=-1)


class Trail:
    """The path of a moving point so far, decimated to at most ``max_points`` points.

    Every ``stride``-th sample is kept; when more than ``max_points`` are kept,
    every other one is dropped and the stride doubles, so the kept points stay
    evenly spaced in time and the cost of a push is bounded.

    Parameters
    ----------
    max_points : int
        Bound on the points kept (the current point is appended to each strip).
    """

    def __init__(self, max_points: int = TRAIL_POINTS) -> None:
        self.max_points = max(2, int(max_points))
        self._kept: list[NDArray] = []
        self._stride = 1
        self._count = 0

    def push(self, xy: NDArray) -> NDArray[np.float32]:
        """Add one sample, shape (2,); return the trail ending at it, shape (m, 2)."""
        kept = self._count % self._stride == 0
        if kept:
            self._kept.append(xy)
            if len(self._kept) > self.max_points:
                self._kept = self._kept[::2]
                self._stride *= 2
                kept = self._kept[-1] is xy
        self._count += 1
        return np.asarray(self._kept if kept else [*self._kept, xy], dtype=np.float32)

    def __len__(self) -> int:
        """Count the samples pushed so far."""
        return self._count


def _index(t: ArrayLike) -> list[Any]:
    import rerun as rr

    return [rr.TimeColumn(TIMELINE, duration=np.asarray(t, dtype=np.float64))]


def log_agent_style(rec: rr.RecordingStream, agent_id: int | str, kind: str, shade: int = 0, n_theta: int = 0) -> None:
    """Log the static appearance of one agent: colour, size and label of its point, trail and series.

    Parameters
    ----------
    rec : rerun.RecordingStream
    agent_id : int or str
    kind : {"single", "double", "euler-lagrange"}
        Unknown kinds are drawn grey.
    shade : int
        Rank of the agent among the agents of its kind (lightens the colour).
    n_theta : int
        Number of theta_hat components (0: no theta_hat series).
    """
    import rerun as rr

    color = kind_color(kind, shade)
    label = f"{agent_id} ({kind})"
    rec.log(
        f"world/agents/{agent_id}",
        rr.Points2D.from_fields(colors=[color], radii=rr.components.Radius.ui_points(6.0), labels=[str(agent_id)]),
        static=True,
    )
    rec.log(
        f"world/trails/{agent_id}",
        rr.LineStrips2D.from_fields(colors=[color], radii=rr.components.Radius.ui_points(1.2)),
        static=True,
    )
    rec.log(f"tracking_error/{agent_id}", rr.SeriesLines(colors=[color], names=[label]), static=True)
    if n_theta > 0:
        shades = [kind_color(kind, shade + j) for j in range(n_theta)]
        names = [f"{agent_id}: theta_hat[{j + 1}]" for j in range(n_theta)]
        rec.log(f"theta_hat/{agent_id}", rr.SeriesLines(colors=shades, names=names), static=True)


def log_average_style(rec: rr.RecordingStream) -> None:
    """Log the static appearance of the average of the references."""
    import rerun as rr

    rec.log(
        "world/average",
        rr.Points2D.from_fields(colors=[AVERAGE_COLOR], radii=rr.components.Radius.ui_points(5.0), labels=["r_avg"]),
        static=True,
    )
    rec.log(
        "world/trails/average",
        rr.LineStrips2D.from_fields(colors=[AVERAGE_COLOR], radii=rr.components.Radius.ui_points(1.5)),
        static=True,
    )


def _log_point_and_trail(
    rec: rr.RecordingStream, point_path: str, trail_path: str, t: NDArray, xy: NDArray, trail: Trail, trail_every: int
) -> None:
    import rerun as rr

    rec.send_columns(point_path, indexes=_index(t), columns=rr.Points2D.columns(positions=xy))
    rows: list[int] = []
    strips: list[NDArray] = []
    for k in range(len(t)):
        strip = trail.push(xy[k])
        if k % trail_every == 0 or k == len(t) - 1:
            rows.append(k)
            strips.append(strip)
    if rows:
        rec.send_columns(
            trail_path,
            indexes=_index(t[rows]),
            columns=rr.LineStrips2D.columns(strips=strips).partition([1] * len(rows)),
        )


def log_agent(
    rec: rr.RecordingStream,
    agent_id: int | str,
    t: ArrayLike,
    x: ArrayLike,
    tracking_error: ArrayLike | None,
    theta_hat: ArrayLike | None,
    trail: Trail,
    trail_every: int = 1,
) -> None:
    """Log S samples of one agent, columnar (one call to rerun per entity).

    Parameters
    ----------
    rec : rerun.RecordingStream
    agent_id : int or str
    t : array_like, shape (S,)
        Simulation times, seconds.
    x : array_like, shape (S, p)
        Positions.
    tracking_error : array_like, shape (S,), or None
        ``|x_i - r_avg|``; None logs none (the live recorder logs it once a
        step's references are all in, with :func:`log_scalars`).
    theta_hat : array_like, shape (S, n) or None
        Parameter estimate; None or n = 0 for agents that have none.
    trail : Trail
        The agent's trail so far; the S samples are pushed onto it.
    trail_every : int
        Log the trail at every ``trail_every``-th sample only (and the last).
    """
    t = np.asarray(t, dtype=np.float64)
    if t.size == 0:
        return
    _log_point_and_trail(
        rec, f"world/agents/{agent_id}", f"world/trails/{agent_id}", t, plane(x), trail, max(1, trail_every)
    )
    if tracking_error is not None:
        log_scalars(rec, f"tracking_error/{agent_id}", t, tracking_error)
    if theta_hat is not None:
        th = np.asarray(theta_hat, dtype=np.float64)
        if th.ndim == 2 and th.shape[1] > 0:
            log_scalars(rec, f"theta_hat/{agent_id}", t, th)


def log_average(rec: rr.RecordingStream, t: ArrayLike, r_avg: ArrayLike, trail: Trail, trail_every: int = 1) -> None:
    """Log S samples of the average of the references, r_avg, shape (S, p); see :func:`log_agent`."""
    t = np.asarray(t, dtype=np.float64)
    if t.size:
        _log_point_and_trail(rec, "world/average", "world/trails/average", t, plane(r_avg), trail, max(1, trail_every))


def log_scalars(
    rec: rr.RecordingStream,
    path: str,
    t: ArrayLike,
    values: ArrayLike,
    wall: ArrayLike | None = None,
) -> None:
    """Log a time series: values (S,) or (S, k) at simulation times t (S,), optionally also on ``wall_time``."""
    import rerun as rr

    idx = _index(t)
    if wall is not None:
        idx.append(rr.TimeColumn(WALL_TIMELINE, duration=np.asarray(wall, dtype=np.float64)))
    rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))


def log_series_names(rec: rr.RecordingStream, path: str, names: Sequence[str]) -> None:
    """Name the k series of the time series at ``path`` (static)."""
    import rerun as rr

    rec.log(path, rr.SeriesLines(names=list(names)), static=True)


def log_text(rec: rr.RecordingStream, path: str, t: ArrayLike, texts: Sequence[str], level: str = "INFO") -> None:
    """Log text lines (S of them) at simulation times t (S,)."""
    import rerun as rr

    rec.send_columns(path, indexes=_index(t), columns=rr.TextLog.columns(text=list(texts), level=[level] * len(texts)))


# --------------------------------------------------------------------------- after the fact
def record_arrays(
    path: str | Path,
    t: ArrayLike,
    x: ArrayLike,
    r_avg: ArrayLike,
    ids: Sequence[int],
    kinds: Sequence[str],
    theta_hat: ArrayLike | None = None,
) -> None:
    """Write a recording of a finished run.

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` file to write.
    t : array_like, shape (S,)
    x : array_like, shape (S, N, p)
    r_avg : array_like, shape (S, p)
    ids : sequence of int, length N
    kinds : sequence of str, length N
    theta_hat : array_like, shape (S, N, n), optional
        NaN-padded; the columns that are NaN throughout are not logged.
    """
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    r_avg = np.asarray(r_avg, dtype=np.float64)
    th_all = None if theta_hat is None else np.asarray(theta_hat, dtype=np.float64)
    every = max(1, math.ceil(len(t) / MAX_TRAIL_ROWS))
    err = np.linalg.norm(x - r_avg[:, None, :], axis=-1)
    rec = open_recording(path)
    try:
        log_average_style(rec)
        log_average(rec, t, r_avg, Trail(), every)
        rank: dict[str, int] = defaultdict(int)
        for i, (agent_id, kind) in enumerate(zip(ids, kinds, strict=True)):
            th = None
            if th_all is not None and th_all.ndim == 3:
                cols = ~np.all(np.isnan(th_all[:, i, :]), axis=0)
                th = th_all[:, i, cols]
            log_agent_style(rec, int(agent_id), str(kind), rank[str(kind)], 0 if th is None else th.shape[1])
            rank[str(kind)] += 1
            log_agent(rec, int(agent_id), t, x[:, i, :], err[:, i], th, Trail(), every)
    finally:
        close_recording(rec)


def record_command(args: argparse.Namespace) -> int:
    """``hetdat record DIR``: write ``DIR/recording.rrd`` from ``DIR/trajectory.npz``."""
    run_dir = Path(args.dir)
    src = run_dir / TRAJECTORY_NAME
    if not src.is_file():
        print(f"hetdat record: {src} not found; make one with `hetdat sim SCENARIO --out {run_dir}`", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        with np.load(src, allow_pickle=False) as data:
            arrays = {k: data[k] for k in ("t", "x", "r_avg", "ids", "kinds")}
            theta_hat = data["theta_hat"] if "theta_hat" in data.files else None
    except (OSError, ValueError, KeyError) as exc:
        print(f"hetdat record: {src}: not a trajectory file ({exc})", file=sys.stderr)
        return EXIT_BAD_INPUT
    x = arrays["x"]
    if x.ndim != 3 or arrays["t"].shape != x.shape[:1] or arrays["r_avg"].shape != (x.shape[0], x.shape[2]):
        print(f"hetdat record: {src}: t, x, r_avg have inconsistent shapes", file=sys.stderr)
        return EXIT_BAD_INPUT
    start = time.perf_counter()
    out = run_dir / RRD_NAME
    with atomic_path(out) as tmp:
        record_arrays(
            tmp, arrays["t"], x, arrays["r_avg"], arrays["ids"].tolist(), [str(k) for k in arrays["kinds"]], theta_hat
        )
    n_samples, n_agents = x.shape[:2]
    print(
        f"wrote {out} ({n_agents} agents, {n_samples} samples, {out.stat().st_size / 1e6:.1f} MB, "
        f"{time.perf_counter() - start:.1f} s); open it with `hetdat view {run_dir}`"
    )
    return 0


# --------------------------------------------------------------------------- view
def has_display() -> bool:
    """Whether a viewer window can be opened: always off Linux; on Linux, DISPLAY or WAYLAND_DISPLAY is set."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view_command(args: argparse.Namespace, spawn: Callable[[list[str]], int] | None = None) -> int:
    """``hetdat view DIR``: open ``DIR/recording.rrd`` in the rerun viewer (blocks until it closes).

    Without a display, prints where the file is and how to open it elsewhere, and returns 0.

    Parameters
    ----------
    args : argparse.Namespace
        With ``dir``.
    spawn : callable, optional
        Runs the viewer command line and returns its exit code (``subprocess.call`` by default).
    """
    path = Path(args.dir) / RRD_NAME
    if not path.is_file():
        print(f"hetdat view: {path} not found; make it with `hetdat record {args.dir}`", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not has_display():
        print(
            f"hetdat view: no display (DISPLAY and WAYLAND_DISPLAY unset); the recording is {path} - on a machine "
            f"with a display, open it with `rerun {path}` (rerun-sdk 0.41: pip install 'rerun-sdk==0.41.*')"
        )
        return 0
    run = spawn if spawn is not None else subprocess.call
    return int(run([sys.executable, "-m", "rerun", str(path)]))


# --------------------------------------------------------------------------- live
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
    FLUSH_PERIOD_S = 0.25
    MAX_PENDING_STEPS = 10_000
    # Longer than zenoh takes to re-declare tokens on a new link (tens of ms on loopback), and than the
    # few ms between a token's going and the link's going, in either order, when a router dies.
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
        self.final: dict[int, str] = {}
        self.by_key: dict[str, int] = defaultdict(int)
        self.by_type: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.received = 0
        self._window: dict[tuple[int, str], int] = defaultdict(int)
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
        if agent != decoded.sender or channel != decoded.TYPE:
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
        """Flush buffered samples to rerun and log message rates when their periods have passed."""
        now = self.clock()
        if force or now - self._last_flush >= self.FLUSH_PERIOD_S:
            self._flush()
            self._last_flush = now
        if force or now - self._last_rate >= self.RATE_PERIOD_S:
            self._log_rates(now)

    def _flush(self) -> None:
        for agent, buf in sorted(self.agents.items()):
            if buf.t:
                widths = {len(th) for th in buf.theta}
                theta = np.asarray(buf.theta, dtype=np.float64) if widths != {0} and len(widths) == 1 else None
                log_agent(self.rec, agent, buf.t, np.asarray(buf.x), None, theta, buf.trail)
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
            log_average(self.rec, self._avg_t, np.asarray(self._avg_r), self._avg_trail)
            self._avg_t, self._avg_r = [], []

    def _log_rates(self, now: float) -> None:
        elapsed = max(now - self._last_rate, 1e-9)
        wall = now - self.start
        for (agent, channel), count in sorted(self._window.items()):
            t = self.agents[agent].last_t if agent in self.agents else 0.0
            log_scalars(self.rec, f"messages/{agent}/{channel}", [t], [count / elapsed], wall=[wall])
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
    security : agents.transport.Security, optional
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


@dataclass
class DiskBudget:
    """When a recording must stop: its file at its size budget, or the disk near too full for the results.

    Looked at every ``period_s`` (a ``stat`` and a ``statvfs``); the file is the
    recording as flushed so far, so it may overshoot by what rerun buffers (a
    fraction of a second of samples).
    """

    path: Path
    max_bytes: int
    reserve_bytes: int
    period_s: float = 0.5
    _next: float = 0.0

    def exceeded(self, now: float) -> str | None:
        """Why the recording must stop now, or None."""
        if now < self._next:
            return None
        self._next = now + self.period_s
        try:
            size = self.path.stat().st_size if self.path.exists() else 0
            free = shutil.disk_usage(self.path.parent).free
        except OSError as exc:
            return f"cannot check {self.path} ({exc.strerror or exc})"
        if size >= self.max_bytes:
            return f"{self.path.name} reached its budget of {self.max_bytes / 1e6:.3g} MB"
        if free <= self.reserve_bytes:
            return (
                f"{free / 1e6:.0f} MB left on the disk of {self.path.parent}, less than the "
                f"{self.reserve_bytes / 1e6:.0f} MB kept for the run's results"
            )
        return None


def recorder_token_key(run: str) -> str:
    """Return the key of the token the live recorder holds once subscribed: ``hetdat/<run>/recorder/alive``."""
    return f"{msg.KEY_ROOT}/{run}/recorder/alive"


def live(settings: LiveSettings, stop: threading.Event | None = None) -> int:
    """Record a networked run until stopped; write ``recording.rrd`` and ``recorder-stats.json``.

    Stops when ``stop`` is set (the command line sets it on SIGTERM/SIGINT) or
    when :meth:`LiveRecorder.finished`. Once subscribed it declares the
    liveliness token :func:`recorder_token_key`: a launcher that waits for it
    before starting the agents loses no message (samples queue while rerun is
    imported). A publisher's matching status is no substitute: it turned true
    before the recorder had subscribed in our tests.

    ``recorder-stats.json`` is a JSON object (see :meth:`LiveRecorder.stats`):
    ``run``, ``stopped_by`` ("signal", "all-done" or "error"), ``received``,
    ``rejected_total``, ``rejected`` (by reason), ``by_type``, ``by_key``,
    ``agents``, ``final`` (id -> its last state: "done", "diverged", "stopped" or "error"), ``lost``, ``wall_time_s``,
    ``wall_start`` (``time.time()`` at its start), ``telemetry_samples`` (one per agent and step),
    ``router_outages`` (``[start, end]`` seconds since its start, end null if it never came back),
    ``rrd``; ``budget`` (why) when it stopped at its disk budget (``stopped_by`` "disk-budget",
    :class:`DiskBudget`); and ``error`` when the session could not be opened.

    Returns
    -------
    int
        0 when stopped or finished, 1 when the Zenoh session could not be opened.
    """
    import zenoh

    stop = stop if stop is not None else threading.Event()
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    key = f"{msg.KEY_ROOT}/{settings.run}/**"
    alive_keys = f"{msg.KEY_ROOT}/{settings.run}/alive/*"
    stopped_by = "signal"
    try:
        # The ordinary transport, with its transmit queue: a recorder that falls behind
        # should not push back on the routing of the agents' messages sooner than it must.
        conf = zenoh_config(settings.mode, settings.connect, lowlatency=False, security=settings.security)
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"hetdat recorder: cannot open a Zenoh session to {', '.join(settings.connect)}: {exc}", file=sys.stderr)
        _write_json(out / STATS_NAME, {"run": settings.run, "stopped_by": "error", "error": str(exc)})
        return 1
    # Subscribe first: samples queue in the FIFO while rerun is imported and the file opened.
    with (
        session,
        session.declare_subscriber(key, zenoh.handlers.FifoChannel(1 << 16)) as sub,
        session.liveliness().declare_subscriber(alive_keys, zenoh.handlers.FifoChannel(1024), history=True) as lsub,
        session.liveliness().declare_token(recorder_token_key(settings.run)),
    ):
        link = LinkWatch(session, clock=time.monotonic)  # LiveRecorder's clock
        rec = open_recording(out / RRD_NAME, live=True)
        recorder = LiveRecorder(rec, settings.run, settings.expected)
        disk = DiskBudget(out / RRD_NAME, settings.max_bytes, settings.reserve_bytes)
        budget_note: str | None = None
        print(f"hetdat recorder: subscribed to {key}, writing {out / RRD_NAME}", file=sys.stderr, flush=True)
        try:
            while not stop.is_set():
                _follow_link(link, recorder, settings.connect)
                got = _drain(sub, lsub, recorder, budget=10_000)
                recorder.tick()
                if recorder.finished():
                    stopped_by = "all-done"
                    break
                budget_note = disk.exceeded(time.monotonic())
                if budget_note is not None:
                    stopped_by = "disk-budget"
                    print(f"hetdat recorder: stopped recording: {budget_note}", file=sys.stderr, flush=True)
                    break
                if not got:
                    stop.wait(0.01)
            deadline = time.monotonic() + 0.5
            while _drain(sub, lsub, recorder, budget=10_000) and time.monotonic() < deadline:
                pass
        finally:
            link.close()
            recorder.tick(force=True)
            close_recording(rec)
            stats = recorder.stats(stopped_by)
            if budget_note is not None:
                stats["budget"] = budget_note
            _write_json(out / STATS_NAME, stats)
    return 0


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


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    write_atomic(path, json.dumps(obj, indent=2) + "\n", share=True)


def build_parser() -> argparse.ArgumentParser:
    """Build the recorder's own command line: ``python -m sim.record live ...``."""
    parser = argparse.ArgumentParser(prog="python -m sim.record", description="rerun recorder of a networked run")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("live", help="record hetdat/<run>/** from a Zenoh network into OUT/recording.rrd")
    p.add_argument("--run", required=True, help="run id: keys are hetdat/<run>/...")
    p.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="router or peer endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument("--out", required=True, help="folder for recording.rrd and recorder-stats.json")
    p.add_argument("--agents", type=int, default=None, help="number of agents to wait for before stopping on 'done'")
    p.add_argument("--mode", choices=("client", "peer"), default="client", help="Zenoh session mode")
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

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    try:
        security = security_from_args(args)
    except SecurityError as exc:
        print(f"hetdat recorder: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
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
