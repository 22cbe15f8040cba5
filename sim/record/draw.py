"""Drawing a run with rerun: the blueprint, the colours and the logging of arrays.

Both writers, the offline conversion (:mod:`sim.record.convert`) and the live
recorder (:mod:`sim.record.live`), call :func:`log_agent`, :func:`log_average`
and :func:`log_scalars` on arrays (the live path on the few rows it buffered
since its last flush), so the two recordings have the same entities:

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
rates also carry ``wall_time`` (seconds since the recorder started). rerun is
imported only inside the functions that log.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.results.colours import AVERAGE, KIND_COLORS, UNKNOWN_RGB

if TYPE_CHECKING:
    import rerun as rr

RRD_NAME = "recording.rrd"
APPLICATION_ID = "hetdat"
TIMELINE = "sim_time"
WALL_TIMELINE = "wall_time"
TRAIL_POINTS = 256
UNKNOWN_COLOR = UNKNOWN_RGB
AVERAGE_COLOR = AVERAGE.rgb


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
        # Rows end at every trail_every-th sample and always at the last, so a block's trail is never stale.
        if (k + 1) % trail_every == 0 or k == len(t) - 1:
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
        Log the trail at every ``trail_every``-th sample only (and at the last); the live
        recorder passes S, one trail row per block, as a trail row holds up to
        :data:`TRAIL_POINTS` points and would otherwise be most of the recording.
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
