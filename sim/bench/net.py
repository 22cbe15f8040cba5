"""``hetdat bench net``: speed of the Zenoh runtime, medians of several runs in their own process trees.

Every measurement starts its own processes (a router and the agents, or a
router and a ping-pong pair) and ends them before the next one; the numbers of
one invocation are comparable with each other. Workloads:

- ``raw_rtt_s``: round-trip time of a 64-byte message between two processes
  through a Python router, median of 2,000 round trips (``python -m
  sim.bench.net pong|ping``), published as the agents publish (reliable,
  blocking, not express): what the message pattern costs with nothing else.
- ``lockstep_steps_per_s_2``: two agents (a single and a double integrator,
  Algorithm 2), lockstep over the router; ``lockstep_step_over_rtt`` is one such
  step in raw round trips (target: at most 1.5).
- ``lockstep_steps_per_s_router`` and ``..._peer``: the paper's example
  (``examples/paper-filter.toml``: six agents, two of each kind) through the
  router and peer to peer; ``paper_100s_wall_s`` is what the 100 s example at
  dt = 1e-3 would take at that rate.
- ``lockstep_steps_per_s_32``: 32 agents (a third of each kind) on a random
  connected graph of mean degree 4, over the router.
- ``lockstep_steps_per_s_router_plain`` and ``secure_over_plain``: the paper's
  example through the router again, as ``hetdat run --insecure`` (no
  authentication, no access control), and the authenticated run's rate over it.
  The two alternate within each repeat (which goes first alternates too), so
  the machine's drift falls on both; the runs above are ``hetdat run``'s default
  (:data:`sim.net.options.SECURE_DEFAULT`), the message pattern below is plain.
- ``lockstep_steps_per_s_router_impaired`` and ``..._clean``, ``impaired_over_clean_net``:
  the paper's example through the router with and without the comm impairments of
  ``hetdat bench engine`` (a normal delay of 20 +- 5 ms and Gilbert-Elliott loss,
  :data:`sim.bench.common.IMPAIRMENTS`), alternating as above; the ratio of steps per second.
- ``agent_rss_mb``: peak resident memory of an agent process (the paper runs).
- ``agent_cpu_per_step_us``: an agent process's CPU time (all its threads) per
  step, median over the agents of the paper runs through the router, median
  over the repeats; ``pattern_cpu_per_step_us`` the same of the message
  pattern's processes (6 on a ring, router). ``agent_cpu_per_step_parts_us``
  is where an agent's step goes, from one more paper run through the router per
  repeat with the step profile on (:mod:`agents.node.stepprofile`): each part's CPU
  time in the stepping thread per step (median over agents and repeats),
  ``other`` the loop's own, ``threads`` zenoh's threads; the profile's timers
  add about a microsecond per timed call, so the parts are read as shares
  (their ``total`` is the profiled run's, above ``agent_cpu_per_step_us``).
- ``pattern_steps_per_s_router``, ``..._peer`` and ``..._32``: the message pattern
  alone, with no dynamics, no checks and no bookkeeping (:func:`pattern_rate`):
  6 processes on a ring (router, peer to peer) and 32 on the 32 agents' graph
  (router), each publishing an Algorithm 2 filter message per step and waiting
  for its neighbours'. A lost message is not resent (the agents resend): after
  the barrier each process waits for its publisher to match and lets the
  declarations settle, and a run that still stalls fails after 120 s. What the
  agents reach is to be read against it: ``lockstep_over_pattern_router``,
  ``..._peer`` and ``..._32`` are ratios within the same invocation.
- ``lookahead_<d>ms`` (:mod:`sim.bench.lookahead`): the paper's example through the router at the
  study's step (``examples/study-sensing-vs-comm.toml``) with a constant comm delay of ``d`` ms
  from the study's grid, so every link's
  smallest delay is D = d / dt steps and each agent sends D states per message
  (:mod:`agents.node.lockstep`): ``lockstep_steps_per_s_<d>ms_batched`` and
  ``..._unbatched`` (``run.lookahead = false``), alternating as above; the bare pattern
  made to batch the same way (each process sends its B states in one message and
  step k waits for the neighbours' step k - B + 1), ``pattern_steps_per_s_<d>ms_batched``;
  and the ratios ``lookahead_<d>ms_batched_over_unbatched`` and
  ``lookahead_<d>ms_over_pattern_batched``, ``states_per_message_<d>ms`` the B used.

A run's rate is its agents' median of steps over wall time, from passing the
start barrier to the last step (process start-up is excluded); each key is the
median over ``--repeats`` runs.

A run whose processes do not all pass the start barrier (:class:`StartFailed`) is
started again, once (:func:`retry_start`); each such retry is listed in
``start_retries`` with what failed. A second failure, or a run that fails after
its start, ends the benchmark with the error.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from agents.node.stepprofile import ENV as STEP_PROFILE_ENV
from agents.node.stepprofile import breakdown_us
from sim.bench.common import EXAMPLES, IMPAIRMENTS, judge, scenario_toml, stderr_log
from sim.bench.lookahead import AHEAD_RUNS_OF, AHEAD_SERIES, lookahead_figures, lookahead_runs, pattern_batched
from sim.net.launch import launch
from sim.net.options import SECURE_DEFAULT
from sim.net.ports import free_port, free_ports
from sim.net.processes import ONE_WORKER_ENV, Child, child_env, spawn, stop_children, wait_listening
from sim.scenario.model import load

TARGETS = {
    "lockstep_steps_per_s_router": (">=", 2000.0),
    "lockstep_steps_per_s_peer": (">=", 2500.0),
    "lockstep_steps_per_s_32": (">=", 400.0),
    "lockstep_step_over_rtt": ("<=", 1.5),
    "agent_rss_mb": ("<=", 60.0),
    "paper_100s_wall_s": ("<=", 50.0),
    "secure_over_plain": (">=", 0.9),  # what secure-by-default may cost: at most 10 % of lockstep steps/s
    "impaired_over_clean_net": (">=", 0.9),  # what applying the comm impairments may cost an agent
    # lockstep agents close to the bare message pattern of the same invocation (what the agent adds)
    "lockstep_over_pattern_router": (">=", 0.8),
    "lockstep_over_pattern_peer": (">=", 0.8),
    "lockstep_over_pattern_32": (">=", 0.8),
    "agent_cpu_over_pattern": ("<=", 1.5),  # an agent's CPU per step against the pattern process's
}
_RTT_PAYLOAD = 64
_STAMP = struct.Struct("<d")  # the agents' attachment: their send time
PATTERN_UP = "all {n} up"  # what a pattern process says on stderr once past its start barrier


# What bench_net measures, one list of runs each; ``{key}_runs`` lists the runs of each figure key.
SERIES = (
    "raw_rtt_s",
    "2",
    "router",
    "peer",
    "32",
    "rss",
    "p_router",
    "p_peer",
    "p_32",
    "secure",
    "plain",
    "clean",
    "impaired",
    "cpu",
    "p_cpu",
    *AHEAD_SERIES,
)
RUNS_OF = {
    "raw_rtt_s": "raw_rtt_s",
    "lockstep_steps_per_s_2": "2",
    "lockstep_steps_per_s_router": "router",
    "lockstep_steps_per_s_peer": "peer",
    "lockstep_steps_per_s_32": "32",
    "agent_rss_mb": "rss",
    "pattern_steps_per_s_router": "p_router",
    "pattern_steps_per_s_peer": "p_peer",
    "pattern_steps_per_s_32": "p_32",
    "lockstep_steps_per_s_router_secure": "secure",
    "lockstep_steps_per_s_router_plain": "plain",
    "lockstep_steps_per_s_router_impaired": "impaired",
    "lockstep_steps_per_s_router_clean": "clean",
    "agent_cpu_per_step_us": "cpu",
    "pattern_cpu_per_step_us": "p_cpu",
    **AHEAD_RUNS_OF,
}


class StartFailed(RuntimeError):
    """A benchmark run whose processes did not all pass the start barrier (they never stepped)."""


def retry_start(what: str, run: Callable[[], Any], retries: list[dict[str, str]], say: Callable[[str], None]) -> Any:
    """Call ``run()``; if its start fails (:class:`StartFailed`), say so, note it in ``retries`` and call it once more.

    A second failure is raised: a start that fails twice in a row is a fault to look into, not bad luck.
    """
    try:
        return run()
    except StartFailed as exc:
        retries.append({"run": what, "error": str(exc)})
        say(f"    start failed ({exc}); starting it again, once")
        return run()


# --------------------------------------------------------------------------- scenarios
def two_agent_toml() -> str:
    """Two agents of the paper's example (a single and a double integrator) joined by one edge."""
    return scenario_toml(
        "bench-2",
        [("single", (8.0, 0.0), 1.0), ("double", (10.0, 6.0), 3.0)],
        "edges = [[1, 2]]",
    )


def random_graph_toml(n: int = 32, mean_degree: float = 4.0) -> str:
    """``n`` agents, kinds in turn single, double, Euler-Lagrange, on a random connected graph."""
    kinds = ("single", "double", "euler-lagrange")
    agents = [(kinds[i % 3], (8.0 + i, 3.0 * (i % 6)), 1.0 + (i % 6)) for i in range(n)]
    return scenario_toml(f"bench-{n}", agents, f'kind = "random"\nmean_degree = {mean_degree}\nseed = 0')


# --------------------------------------------------------------------------- measurements
def lockstep_rate(
    scenario: Path,
    overrides: list[str],
    topology: str,
    work: Path,
    secure: bool | None = None,
    profile: bool = False,
) -> tuple[float, float, float, dict[str, float] | None]:
    """One networked lockstep run: median agent steps per second, peak RSS (MB), CPU per step (us), profile.

    ``secure`` as :func:`sim.net.launch.launch` takes it (None: the default).
    ``profile``: the agents run with the step profile on (:data:`agents.node.stepprofile.ENV`),
    and the last item is the median over agents of each part of its breakdown
    (:func:`agents.node.stepprofile.breakdown_us`); None otherwise.
    Raises :class:`StartFailed` when an agent never passed the start barrier (its
    file has no ``wall_start``, or it wrote none), RuntimeError for a run that
    started and did not complete.
    """
    out = Path(tempfile.mkdtemp(dir=work, prefix="run-"))
    before = os.environ.get(STEP_PROFILE_ENV)
    if profile:  # the agents inherit the launcher's environment
        os.environ[STEP_PROFILE_ENV] = "1"
    else:
        os.environ.pop(STEP_PROFILE_ENV, None)
    try:
        summ = launch(
            scenario, overrides, out=out, topology=topology, record=False, figure=False, log=lambda m: None,
            secure=secure,
        )  # fmt: skip
    finally:
        if before is None:
            os.environ.pop(STEP_PROFILE_ENV, None)
        else:
            os.environ[STEP_PROFILE_ENV] = before
    if not summ["complete"]:
        stepped = set()
        for f in (out / "agents").glob("agent-*.npz"):
            with np.load(f) as z:
                if np.isfinite(float(z["wall_start"])):
                    stepped.add(f.stem.removeprefix("agent-"))
        never = sorted(set(summ["processes"]) - stepped, key=int)
        what = f"benchmark run {scenario.name} ({topology})"
        if never:
            details = "; ".join(f"{i}: {summ['processes'][i].get('detail', '')}" for i in never)
            raise StartFailed(f"{what}: agent(s) {', '.join(never)} never passed the start barrier ({details}); {out}")
        raise RuntimeError(f"{what} did not complete: {summ['processes']}")
    rates, rss, cpu, parts = [], [], [], []
    for f in sorted((out / "agents").glob("agent-*.npz")):
        with np.load(f) as z:
            rates.append(int(z["steps_done"]) / float(z["wall_time_s"]))
            rss.append(float(z["max_rss_mb"]))
            cpu.append(1e6 * float(z["cpu_time_s"]) / max(1, int(z["steps_done"])))
            if profile:
                parts.append(breakdown_us({k: z[k] for k in z.files}))
    prof = median_parts([p for p in parts if p is not None]) if profile else None
    return statistics.median(rates), statistics.median(rss), statistics.median(cpu), prof


def median_parts(parts: list[dict[str, float]]) -> dict[str, float] | None:
    """The median of each key over several breakdowns (:func:`agents.node.stepprofile.breakdown_us`); None for none."""
    if not parts:
        return None
    return {k: statistics.median(p[k] for p in parts) for k in parts[0]}


def raw_rtt(work: Path, n: int = 2000) -> float:
    """Median round trip of a small message between two processes through a router."""
    log_dir = Path(tempfile.mkdtemp(dir=work, prefix="rtt-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    me = [sys.executable, "-m", "sim.bench.net"]
    router = spawn("router", [sys.executable, "-m", "sim.cli", "router", "--listen", ep], log_dir, ONE_WORKER_ENV)
    kids: list[Child] = [router]
    try:
        wait_listening(ep, router, timeout=20.0)
        kids.append(spawn("pong", [*me, "pong", ep], log_dir, ONE_WORKER_ENV))
        ping = subprocess.run(
            [*me, "ping", ep, str(n)], capture_output=True, text=True, timeout=120, env=child_env(ONE_WORKER_ENV)
        )
        if ping.returncode != 0:
            raise RuntimeError(f"ping failed: {ping.stderr.strip()}")
        return float(json.loads(ping.stdout)["rtt_s"])
    finally:
        stop_children(kids, 1.0)


def figures(runs: dict[str, list[float]], parts: list[dict[str, float]] | None = None) -> dict[str, Any]:
    """The figures of the module docstring from every run of each series (:data:`SERIES`): medians and ratios.

    ``parts``: the step profile of each repeat (:func:`lockstep_rate`'s last item).
    """
    out: dict[str, Any] = {}
    med = {k: statistics.median(v) for k, v in runs.items()}
    out["raw_rtt_s"] = med["raw_rtt_s"]
    out["lockstep_steps_per_s_2"] = med["2"]
    out["lockstep_step_over_rtt"] = (1.0 / med["2"]) / med["raw_rtt_s"]
    out["lockstep_steps_per_s_router"] = med["router"]
    out["lockstep_steps_per_s_peer"] = med["peer"]
    out["paper_100s_wall_s"] = 100_000 / med["router"]
    out["lockstep_steps_per_s_32"] = med["32"]
    out["agent_rss_mb"] = med["rss"]
    out["pattern_steps_per_s_router"] = med["p_router"]
    out["pattern_steps_per_s_peer"] = med["p_peer"]
    out["pattern_steps_per_s_32"] = med["p_32"]
    out["lockstep_over_pattern_router"] = med["router"] / med["p_router"]
    out["lockstep_over_pattern_peer"] = med["peer"] / med["p_peer"]
    out["lockstep_over_pattern_32"] = med["32"] / med["p_32"]
    out["lockstep_steps_per_s_router_secure"] = med["secure"]
    out["lockstep_steps_per_s_router_plain"] = med["plain"]
    out["secure_over_plain"] = med["secure"] / med["plain"]
    out["secure_default"] = SECURE_DEFAULT
    out["lockstep_steps_per_s_router_impaired"] = med["impaired"]
    out["lockstep_steps_per_s_router_clean"] = med["clean"]
    out["impaired_over_clean_net"] = med["impaired"] / med["clean"]
    out["agent_cpu_per_step_us"] = med["cpu"]
    out["pattern_cpu_per_step_us"] = med["p_cpu"]
    out["agent_cpu_over_pattern"] = med["cpu"] / med["p_cpu"]
    out["agent_cpu_per_step_parts_us"] = median_parts(parts or [])
    out.update(lookahead_figures(med))
    for k, src in RUNS_OF.items():
        out[f"{k}_runs"] = runs[src]
    return out


def bench_net(args: argparse.Namespace, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the workloads of the module docstring; medians, targets and the machine.

    Parameters
    ----------
    args : argparse.Namespace
        ``repeats`` (runs per measurement) and ``quick`` (shorter runs, one repeat,
        targets not judged).
    log : callable, optional
        Progress lines (default: stderr unless ``args.json``).
    """
    quiet = getattr(args, "json", False)
    say = log or stderr_log(quiet)
    quick = bool(args.quick)
    rep = 1 if quick else max(1, int(args.repeats))
    T6, T2, T32 = (1.0, 1.0, 0.3) if quick else (5.0, 5.0, 2.0)
    retries: list[dict[str, str]] = []

    def rate(what: str, run: Callable[[], Any]) -> Any:
        return retry_start(what, run, retries, say)

    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="hetdat-bench-net-") as tmp:
        work = Path(tmp)
        s2 = work / "bench-2.toml"
        s2.write_text(two_agent_toml())
        s32 = work / "bench-32.toml"
        s32.write_text(random_graph_toml())
        scn32 = load(s32)
        g32 = {i: list(scn32.agent(i).neighbours) for i in scn32.ids}
        runs: dict[str, list[float]] = {k: [] for k in SERIES}
        parts: list[dict[str, float]] = []
        cpus: list[float] = []  # a pattern run's processes' CPU per step, us
        for r in range(rep):
            say(f"[{r + 1}/{rep}] raw round trip through the router ...")
            runs["raw_rtt_s"].append(raw_rtt(work, 500 if quick else 2000))
            say(f"[{r + 1}/{rep}] 2 agents, lockstep, router, T = {T2:g} s ...")
            runs["2"].append(rate("2 agents, router", partial(lockstep_rate, s2, [f"run.T={T2}"], "router", work))[0])
            paper = EXAMPLES / "paper-filter.toml"
            sets6 = [f"run.T={T6}", "run.tail_from=0"]
            for topo in ("router", "peer"):
                say(f"[{r + 1}/{rep}] paper example (6 agents), lockstep, {topo}, T = {T6:g} s ...")
                steps_per_s, rss, cpu, _ = rate(f"paper, {topo}", partial(lockstep_rate, paper, sets6, topo, work))
                runs[topo].append(steps_per_s)
                runs["rss"].append(rss)
                if topo == "router":
                    runs["cpu"].append(cpu)
            say(f"[{r + 1}/{rep}] paper example (6 agents), lockstep, router, step profile on, T = {T6:g} s ...")
            one = partial(lockstep_rate, paper, sets6, "router", work, profile=True)
            prof = rate("paper, router, profiled", one)[3]
            if prof is not None:
                parts.append(prof)
            for secure in (True, False) if r % 2 == 0 else (False, True):
                what = "secure" if secure else "plain"
                say(f"[{r + 1}/{rep}] paper example (6 agents), lockstep, router, {what}, T = {T6:g} s ...")
                one = partial(lockstep_rate, paper, sets6, "router", work, secure=secure)
                runs[what].append(rate(f"paper, router, {what}", one)[0])
            for impaired in (True, False) if r % 2 == 0 else (False, True):
                what = "impaired" if impaired else "clean"
                say(f"[{r + 1}/{rep}] paper example (6 agents), lockstep, router, {what} comm, T = {T6:g} s ...")
                sets = sets6 + (IMPAIRMENTS[2] if impaired else [])
                one = partial(lockstep_rate, paper, sets, "router", work)
                runs[what].append(rate(f"paper, router, {what}", one)[0])
            say(f"[{r + 1}/{rep}] 32 agents, random graph of mean degree 4, lockstep, router, T = {T32:g} s ...")
            one = partial(lockstep_rate, s32, [f"run.T={T32}"], "router", work)
            runs["32"].append(rate("32 agents, router", one)[0])
            for key, n, topo, steps, nb in (
                ("p_router", 6, "router", T6, None),
                ("p_peer", 6, "peer", T6, None),
                ("p_32", 32, "router", T32, g32),
            ):
                shape = "the 32 agents' graph" if nb else "a ring"
                say(f"[{r + 1}/{rep}] message pattern alone, {n} processes on {shape}, {topo} ...")
                one = partial(pattern_rate, n, topo, round(steps * 1000), work, nb, cpu=cpus)
                runs[key].append(rate(f"pattern, {n} processes, {topo}", one))
                if key == "p_router":
                    runs["p_cpu"].append(statistics.median(cpus))
                cpus.clear()
            ahead = partial(lockstep_rate, work=work), partial(pattern_rate, work=work)
            lookahead_runs(runs, (r, rep), round(T6 * 1000), rate, say, *ahead)
    out = figures(runs, parts)
    out["targets"] = judge(TARGETS, out, not quick)
    out["start_retries"] = retries
    out["quick"] = quick
    out["repeats"] = rep
    # The machine may be shared: its load average (1, 5, 15 min) when the runs began and ended.
    out["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(), "load": [load0, os.getloadavg()]}
    return out


def pattern_rate(
    n: int,
    topology: str,
    steps: int,
    work: Path,
    neighbours: dict[int, list[int]] | None = None,
    barrier_s: float = 60.0,
    on_start: Callable[[list[Child]], None] | None = None,
    cpu: list[float] | None = None,
    hz: float | None = None,
    lines: list[dict[str, Any]] | None = None,
    batch: int = 1,
) -> float:
    """The message pattern alone: ``n`` processes, lockstep (or realtime at ``hz``); their median steps per second.

    Parameters
    ----------
    n : int
    topology : {"router", "peer"}
    steps : int
    work : Path
        Folder for the processes' logs (``pattern-*/p<i>.log``).
    neighbours : dict, optional
        Maps each id 1..n to whom it waits for (default: the ring).
    barrier_s : float
        How long a process waits for the others' tokens before it gives up.
    on_start : callable, optional
        Called with the pattern processes once they are all started.
    cpu : list, optional
        Each process's CPU time per step (microseconds, all its threads) is appended to it.
    hz : float, optional
        Realtime instead of lockstep: each process takes a step every ``1 / hz``
        seconds on its own clock, publishes and takes what arrived without waiting
        for it, and counts its deadline misses (a step that ends after the next
        one was due), as an agent does (:mod:`agents.node.realtime`).
    lines : list, optional
        Each process's result line (``rate``, ``cpu_per_step_us``, ``steps``,
        ``misses``) is appended to it.
    batch : int
        Lockstep: each process sends ``batch`` steps' states in one message (an
        Algorithm 2 :class:`agents.wire.messages.FilterStates`), and its step k waits for
        its neighbours' step ``k - batch + 1``, as lookahead agents do (:mod:`agents.node.lockstep`).

    Raises
    ------
    StartFailed
        A process never passed the start barrier (it never said :data:`PATTERN_UP`).
    RuntimeError
        A run that started and then failed or stalled.
    """
    nbrs = neighbours or {i: sorted({(i - 2) % n + 1, i % n + 1} - {i}) for i in range(1, n + 1)}
    log_dir = Path(tempfile.mkdtemp(dir=work, prefix="pattern-"))
    me = [sys.executable, "-m", "sim.bench.net", "pattern"]
    kids: list[Child] = []
    try:
        if topology == "router":
            ep = f"tcp/127.0.0.1:{free_port()}"
            router = spawn(
                "router", [sys.executable, "-m", "sim.cli", "router", "--listen", ep], log_dir, ONE_WORKER_ENV
            )
            kids.append(router)
            wait_listening(ep, router, timeout=20.0)
            eps = {i: ([ep], []) for i in range(1, n + 1)}
        else:
            own = {i: f"tcp/127.0.0.1:{port}" for i, port in enumerate(free_ports(n), 1)}
            eps = {i: ([own[j] for j in range(1, i)], [own[i]]) for i in own}
        mode = "client" if topology == "router" else "peer"
        procs: list[Child] = []
        for i in eps:
            args = [*me, str(i), str(n), mode, json.dumps([*eps[i], nbrs[i]]), str(steps), str(barrier_s)]
            if hz is not None or batch != 1:
                args.append(repr(float(hz)) if hz is not None else "-")
            if batch != 1:
                args.append(str(int(batch)))
            procs.append(spawn(f"p{i}", args, log_dir, ONE_WORKER_ENV))
            kids.append(procs[-1])  # stopped in the finally clause even if a later spawn fails
        if on_start is not None:
            on_start(procs)
        deadline = time.monotonic() + 60 + barrier_s
        while any(c.alive for c in procs):
            failed = [c for c in procs if not c.alive and c.proc.returncode != 0]
            if failed:  # its neighbours would wait for it for ever
                raise _pattern_failure(procs, failed[0], n, topology)
            if time.monotonic() > deadline:
                raise _pattern_failure(procs, None, n, topology)
            time.sleep(0.05)
        if any(c.proc.returncode != 0 for c in procs):
            raise _pattern_failure(procs, next(c for c in procs if c.proc.returncode != 0), n, topology)
        got = [_rate_line(c) for c in procs]
        if cpu is not None:
            cpu.extend(float(ln["cpu_per_step_us"]) for ln in got)
        if lines is not None:
            lines.extend(got)
        return statistics.median(float(ln["rate"]) for ln in got)
    finally:
        stop_children(kids, 1.0)


def _pattern_failure(procs: list[Child], failed: Child | None, n: int, topology: str) -> RuntimeError:
    """The error of a pattern run that went wrong: :class:`StartFailed` if a process never passed its barrier."""
    up = PATTERN_UP.format(n=n)
    never = [c.name for c in procs if up not in c.log.read_text(errors="replace")]
    what = (
        f"pattern process {failed.name} ({topology}) failed: {failed.tail()}"
        if failed is not None
        else f"the message pattern ({n}, {topology}) did not finish in time"
    )
    if never:
        return StartFailed(f"{what}; never up: {', '.join(never)}")
    return RuntimeError(what)


def _rate_line(c: Child) -> dict[str, Any]:
    """The ``{"rate": ...}`` line a pattern process printed (its log also holds its stderr), parsed."""
    for line in reversed(c.log.read_text(errors="replace").splitlines()):
        if line.startswith('{"rate"'):
            return dict(json.loads(line))
    raise RuntimeError(f"pattern process {c.name} printed no rate: {c.tail()}")


def _pattern(
    i: int, n: int, mode: str, eps: str, steps: int, barrier_s: float = 60.0, hz: float | None = None, batch: int = 1
) -> int:
    """One process of the bare message pattern: publish a filter message per step, wait for every neighbour's.

    The entry point of ``python -m sim.bench.net pattern I N MODE ENDPOINTS STEPS [BARRIER_S [HZ|- [BATCH]]]``,
    which :func:`pattern_rate` starts; ``ENDPOINTS`` is the JSON ``[connect, listen, neighbours]``.
    Once every process's token is seen it says :data:`PATTERN_UP` on stderr. With ``HZ`` it steps
    in realtime instead, with ``BATCH`` it sends that many steps per message (see :func:`pattern_rate`).
    """
    import threading

    import msgpack
    import zenoh

    from agents.node.process import await_peer_links
    from agents.transport.session import zenoh_config
    from agents.wire import messages as wire

    connect, listen, nbrs = json.loads(eps)
    # Realtime on the ordinary, batching transport, as a realtime agent's session
    # (agents.node.process.agent_zenoh_config).
    with zenoh.open(zenoh_config(mode, connect, listen, lowlatency=hz is None)) as session:
        if mode == "peer":
            await_peer_links(session, len(connect), 20.0, threading.Event())
        pub = session.declare_publisher(
            f"bench/pattern/{i}", congestion_control=zenoh.CongestionControl.BLOCK, express=False
        )
        subs = [session.declare_subscriber(f"bench/pattern/{j}", zenoh.handlers.FifoChannel(1024)) for j in nbrs]
        token = session.liveliness().declare_token(f"bench/pattern-alive/{i}")
        deadline = time.monotonic() + barrier_s  # 32 interpreters starting on two cores take a while
        seen: set[str] = set()
        while len(seen) < n:
            replies = session.liveliness().get("bench/pattern-alive/*", timeout=1.0)
            seen = {str(r.ok.key_expr) for r in replies if r.ok is not None}
            if time.monotonic() > deadline:
                missing = sorted(set(range(1, n + 1)) - {int(k.rsplit("/", 1)[1]) for k in seen})
                print(f"the other pattern processes did not come up: {missing} within {barrier_s:g} s", file=sys.stderr)
                return 1
            time.sleep(0.02)
        print(f"pattern {i}: {PATTERN_UP.format(n=n)}", file=sys.stderr, flush=True)
        # Seeing every token does not mean our session has heard of every subscriber yet, and a
        # publication nobody is known to want is not sent: with no resend (the agents have one),
        # the first step could wait for ever. Let the declarations settle.
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        bufs: list[dict[int, Any]] = [{} for _ in nbrs]
        p, q = [1.0, 2.0], [0.5, 0.25]
        t0, cpu0, misses = time.perf_counter(), _cpu(), 0
        if hz is not None:
            misses = _pattern_realtime(i, pub, subs, steps, 1.0 / hz)
        elif batch != 1:
            pattern_batched(i, pub, subs, steps, batch)
        for k in range(steps if hz is None and batch == 1 else 0):
            pub.put(wire.encode_filter(i, k, k * 1e-3, p, q, 3.0), attachment=_STAMP.pack(time.time()))
            for sub, buf in zip(subs, bufs, strict=True):
                while k not in buf:
                    msg = msgpack.unpackb(sub.recv().payload.to_bytes(), use_list=False)
                    buf[msg[3]] = msg
                del buf[k]
        rate, cpu = steps / (time.perf_counter() - t0), (_cpu() - cpu0) / steps
        time.sleep(0.3)  # our last message reaches the slower neighbours before the session closes
        token.undeclare()
    print(json.dumps({"rate": rate, "cpu_per_step_us": 1e6 * cpu, "steps": steps, "misses": misses}), flush=True)
    return 0


def _pattern_realtime(i: int, pub: Any, subs: list[Any], steps: int, tick: float) -> int:
    """The realtime pattern's steps: at each due time publish, then take what arrived; the deadline misses."""
    import msgpack

    from agents.wire import messages as wire

    p, q = [1.0, 2.0], [0.5, 0.25]
    epoch, misses = time.monotonic() + tick, 0
    for k in range(steps):
        while (wait := epoch + k * tick - time.monotonic()) > 0:
            time.sleep(wait)
        pub.put(wire.encode_filter(i, k, k * tick, p, q, 3.0), attachment=_STAMP.pack(time.time()))
        for sub in subs:
            while (s := sub.try_recv()) is not None:
                msgpack.unpackb(s.payload.to_bytes(), use_list=False)
        if time.monotonic() > epoch + (k + 1) * tick:
            misses += 1
    return misses


def _cpu() -> float:
    """CPU time of this process so far, all its threads (what an agent's ``cpu_time_s`` counts), seconds."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


# --------------------------------------------------------------------------- ping-pong processes
def _pingpong(role: str, ep: str, n: int) -> int:
    """``pong``: echo ``bench/ping`` to ``bench/pong`` until told to stop; ``ping``: time ``n`` round trips."""
    import zenoh

    from agents.transport.session import zenoh_config

    mine, theirs = ("bench/ping", "bench/pong") if role == "ping" else ("bench/pong", "bench/ping")
    with zenoh.open(zenoh_config("client", [ep])) as session:
        pub = session.declare_publisher(mine, congestion_control=zenoh.CongestionControl.BLOCK, express=False)
        sub = session.declare_subscriber(theirs, zenoh.handlers.FifoChannel(1024))
        if role == "pong":
            token = session.liveliness().declare_token("bench/pong-ready")  # held: dropping it undeclares it
            while True:
                payload = sub.recv().payload.to_bytes()
                pub.put(payload)
                if payload == b"stop":
                    token.undeclare()
                    return 0
        deadline = time.monotonic() + 30
        while not any(r.ok is not None for r in session.liveliness().get("bench/pong-ready", timeout=1.0)):
            if time.monotonic() > deadline:
                print("no pong", file=sys.stderr)
                return 1
        payload = b"x" * _RTT_PAYLOAD
        for _ in range(50):  # warm up the route
            pub.put(payload)
            sub.recv()
        rtts = []
        for _ in range(n):
            t0 = time.perf_counter()
            pub.put(payload)
            sub.recv()
            rtts.append(time.perf_counter() - t0)
        pub.put(b"stop")
        sub.recv()
    print(json.dumps({"rtt_s": statistics.median(rtts), "n": n}))
    return 0


if __name__ == "__main__":
    if sys.argv[1] == "pattern":
        barrier = float(sys.argv[7]) if len(sys.argv) > 7 else 60.0
        hz = float(sys.argv[8]) if len(sys.argv) > 8 and sys.argv[8] != "-" else None
        batch = int(sys.argv[9]) if len(sys.argv) > 9 else 1
        a = sys.argv
        sys.exit(_pattern(int(a[2]), int(a[3]), a[4], a[5], int(a[6]), barrier, hz, batch))
    sys.exit(_pingpong(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 0))
