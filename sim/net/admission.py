"""Realtime admission: a realtime run beyond the rate this machine holds for its team is refused before it starts.

:func:`admit` gives one :class:`Admission` per scenario: the largest rate the team
is estimated to fit (:mod:`sim.scenario.capacity`: ``HETDAT_REALTIME_CAPACITY_HZ``,
else the capacity file ``hetdat bench load`` keeps, scaled to the team by rate x
(agents + 0.5 links) held constant from the nearest measured point), where it came
from, and the verdict. With no usable file it runs a short calibration on the spot
(:func:`calibrate`): a capacity search of 2 s realtime probes of a generated team of
the user's size (at most :data:`CALIBRATION_MAX_AGENTS` agents, the same links per
agent), at most :data:`CALIBRATION_PROBES` probes and about
:data:`CALIBRATION_BUDGET_S` seconds, and stores the point it found in the same file
(source ``"calibration"``).

It does not import the launcher: the caller passes the function that runs one
probe (:func:`sim.net.launch.launch`), so the launcher can call :func:`admit` before
it starts anything.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.scenario.capacity import CapacityEstimate, Point, cached_estimate, estimate_from, fits, store_points, today
from sim.scenario.model import Scenario, load

MISS_LIMIT = 0.01  # a probe passes when fewer than this fraction of its deadlines were missed (as bench load)
CALIBRATION_MAX_AGENTS = 8
CALIBRATION_PROBE_S = 2.0
CALIBRATION_PROBES = 4
CALIBRATION_BUDGET_S = 25.0  # no probe starts once the next would likely end after this
MIN_RATE_HZ, MAX_RATE_HZ = 10.0, 10_000.0
RESOLUTION = 1.5  # the calibration stops once its passing and failing rates are within this factor

Runner = Callable[..., dict[str, Any]]  # sim.net.launch.launch


@dataclass(frozen=True)
class Admission:
    """Whether a run may start in realtime, and why.

    Attributes
    ----------
    realtime : bool
        False for a lockstep run: no admission applies (``admitted`` is True).
    rate_hz : float
        The run's step rate, ``1 / run.dt``.
    estimate_hz : float or None
        The largest rate the team is estimated to fit (None: not known).
    source : str
        Where the estimate came from (the file and its date, the calibration, the
        environment variable), or why there is none.
    agents, links : int
        The team (directed links).
    forced : bool
        ``--force``: the run goes ahead whatever the estimate.
    calibrated : bool
        The estimate was measured just now (:func:`calibrate`).
    """

    realtime: bool
    rate_hz: float
    estimate_hz: float | None
    source: str
    agents: int = 0
    links: int = 0
    forced: bool = False
    calibrated: bool = False

    @property
    def fits(self) -> bool:
        """Whether the run's rate is within the estimate (a lockstep run always fits)."""
        if not self.realtime:
            return True
        return fits(self.rate_hz, self.estimate_hz)

    @property
    def admitted(self) -> bool:
        """Whether the run may start: it fits, or it was forced."""
        return self.fits or self.forced

    @property
    def verdict(self) -> str:
        """``"lockstep"``, ``"admitted"``, ``"forced"`` (beyond the estimate, or none) or ``"refused"``."""
        if not self.realtime:
            return "lockstep"
        if self.fits:
            return "admitted"
        return "forced" if self.forced else "refused"

    def message(self) -> str:
        """The refusal, one line: run.dt, the largest rate that fits (and its dt), the source, ``--force``."""
        team = f"{self.agents} agents and {self.links} links"
        dt = 1.0 / self.rate_hz
        if self.estimate_hz is None:
            return (
                f"run.dt: {dt:g} s is a realtime rate of {self.rate_hz:.4g} Hz, and no rate is known that this "
                f"machine holds for {team} ({self.source}); raise run.dt (hetdat bench load measures the "
                "capacity), or --force to run anyway"
            )
        return (
            f"run.dt: {dt:g} s is a realtime rate of {self.rate_hz:.4g} Hz, beyond the {self.estimate_hz:.4g} Hz "
            f"(run.dt >= {1.0 / self.estimate_hz:.3g} s) this machine is estimated to hold for {team} "
            f"(from {self.source}); raise run.dt, run fewer agents or links, or --force to run anyway"
        )

    def block(self) -> dict[str, Any]:
        """A run's ``realtime.admission``: ``estimate_hz``, ``source``, ``forced``, ``verdict``, ``calibrated``."""
        return {
            "estimate_hz": self.estimate_hz,
            "source": self.source,
            "forced": self.forced,
            "verdict": self.verdict,
            "calibrated": self.calibrated,
        }


def team_links(scn: Scenario) -> int:
    """Directed links of the scenario's graph (each edge twice)."""
    return sum(len(a.neighbours) for a in scn.agents)


def admit(
    scn: Scenario,
    runner: Runner | None = None,
    say: Callable[[str], None] | None = None,
    force: bool = False,
) -> Admission:
    """The admission of ``scn``: the estimate, its source and the verdict (:class:`Admission`).

    Parameters
    ----------
    scn : Scenario
    runner : callable, optional
        :func:`sim.net.launch.launch`, to calibrate with when no capacity is known;
        None (or ``force``) never calibrates: the estimate is then the cache's or none.
    say : callable, optional
        Progress lines of a calibration, and a note on a capacity file not used.
    force : bool
        ``--force``: admitted whatever the estimate (and no calibration).
    """
    realtime = scn.run.mode == "realtime"
    n, m = len(scn.agents), team_links(scn)
    rate = 1.0 / scn.run.dt
    if not realtime:
        return Admission(False, rate, None, "lockstep: no admission", n, m, force)
    est, note = cached_estimate(n, m)
    calibrated = False
    if est.hz is None and runner is not None and not force:
        if say is not None:
            say(f"hetdat run: realtime admission: {note}; calibrating this machine (about 20 s) ...")
        est = calibrate(scn, runner, say)
        calibrated = True
    return Admission(True, rate, est.hz, est.source, n, m, force, calibrated)


def calibration_toml(n: int, mean_degree: float) -> str:
    """A team of ``n`` single and double integrators in turn, Algorithm 2 (robust), on a ring or random graph.

    A ring when ``mean_degree <= 2``; else random of that mean degree (seed 0). The
    references are sinusoids scaled per agent, as ``hetdat bench load``'s team.
    """
    graph = 'kind = "ring"' if mean_degree <= 2 else f'kind = "random"\nmean_degree = {mean_degree}\nseed = 0'
    lines = [
        'name = "calibration"',
        "[run]\nT = 1.0\ndt = 1e-2\ntail_from = 0.0",
        '[algorithm]\nid = 2\nmode = "robust"\neta = 3.0\nkappa = 2.0\ngamma = 1.0\nmu = 2.0\nalpha = 15.0',
        f"[graph]\n{graph}",
    ]
    for i in range(1, n + 1):
        a = 1.0 + (i % 6)
        lines += [
            f'[[agents]]\nid = {i}\nkind = "{("single", "double")[i % 2]}"\nx0 = [{8.0 + i}, {3.0 * (i % 6)}]',
            f'reference = {{ kind = "sinusoid", amplitude = [{3 * a}, {4 * a}], omega = [0.1257, 0.0628], '
            "phase = [0.0, 1.5708] }",
        ]
    return "\n".join(lines) + "\n"


def probe_rate(runner: Runner, path: Path, rate_hz: float, seconds: float, work: Path) -> float | None:
    """Run the team of ``path`` in realtime at ``rate_hz`` for ``seconds``; its deadline miss fraction (None: none).

    The run is forced (it is the measurement), without recording or figure.
    """
    sets = [
        "run.mode=realtime",
        f"run.dt={1.0 / rate_hz!r}",
        f"run.T={float(seconds)!r}",
        "run.timeout_s=30.0",
        f"run.sample_dt={max(0.1, 1.0 / rate_hz)!r}",
    ]
    out = Path(tempfile.mkdtemp(dir=work, prefix=f"probe-{rate_hz:g}hz-"))
    summ = runner(path, sets, out=out, record=False, figure=False, force=True, log=lambda m: None)
    frac = (summ.get("realtime") or {}).get("deadline_miss_fraction")
    if not summ.get("complete") or summ.get("metrics", {}).get("diverged"):
        return None
    return frac


def calibrate(scn: Scenario, runner: Runner, say: Callable[[str], None] | None = None) -> CapacityEstimate:
    """A short capacity search on a team like ``scn``'s; the point found is stored in the capacity file.

    From the run's own rate, it doubles while probes pass (halves while they fail),
    then bisects geometrically, until the rates that passed and failed are within
    :data:`RESOLUTION`, :data:`CALIBRATION_PROBES` probes were run, or the next probe
    would end after :data:`CALIBRATION_BUDGET_S`.
    """
    log = say or (lambda m: None)
    n_user, m_user = len(scn.agents), team_links(scn)
    n = max(3, min(n_user, CALIBRATION_MAX_AGENTS))
    degree = min(max(m_user / max(1, n_user), 2.0), n - 1.0)
    lo = hi = None
    rate = min(max(1.0 / scn.run.dt, MIN_RATE_HZ), MAX_RATE_HZ)
    t0, longest, probes = time.perf_counter(), 0.0, 0
    with tempfile.TemporaryDirectory(prefix="hetdat-calibration-") as tmp:
        work = Path(tmp)
        path = work / "calibration.toml"
        path.write_text(calibration_toml(n, degree))
        links = team_links(load(path))
        while rate is not None and probes < CALIBRATION_PROBES:
            if probes and time.perf_counter() - t0 + longest > CALIBRATION_BUDGET_S:
                log(f"  calibration: stopped at {time.perf_counter() - t0:.0f} s (its budget)")
                break
            log(f"  calibration: {n} agents, {links} links, probe at {rate:.4g} Hz for {CALIBRATION_PROBE_S:g} s ...")
            start = time.perf_counter()
            frac = probe_rate(runner, path, rate, CALIBRATION_PROBE_S, work)
            longest = max(longest, time.perf_counter() - start)
            probes += 1
            ok = frac is not None and frac < MISS_LIMIT
            shown = "did not complete" if frac is None else f"{100 * frac:.2f} % missed"
            log(f"    {'passed' if ok else 'failed'}: {shown}")
            lo, hi = (rate if lo is None else max(lo, rate), hi) if ok else (lo, rate if hi is None else min(hi, rate))
            rate = next_rate(lo, hi)
    took = time.perf_counter() - t0
    if lo is None:
        return CapacityEstimate(None, f"a calibration just now ({took:.0f} s): no probe down to {hi:.4g} Hz passed")
    point = Point(n, links, float(lo), "calibration", today())
    try:
        where = str(store_points([point]))
    except OSError as exc:
        where = f"not stored: {exc.strerror or exc}"
    # The calibrated team may be smaller than the user's: scaled as a file's point would be.
    return estimate_from([point], n_user, m_user, f"a calibration just now ({took:.0f} s, {where})")


def next_rate(lo: float | None, hi: float | None, resolution: float = RESOLUTION) -> float | None:
    """The next rate to probe between the highest pass ``lo`` and the lowest fail ``hi`` (None: done).

    Doubles from a pass, halves from a fail, then bisects geometrically until ``hi / lo <= resolution``;
    the calibration here and ``hetdat bench load``'s capacity search take their rates from it.
    """
    if hi is None:
        nxt = 2.0 * lo  # type: ignore[operator]
        return nxt if nxt <= MAX_RATE_HZ else None
    if lo is None:
        nxt = hi / 2.0
        return nxt if nxt >= MIN_RATE_HZ else None
    if hi / lo <= resolution:
        return None
    nxt = float(round(math.sqrt(lo * hi)))
    return nxt if lo < nxt < hi else None
