"""The measured realtime capacity of this machine: the cache file of measured points and the rate a team fits.

``hetdat bench load`` (and the launcher's short calibration, :mod:`sim.net.admission`)
measure the highest step rate a realtime team holds with fewer than 1 % of its
deadlines missed. The points are kept per machine in one small JSON file,
:func:`cache_path` (``$XDG_CACHE_HOME/hetdat/capacity.json``, else
``~/.cache/hetdat/capacity.json``; ``HETDAT_CAPACITY_FILE`` names another), with
the CPU model and the usable core count (:func:`sim.scenario.budget.cores`) of the
machine that measured them: a file of another CPU or core count is not used, and
:func:`read_points` says why. ``HETDAT_REALTIME_CAPACITY_HZ`` (a number of Hz)
replaces every measurement: the rate any team is taken to fit (the test suite
sets it, so a loaded machine never refuses its realtime runs).

**The rule** (:func:`estimate_from`). A realtime step costs each agent its own
step and each directed link a message (published, forwarded by the router,
checked and taken by the receiver); on the same cores, the work per second is
about ``rate * (agents + LINK_WEIGHT * links)``, so that product is held
constant from the measured point nearest the team (in that weight). Scaling to a
bigger team lowers the rate (the safe side) without bound; scaling to a smaller
team raises it by at most :data:`MAX_SCALE_UP`, since a small team is limited by
each process's own loop, not by the shared cores.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.wire.atomic import write_atomic
from sim.scenario.budget import cores
from sim.scenario.fields import ScenarioError

ENV_CAPACITY_HZ = "HETDAT_REALTIME_CAPACITY_HZ"
ENV_CAPACITY_FILE = "HETDAT_CAPACITY_FILE"
FILE_VERSION = 1
# A directed link's message costs about half an agent's step (the bare pattern's 51 us a step against the
# agent's 129 us, with two to four messages a step each: docs/decisions.md).
LINK_WEIGHT = 0.5
# A team smaller than the nearest measured one is given at most this many times its rate.
MAX_SCALE_UP = 4.0
MAX_POINTS = 32  # the newest points kept in the file
SOURCES = ("bench load", "calibration")


@dataclass(frozen=True)
class Point:
    """One measured capacity: a team's size and links, the highest rate it held, how and when it was measured."""

    agents: int
    links: int
    capacity_hz: float
    source: str
    date: str

    @property
    def weight(self) -> float:
        """``agents + LINK_WEIGHT * links``: what a step of the whole team costs, in agent steps."""
        return weight(self.agents, self.links)


@dataclass(frozen=True)
class CapacityEstimate:
    """The largest realtime rate a team is estimated to fit, and where that came from.

    Attributes
    ----------
    hz : float or None
        The rate (None: no measurement says it; then ``source`` says why).
    source : str
        One phrase: ``"bench load, FILE of DATE: 32 agents and 128 links held 100 Hz"``,
        the calibration's, or the environment variable's.
    point : Point or None
        The measured point it was scaled from.
    """

    hz: float | None
    source: str
    point: Point | None = None


def fits(rate_hz: float, estimate_hz: float | None) -> bool:
    """Whether ``rate_hz`` is within the estimate (a rounding's worth over it counts as within)."""
    return estimate_hz is not None and rate_hz <= estimate_hz * (1 + 1e-9)


def weight(agents: int, links: int) -> float:
    """``agents + LINK_WEIGHT * links`` (see the module docstring)."""
    return float(agents) + LINK_WEIGHT * float(links)


def cache_path() -> Path:
    """The capacity file: ``$HETDAT_CAPACITY_FILE``, else ``hetdat/capacity.json`` in the user's cache folder."""
    named = os.environ.get(ENV_CAPACITY_FILE)
    if named:
        return Path(named)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hetdat" / "capacity.json"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else what platform says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine() -> dict[str, Any]:
    """What a file's points hold for: ``{"cpu": model, "cores": usable cores}``."""
    return {"cpu": cpu_model(), "cores": cores()}


def env_capacity() -> float | None:
    """``HETDAT_REALTIME_CAPACITY_HZ`` as a positive number, None when unset.

    Raises
    ------
    ScenarioError
        When it is set to anything but a positive finite number.
    """
    raw = os.environ.get(ENV_CAPACITY_HZ)
    if raw is None or raw == "":
        return None
    try:
        hz = float(raw)
    except ValueError:
        hz = math.nan
    if not (math.isfinite(hz) and hz > 0):
        raise ScenarioError(f"{ENV_CAPACITY_HZ}={raw!r}: give a rate in Hz (a positive number), or unset it")
    return hz


def read_points(path: Path | None = None) -> tuple[list[Point], str]:
    """The points of the capacity file measured on this machine, and a note (why none, or the file and its date).

    A missing, unreadable or malformed file, or one of another CPU or core count,
    gives no points and says so.
    """
    path = cache_path() if path is None else path
    if not path.is_file():
        return [], f"no capacity file ({path})"
    try:
        body = json.loads(path.read_text())
        here = machine()
        if body.get("version") != FILE_VERSION:
            return [], f"{path}: version {body.get('version')!r}, not {FILE_VERSION}: not used"
        if body.get("cpu") != here["cpu"] or body.get("cores") != here["cores"]:
            return [], (
                f"{path} was measured on another machine ({body.get('cpu')}, {body.get('cores')} cores; "
                f"this one: {here['cpu']}, {here['cores']} cores): not used"
            )
        points = [
            Point(int(p["agents"]), int(p["links"]), float(p["capacity_hz"]), str(p["source"]), str(p["date"]))
            for p in body.get("points", [])
            if p.get("capacity_hz") is not None
        ]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        return [], f"{path}: not a capacity file ({exc}): not used"
    points = [p for p in points if p.capacity_hz > 0]
    if not points:
        return [], f"{path}: no measured point in it"
    return points, f"{path} of {str(body.get('date', '?'))[:10]}"


def store_points(new: list[Point], path: Path | None = None) -> Path:
    """Add ``new`` to the capacity file (atomically), replacing points of the same team and source.

    A file of another machine (or malformed) is replaced by one of this machine.
    Returns the file's path; an OSError is the caller's to report.
    """
    path = cache_path() if path is None else path
    old, _ = read_points(path)
    keys = {(p.agents, p.links, p.source) for p in new}
    points = [p for p in old if (p.agents, p.links, p.source) not in keys] + list(new)
    body = {
        "version": FILE_VERSION,
        **machine(),
        "date": today(),
        "points": [p.__dict__ for p in points[-MAX_POINTS:]],
    }
    write_atomic(path, json.dumps(body, indent=2) + "\n", share=True, parents=True)
    return path


def today() -> str:
    """The local date and time to the second, ISO format: a point's ``date``."""
    return datetime.datetime.now().isoformat(timespec="seconds")


def estimate_from(points: list[Point], agents: int, links: int, where: str) -> CapacityEstimate:
    """The rate a team of ``agents`` and ``links`` (directed) fits, from the nearest of ``points`` (the rule above).

    The nearest point is the one whose weight is closest in ratio (the newest among
    equals); None when there are no points.
    """
    if not points:
        return CapacityEstimate(None, where)
    w = weight(agents, links)
    best = min(reversed(points), key=lambda p: abs(math.log(p.weight / w)))
    scale = min(best.weight / w, MAX_SCALE_UP)
    how = "" if scale == 1.0 else f", scaled by rate x (agents + {LINK_WEIGHT:g} links) held constant"
    source = (
        f"{best.source}, {where}: {best.agents} agents and {best.links} links held {best.capacity_hz:.4g} Hz "
        f"({best.date[:10]}){how}"
    )
    return CapacityEstimate(best.capacity_hz * scale, source, best)


def cached_estimate(agents: int, links: int) -> tuple[CapacityEstimate, str]:
    """The estimate from the environment or the capacity file only (never measured here), and the file's note."""
    hz = env_capacity()
    if hz is not None:
        return CapacityEstimate(hz, f"{ENV_CAPACITY_HZ}={hz:g}"), ""
    points, note = read_points()
    return estimate_from(points, agents, links, note), note
