"""``hetdat bench load``: the realtime runtime under load, N agents through one router.

Every run starts its own processes (a router and the agents, :func:`sim.net.launch.launch`,
secure as ``hetdat run``'s default, no recorder) and ends them before the next.
Workloads:

- the main run: ``--agents`` (default 32) agents, single and double integrators
  in turn, on a random connected graph of mean degree 4 (:func:`load_toml`;
  Algorithm 2, robust), in realtime mode at ``--rate`` (default 100 Hz) for
  ``--seconds`` (default 60 s). Its keys:

  - ``deadline_miss_fraction``: missed step deadlines over steps, all agents (a
    step misses when it ends after the next one was due; target < 0.01);
  - ``data_age_p50_s``, ``data_age_p99_s``, ``data_age_max_s``: the age of every
    neighbour value a step used (its send time to the step's use of it);
  - ``messages_lost_unexplained``: neighbour messages a receiver should have
    got and did not, beyond what the impairments injected
    (:func:`loss_accounting`); 0 is what a reliable transport gives;
  - update rates, step lateness, transport latency and the agents' CPU.

- ``capacity_hz``: the highest rate at which the same agents keep their misses
  under 1 %, found by :func:`capacity_search` over short runs of
  ``--probe-seconds`` (default 5 s): from the main run's verdict it doubles (or
  halves) until the verdict changes, then bisects (geometrically) until the
  rates that passed and failed are within a factor 1.25, in at most ``--probes``
  runs (default 6). ``capacity_hz_6`` is the same for the paper's example
  (``examples/paper-filter.toml``: six agents, two of each kind), from
  ``--rate`` up. Every probe is listed (``capacity_probes``, ``capacity_probes_6``);
  a search whose probes all failed gives None.

- ``pattern_capacity_hz``: the same search, in the same invocation, on the bare
  message pattern in realtime (:func:`pattern_probe`: as many processes on the
  same graph through a router, each publishing an Algorithm 2 filter message per
  step on its own clock and taking what arrived, with no dynamics, checks or
  bookkeeping, plain rather than secure); ``capacity_over_pattern`` is
  ``capacity_hz / pattern_capacity_hz``, the agents' capacity judged against
  what the machine gives the messages alone (``pattern_capacity_probes``).

The machine's load shares every figure: ``machine`` gives the load average
before and after. One run per workload, not a median: a 60 s run of 32 agents at
100 Hz is 192,000 steps, and a probe is a verdict, not a figure.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from agents.channel.fates import offered_steps
from agents.channel.table import link_table
from agents.wire.agentfile import agent_ids, load_agent_file
from sim.bench.common import EXAMPLES, judge, scenario_toml, stderr_log
from sim.bench.net import pattern_rate
from sim.net.admission import MAX_RATE_HZ, MIN_RATE_HZ, MISS_LIMIT, next_rate  # shared with the calibration
from sim.net.launch import launch
from sim.scenario.capacity import Point, store_points, today
from sim.scenario.model import Scenario, load

TARGETS = {
    "deadline_miss_fraction": ("<", MISS_LIMIT),
    "messages_lost_unexplained": ("<=", 0),
    "capacity_over_pattern": (">=", 0.8),  # the agents' realtime capacity against the bare pattern's
}
RESOLUTION = 1.25  # the search stops once the rates that passed and failed are within this factor
_TIMEOUT_S = 30.0  # run.timeout_s of every run: 32 processes coming up on two busy cores take a while


# --------------------------------------------------------------------------- the scenario
def load_toml(n: int = 32, mean_degree: float = 4.0, seed: int = 0) -> str:
    """``n`` agents, single and double integrators in turn, on a random connected graph (Algorithm 2, robust).

    Mean degree ``mean_degree`` (at most ``n - 1``), graph drawn from ``seed``; the
    references are the paper example's, scaled per agent. No Euler-Lagrange
    agents: their adaptive step diverges at the coarse steps of the lower probe
    rates (dt = 1e-2 on such a graph), which the integrators do not.
    """
    kinds = ("single", "double")
    agents = [(kinds[i % 2], (8.0 + i, 3.0 * (i % 6)), 1.0 + (i % 6)) for i in range(n)]
    deg = min(float(mean_degree), float(n - 1))
    return scenario_toml(f"load-{n}", agents, f'kind = "random"\nmean_degree = {deg}\nseed = {seed}')


def realtime_overrides(rate_hz: float, seconds: float) -> list[str]:
    """``--set`` items of a realtime run at ``rate_hz`` for ``seconds`` (no tail, long timeout)."""
    return [
        "run.mode=realtime",
        f"run.dt={1.0 / rate_hz!r}",
        f"run.T={float(seconds)!r}",
        "run.tail_from=0.0",
        f"run.timeout_s={_TIMEOUT_S}",
        f"run.sample_dt={max(0.1, 1.0 / rate_hz)!r}",
    ]


# --------------------------------------------------------------------------- accounting
def _agent_files(agent_dir: Path) -> dict[int, dict[str, Any]]:
    """Every agent's file in ``agent_dir`` (the whole file, or the parts a killed agent left), by id."""
    return {i: f for i in agent_ids(agent_dir) if (f := load_agent_file(agent_dir, i)) is not None}


def loss_accounting(scn: Scenario, files: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Neighbour messages sent against those received, per link, from the agents' own files.

    What a receiver i should have got of neighbour j: every message j published
    (one per update step of j) at a step the link offers (its period, offset and,
    on the sensing channel, ``every``: :func:`agents.channel.fates.offered_steps`) and
    sent at least ``grace`` seconds before i's last intake of data. What it got:
    its link's ``offered`` count, every such message it accepted while it stepped
    (valid, new; before the channel model's loss, delay or duplication, so an
    injected loss is counted as got, and reported apart as ``messages_lost_injected``).
    Telemetry and statuses are not neighbour data and enter neither side.

    Times are from the agents' own records, relative to the run's common realtime
    epoch: step m of agent j starts (and publishes) at ``m dt / (1 + skew_j) +
    start_error_j[m]``; i takes its last data at the start of its last step (its
    drain follows within microseconds; the intake closes after that step).
    ``grace`` is the longest transport latency any agent measured on a message
    (publication to its step loop's taking it, which includes waiting for the
    next step), at least one step, plus 1 ms: a message that took longer than any
    other took, and never came, is lost.

    Returns
    -------
    dict
        ``messages_expected`` (should have got), ``messages_received`` (got, on the
        same links; it may include messages sent within the grace),
        ``messages_lost_unexplained`` (the sum over links of expected minus got,
        where positive), ``messages_lost_injected`` (the channel model's losses),
        ``messages_unaccounted_at_end`` (sent by a neighbour, on offered steps, but
        not got, beyond the unexplained: in flight when the receiver's intake closed,
        or after it), ``loss_grace_s``, and ``links_with_loss`` ([src, dst, lost]).
    """
    dt = scn.run.dt
    lat = [f["latency"].astype(float) for f in files.values() if len(f["latency"])]
    lat_max = max((float(a.max()) for a in lat), default=0.0)
    grace = max(lat_max, dt) + 1e-3
    send: dict[int, np.ndarray] = {}  # agent -> start time of each step it took, since the epoch
    for j, f in files.items():
        se = f["start_error"].astype(float)
        tick = dt / (1.0 + scn.agent(j).clock_skew)
        send[j] = np.arange(len(se)) * tick + se
    expected = got = injected = unaccounted = lost = 0
    lossy: list[list[int]] = []
    for i, f in files.items():
        se_i = send[i]
        if not len(se_i):
            continue
        cutoff = float(se_i[-1])
        links = scn.agent(i).links()
        tab = link_table(links, dt)
        src = [int(s) for s in f["link_src"]]
        for r, lk in enumerate(links):
            if lk.src not in files or src[r] != lk.src:
                continue
            t_j = send[lk.src]
            spec_j = scn.agent(lk.src)
            m = np.arange(len(t_j))
            pub = (m >= spec_j.offset) & ((m - spec_j.offset) % spec_j.period == 0)
            offered = pub & offered_steps(tab, m)[r]
            should = int(np.count_nonzero(offered & (t_j <= cutoff - grace)))
            n_got = int(f["link_offered"][r])
            miss = max(0, should - n_got)
            expected += should
            got += n_got
            lost += miss
            injected += int(f["link_lost"][r])
            unaccounted += max(0, int(np.count_nonzero(offered)) - n_got) - miss
            if miss:
                lossy.append([lk.src, i, miss])
    return {
        "messages_expected": expected,
        "messages_received": got,
        "messages_lost_unexplained": lost,
        "messages_lost_injected": injected,
        "messages_unaccounted_at_end": unaccounted,
        "loss_grace_s": grace,
        "links_with_loss": lossy,
    }


# --------------------------------------------------------------------------- one run
def realtime_run(
    scenario: Path, rate_hz: float, seconds: float, work: Path, extra: list[str] | None = None
) -> dict[str, Any]:
    """One realtime run through the router: its deadline, age, rate and loss figures.

    Parameters
    ----------
    scenario : Path
    rate_hz, seconds : float
        Step rate (``run.dt = 1 / rate_hz``) and length (``run.T``).
    work : Path
        Folder for the run's outputs (a fresh subfolder).
    extra : list of str, optional
        More ``--set`` items (impairments, say).

    Returns
    -------
    dict
        ``rate_hz``, ``seconds``, ``agents``, ``complete``, ``diverged``,
        ``deadline_miss_fraction``, ``deadline_misses``, ``steps``,
        ``deadline_miss_fraction_worst_agent``, ``data_age_{p50,p99,max}_s``,
        ``step_lateness_p99_s``, ``update_rate_hz_{min,median}``,
        ``latency_{p50,p99}_s``, ``agent_cpu_fraction_median`` (agent CPU time
        over its stepping wall time), ``wall_s`` (the whole run, start-up
        included) and the keys of :func:`loss_accounting`.
    """
    sets = realtime_overrides(rate_hz, seconds) + list(extra or [])
    out = Path(tempfile.mkdtemp(dir=work, prefix=f"rt-{rate_hz:g}hz-"))
    t0 = time.perf_counter()
    # Forced: the benchmark measures what the admission (sim.net.admission) would be estimated from.
    summ = launch(
        scenario, sets, out=out, topology="router", record=False, figure=False, log=lambda m: None, force=True
    )
    wall = time.perf_counter() - t0
    scn = load(scenario, sets)
    files = _agent_files(out / "agents")
    rt = summ.get("realtime") or {}
    age = rt.get("data_age_s") or {}
    late = rt.get("step_lateness_s") or {}
    lat = summ.get("network", {}).get("latency_s") or {}
    rates = [float(f["update_rate_hz"]) for f in files.values()]
    fracs = [int(f["deadline_misses"]) / len(f["lateness"]) for f in files.values() if len(f["lateness"])]
    cpu = [float(f["cpu_time_s"]) / float(f["wall_time_s"]) for f in files.values() if float(f["wall_time_s"]) > 0]
    res: dict[str, Any] = {
        "rate_hz": float(rate_hz),
        "seconds": float(seconds),
        "agents": len(scn.ids),
        "complete": bool(summ["complete"]),
        "diverged": bool(summ["metrics"]["diverged"]),
        "deadline_miss_fraction": rt.get("deadline_miss_fraction"),
        "deadline_misses": rt.get("deadline_misses"),
        "steps": rt.get("steps"),
        "deadline_miss_fraction_worst_agent": max(fracs) if fracs else None,
        "data_age_p50_s": age.get("p50"),
        "data_age_p99_s": age.get("p99"),
        "data_age_max_s": age.get("max"),
        "step_lateness_p99_s": late.get("p99"),
        "update_rate_hz_min": min(rates) if rates else None,
        "update_rate_hz_median": statistics.median(rates) if rates else None,
        "latency_p50_s": lat.get("p50"),
        "latency_p99_s": lat.get("p99"),
        "agent_cpu_fraction_median": statistics.median(cpu) if cpu else None,
        "wall_s": wall,
    }
    res.update(loss_accounting(scn, files))
    if not res["complete"]:
        res["processes"] = summ.get("processes")
    return res


def pattern_probe(neighbours: dict[int, list[int]], rate_hz: float, seconds: float, work: Path) -> dict[str, Any]:
    """One realtime run of the bare message pattern (:func:`sim.bench.net.pattern_rate` with ``hz``), as a probe.

    Parameters
    ----------
    neighbours : dict
        Each process id 1..n to the ids it hears (the agents' graph).
    rate_hz, seconds : float

    Returns
    -------
    dict
        The keys :func:`capacity_search` keeps of a probe: ``rate_hz``,
        ``deadline_miss_fraction`` (misses over steps, all processes), ``complete``,
        ``diverged`` (False), ``update_rate_hz_min`` (the slowest process's steps per
        second), ``messages_lost_unexplained`` (None: not counted) and ``wall_s``.
    """
    lines: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    steps = max(1, round(rate_hz * seconds))
    pattern_rate(len(neighbours), "router", steps, work, neighbours, hz=rate_hz, lines=lines)
    total = sum(int(ln["steps"]) for ln in lines)
    return {
        "rate_hz": float(rate_hz),
        "deadline_miss_fraction": sum(int(ln["misses"]) for ln in lines) / total,
        "complete": True,
        "diverged": False,
        "update_rate_hz_min": min(float(ln["rate"]) for ln in lines),
        "messages_lost_unexplained": None,
        "wall_s": time.perf_counter() - t0,
    }


def passed(run: dict[str, Any]) -> bool:
    """Whether a run kept up: complete, not diverged, fewer than :data:`MISS_LIMIT` of its deadlines missed."""
    frac = run.get("deadline_miss_fraction")
    return bool(run["complete"]) and not run["diverged"] and frac is not None and frac < MISS_LIMIT


# --------------------------------------------------------------------------- capacity
def capacity_search(
    probe: Callable[[float], dict[str, Any]],
    start_hz: float,
    max_probes: int,
    known: tuple[float, bool] | None = None,
    resolution: float = RESOLUTION,
) -> tuple[float | None, list[dict[str, Any]]]:
    """The highest rate that passes (:func:`passed`), searched by doubling or halving, then bisecting.

    Parameters
    ----------
    probe : callable
        Runs one probe at a rate (Hz) and returns its :func:`realtime_run` dict.
    start_hz : float
        First rate to probe (when ``known`` is None).
    max_probes : int
        Probes at most; 0 probes nothing.
    known : (float, bool), optional
        A rate already measured and whether it passed (the main run): the search
        starts next to it, and the rate counts as a pass or a fail.
    resolution : float
        Stop once the lowest failing rate is within this factor of the highest passing one.

    Returns
    -------
    (float or None, list of dict)
        The highest rate that passed (None if none did, or ``max_probes`` is 0) and every probe, in order,
        each reduced to ``rate_hz``, ``passed``, ``deadline_miss_fraction``,
        ``complete``, ``diverged``, ``update_rate_hz_min``, ``messages_lost_unexplained``
        and ``wall_s``.
    """
    if max_probes <= 0:
        return None, []
    lo: float | None = None  # highest rate that passed
    hi: float | None = None  # lowest rate that failed
    if known is not None:
        rate, ok = known
        lo, hi = (rate, None) if ok else (None, rate)
    probes: list[dict[str, Any]] = []
    rate = start_hz
    if known is not None:
        rate = next_rate(lo, hi, resolution)  # type: ignore[assignment]
    while len(probes) < max_probes and rate is not None:
        run = probe(rate)
        ok = passed(run)
        keys = ("rate_hz", "deadline_miss_fraction", "complete", "diverged", "update_rate_hz_min",
                "messages_lost_unexplained", "wall_s")  # fmt: skip
        probes.append({"passed": ok, **{k: run.get(k) for k in keys}})
        if ok:
            lo = rate if lo is None else max(lo, rate)
        else:
            hi = rate if hi is None else min(hi, rate)
        rate = next_rate(lo, hi, resolution)
    return lo, probes


# --------------------------------------------------------------------------- the capacity file
def keep_capacity(found: list[tuple[Scenario, float | None]], say: Callable[[str], None]) -> str | None:
    """Store each team's capacity (agents, directed links, Hz) in this machine's capacity file; its path.

    A search whose probes all failed stores nothing for its team; a file that cannot be
    written is said, not fatal (None). :mod:`sim.scenario.capacity` has the file's form.
    """
    now = today()
    points = [
        Point(len(scn.agents), sum(len(a.neighbours) for a in scn.agents), float(hz), "bench load", now)
        for scn, hz in found
        if hz is not None
    ]
    if not points:
        return None
    try:
        path = store_points(points)
    except OSError as exc:
        say(f"capacity: not stored ({exc.strerror or exc}); realtime admission will calibrate instead")
        return None
    say(f"capacity: stored in {path} (realtime admission reads it)")
    return str(path)


# --------------------------------------------------------------------------- the benchmark
def bench_load(args: argparse.Namespace, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the workloads of the module docstring; the main run's figures, the capacities, targets, the machine.

    Parameters
    ----------
    args : argparse.Namespace
        ``agents``, ``seconds``, ``rate``, ``probe_seconds``, ``probes`` (per
        capacity search; 0: no search) and ``quick`` (at most 5 s, 2 s probes and
        3 probes per search; targets not judged).
    log : callable, optional
        Progress lines (default: stderr unless ``args.json``).
    """
    quiet = getattr(args, "json", False)
    say = log or stderr_log(quiet)
    quick = bool(getattr(args, "quick", False))
    n = int(getattr(args, "agents", 32))
    seconds = float(getattr(args, "seconds", 60.0))
    rate = float(getattr(args, "rate", 100.0))
    probe_s = float(getattr(args, "probe_seconds", 5.0))
    max_probes = int(getattr(args, "probes", 6))
    if quick:
        seconds, probe_s, max_probes = min(seconds, 5.0), min(probe_s, 2.0), min(max_probes, 3)
    if n < 2 or not MIN_RATE_HZ <= rate <= MAX_RATE_HZ or seconds <= 0 or probe_s <= 0 or max_probes < 0:
        raise ValueError(
            f"bench load: need --agents >= 2, --rate in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, --seconds > 0, "
            "--probe-seconds > 0 and --probes >= 0"
        )
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="hetdat-bench-load-") as tmp:
        work = Path(tmp)
        scenario = work / f"load-{n}.toml"
        scenario.write_text(load_toml(n))
        say(f"{n} agents, realtime at {rate:g} Hz for {seconds:g} s, through the router ...")
        out = realtime_run(scenario, rate, seconds, work)
        frac = out["deadline_miss_fraction"]
        say(f"  missed {frac if frac is None else f'{100 * frac:.2f} %'} of deadlines; "
            f"{out['messages_lost_unexplained']} messages lost unexplained")  # fmt: skip

        def probe_of(path: Path, what: str) -> Callable[[float], dict[str, Any]]:
            def probe(r: float) -> dict[str, Any]:
                say(f"capacity, {what}: probe at {r:g} Hz for {probe_s:g} s ...")
                run = realtime_run(path, r, probe_s, work)
                f = run["deadline_miss_fraction"]
                say(f"  {'passed' if passed(run) else 'failed'}: {'n/a' if f is None else f'{100 * f:.2f} %'} missed")
                return run

            return probe

        out["capacity_hz"], out["capacity_probes"] = capacity_search(
            probe_of(scenario, f"{n} agents"), rate, max_probes, known=(rate, passed(out))
        )
        paper = EXAMPLES / "paper-filter.toml"
        out["capacity_hz_6"], out["capacity_probes_6"] = capacity_search(
            probe_of(paper, "paper example (6 agents)"), rate, max_probes
        )
        scn = load(scenario)
        graph = {i: list(scn.agent(i).neighbours) for i in scn.ids}

        def pattern(r: float) -> dict[str, Any]:
            say(f"capacity, bare message pattern ({n} processes): probe at {r:g} Hz for {probe_s:g} s ...")
            run = pattern_probe(graph, r, probe_s, work)
            say(f"  {'passed' if passed(run) else 'failed'}: {100 * run['deadline_miss_fraction']:.2f} % missed")
            return run

        out["pattern_capacity_hz"], out["pattern_capacity_probes"] = capacity_search(pattern, rate, max_probes)
        out["capacity_file"] = keep_capacity([(scn, out["capacity_hz"]), (load(paper), out["capacity_hz_6"])], say)
        cap, pat = out["capacity_hz"], out["pattern_capacity_hz"]
        out["capacity_over_pattern"] = cap / pat if cap is not None and pat else None
    out["probe_seconds"] = probe_s
    out["max_probes"] = max_probes
    out["capacity_resolution"] = RESOLUTION
    out["targets"] = judge(TARGETS, out, not quick)
    out["quick"] = quick
    out["machine"] = {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_avg_1min_before": load_before,
        "load_avg_1min_after": os.getloadavg()[0],
    }
    return out
