"""What a run will cost before it starts: memory it allocates and steps it takes; refuse what cannot run.

A scenario can be valid and still impossible on this machine: ``T = 1e9, dt = 1e-6``
records 1e10 samples, and the engine would allocate them (terabytes) up front;
a networked run would have each agent grow its sample lists until the machine
swaps. :func:`estimate` counts, from the scenario alone, the arrays the run
allocates (the formula is in its docstring), and :func:`check` compares the
total with the memory available now and refuses, with one line naming the
largest part and the fix, before anything is allocated or started.

A team too big for the machine is refused earlier still: :func:`prescan` reads a
scenario file's agent count and graph without parsing its agents (a file of a
million agents takes minutes and gigabytes to parse), and :func:`check_team`
weighs agents, links, processes, memory and message rate against the machine
(its memory and cores), before any process starts. ``--force`` tries anyway.

The estimate counts what the code allocates (checked against ``tracemalloc`` on
the examples, ``tests/test_bad_input.py``); it leaves out the interpreter and
libraries of the process that is already running (they are already out of the
available memory) and allocations that do not grow with the run.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.channel.models import Delay
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario

MODES = ("sim", "run")
# Resident memory of a new OS process of a networked run (agent, router, recorder): Python, numpy, a Zenoh session.
PROCESS_BASELINE_BYTES = 60 * 2**20
# One small ndarray in an agent's per-sample lists costs its object header and the list's slot beyond its values.
SAMPLE_OBJECT_BYTES = 120
# A received message that waits for its drawn delay in an agent's receiver, with its bookkeeping.
MESSAGE_BYTES = 512
# The least a step costs (the compiled engine's, with a few agents): a run's time is at least steps x this.
STEP_FLOOR_S = 1e-6
# A run that cannot end within this even at STEP_FLOOR_S a step is refused.
MAX_RUN_S = 30 * 86400.0
# CPU seconds an agent process takes to start (imports, a Zenoh session); the start barrier waits timeout_s for all.
AGENT_START_CPU_S = 0.35
# CPU seconds one message costs across the run's processes (publish, the router's forward, decode and check).
MESSAGE_CPU_S = 20e-6
# Reference values the engine evaluates at once; the budget sizes a run's memory with the same chunk.
CHUNK_ELEMENTS = 1 << 20
# Steps per compiled call of the engine at most: progress and Ctrl-C are seen between calls, a few times a second.
CHUNK_STEPS = 8192
# A link's schedule per step counts as this many reference values in a chunk (a larger weight, shorter chunks
# of a large graph, costs more in calls than it saves in memory: docs/decisions.md).
LINK_CHUNK_WEIGHT = 2


def chunk_steps(steps: int, B: int, N: int, P: int, links: int) -> int:
    """Steps of one engine chunk: at most :data:`CHUNK_ELEMENTS` values of references and link schedules."""
    per_step = B * N * P + LINK_CHUNK_WEIGHT * links * B
    return max(1, min(steps, CHUNK_ELEMENTS // max(1, per_step), CHUNK_STEPS))


_FIX = {
    "samples": "raise run.sample_dt or shorten run.T",
    "steps": "shorten run.T or raise run.dt",
    "delays": "shorten the network delays or raise run.dt",
    "agents": "run fewer agents, or in process (hetdat sim)",
}


@dataclass(frozen=True)
class Estimate:
    """The memory a run allocates, by part and by phase.

    Attributes
    ----------
    parts : dict of str to int
        Bytes per part, e.g. ``"recorded samples"``.
    phases : dict of str to tuple of str
        The parts alive at once in each phase of the run (``"stepping"``,
        ``"results"``, ...); the run needs the largest phase.
    fixes : dict of str to str
        For each part, what makes it smaller (``"raise run.sample_dt or shorten run.T"``).
    n_steps : int
    n_samples : int
    """

    parts: dict[str, int]
    phases: dict[str, tuple[str, ...]]
    fixes: dict[str, str]
    n_steps: int
    n_samples: int

    def phase_bytes(self, phase: str) -> int:
        """Bytes alive at once in ``phase``."""
        return sum(self.parts[p] for p in self.phases[phase])

    @property
    def peak_phase(self) -> str:
        """The phase that needs the most memory."""
        return max(self.phases, key=self.phase_bytes)

    @property
    def total(self) -> int:
        """Bytes the run needs: those of its largest phase."""
        return self.phase_bytes(self.peak_phase)

    @property
    def largest(self) -> str:
        """The largest part of the largest phase."""
        return max(self.phases[self.peak_phase], key=lambda k: self.parts[k])


def n_steps_float(scn: Scenario) -> float:
    """``T / dt`` as a float: finite or ``inf``, never the OverflowError of ``round(inf)``."""
    return scn.run.T / scn.run.dt


def n_samples(n_steps: int, every: int) -> int:
    """Samples the engine records: every ``every`` steps from 0, plus the final state (as ``simulate_batch``)."""
    return n_steps // every + 1 + (1 if n_steps % every else 0)


def estimate(scn: Scenario, batch: int = 1, mode: str = "sim", figure: bool = True) -> Estimate:
    """Estimate the bytes a run of ``scn`` allocates.

    With ``S`` samples, ``N`` agents, ``B`` variants, position dimension ``P``,
    ``H`` the longest ``theta_hat``, ``F = 2P + H (+ 2P under Algorithm 2)`` the
    recorded values per agent per sample (``x, v, theta_hat (, p, q)``), ``M``
    directed edges and 8-byte floats:

    ``mode="sim"`` (the engine, :func:`sim.engine.batch.simulate_batch`), parts:

    - recorded samples: ``8 S N B F``, the ``rec_*`` arrays allocated up front;
    - result arrays: ``8 S N B (F + 2P) + 8 S``, the reordered copies of the
      samples and the references at the sample times (and their copy);
    - result temporaries: ``8 S N B max(7P - (F + 2P), 2P)``, what building the
      results adds at its peak: the references evaluated at the sample times
      (``r, vr, ar``, sines, cosines, arguments, products: 7P) before the copies,
      or ``ar`` and one reordering copy during them;
    - step chunks: ``8 K B (3 N P (+ N (P + 1) + M P))`` for the references of a
      chunk of ``K`` steps (and Algorithm 2's filter gains), which stay alive
      until the run ends, with ``K = min(n_steps, 2**20 // (B N P + 2 M B))`` as
      the engine takes it (``3 N P`` more when ``B > 1``: the references repeated
      over the batch);
    - chunk temporaries: ``8 K B 3 N P`` while a chunk is evaluated, and
      ``160 K M B`` of link schedule under impairments;
    - state: ``8 N B (30 P + 10) + 8 M B (4 P + 4)``, states, gains and edge terms;
    - delay ring (impaired links only): ``3 x 8 L N B (P + 1)``, the senders'
      values kept for the longest delay ``L`` steps (it grows by doubling);
    - writing the outputs, per variant, the largest of: the metrics'
      temporaries ``24 S N P``, the trajectory file's buffers
      ``5 min(8 S N max(P, H), 16 MiB)`` and matplotlib's copies of the plotted
      lines ``48 S N min(P, 2)``;

    and phases: stepping (recorded samples, step chunks and their temporaries,
    state, delay ring), results (recorded samples, result arrays and their
    temporaries, step chunks, state), outputs (result arrays, writing them).

    ``mode="run"`` (one OS process per agent, :func:`sim.net.launch.launch`), B = 1, parts:

    - agent processes: ``(N + 2) x 60 MB`` (the agents, the router and the recorder);
    - agent samples: per agent ``S (32 + n (120 + 16 w))`` over its ``n`` (3 or 5)
      per-sample arrays of ``w`` values: Python lists of small arrays, then one copy;
    - agent step logs: per agent ``12 n_steps d`` for the latency of each of its
      ``d`` neighbours' messages (and ``18 n_steps (2 + d)`` more in realtime:
      step lateness, start error and data ages), kept as float64, written as float32;
    - messages in flight (impaired links only): ``512`` bytes per message waiting
      for its delay, ``M L`` of them;
    - launcher samples: ``8 S N (2F + 7P)``, the arrays it assembles, the agents'
      files it holds and the references, and writing the outputs as above;
    - launcher step logs: ``20`` bytes per logged value it reads and sums;

    and phases: running (the agents' parts), assembling (the launcher's, once
    the agents have exited).

    Parameters
    ----------
    scn : Scenario
    batch : int
        Variants run at once (``mode="sim"`` only).
    mode : {"sim", "run"}
    figure : bool
        Whether ``trajectories.png`` is drawn.

    Raises
    ------
    ValueError
        For an unknown mode, a batch below 1, or a step count that is not finite.
    """
    if mode not in MODES:
        raise ValueError(f"mode: got {mode!r}; allowed: {', '.join(MODES)}")
    if batch < 1 or (mode == "run" and batch != 1):
        raise ValueError(f"batch: must be >= 1 (1 for a networked run), got {batch}")
    if not math.isfinite(n_steps_float(scn)):
        raise ValueError("run.T / run.dt is not finite")
    shape = _shape_of(scn, batch, figure)
    parts = _Parts()
    if mode == "sim":
        phases = _sim_phases(scn, shape, parts)
    else:
        phases = _run_phases(scn, shape, parts)
    return Estimate(parts.nbytes, phases, parts.fixes, shape.steps, shape.S)


@dataclass(frozen=True)
class _Shape:
    """The sizes :func:`estimate`'s formulas read, named as in its docstring."""

    steps: int
    S: int
    N: int
    B: int
    P: int
    F: int
    M: int
    alg2: bool
    impaired: bool
    ring: int  # the longest delay in steps, plus one (0 on ideal links)
    value: int  # bytes of one recorded value of every agent and variant over the run
    writing: int  # bytes of writing the outputs, all variants


def _shape_of(scn: Scenario, batch: int, figure: bool) -> _Shape:
    """The sizes of a run of ``scn`` with ``batch`` variants."""
    run = scn.run
    steps, every = run.n_steps, run.sample_every
    S = n_samples(steps, every)
    N, B, P = len(scn.agents), batch, scn.dim
    alg2 = scn.algorithm == 2
    H = max((len(a.theta_hat0) for a in scn.agents), default=0) or 1
    F = 2 * P + H + (2 * P if alg2 else 0)
    M = sum(len(a.neighbours) for a in scn.agents)
    impaired = not all(lk.ideal for lk in scn.links())
    value = 8 * S * N * B
    writing = B * max(24 * S * N * P, 5 * min(8 * S * N * max(P, H), 16 * 2**20), 48 * S * N * min(P, 2) * figure)
    ring = _max_delay_steps(scn) + 1 if impaired else 0
    return _Shape(steps, S, N, B, P, F, M, alg2, impaired, ring, value, writing)


class _Parts:
    """An estimate's parts as they are added: the bytes and the fix of each, in order."""

    def __init__(self) -> None:
        self.nbytes: dict[str, int] = {}
        self.fixes: dict[str, str] = {}

    def add(self, name: str, nbytes: float, fix: str) -> str:
        """Add the part ``name`` of ``nbytes`` bytes, made smaller by ``_FIX[fix]``; return its name."""
        self.nbytes[name] = int(nbytes)
        self.fixes[name] = _FIX[fix]
        return name


def _sim_phases(scn: Scenario, sh: _Shape, parts: _Parts) -> dict[str, tuple[str, ...]]:
    """The parts of an in-process run (:func:`estimate`, ``mode="sim"``) and the phases they are alive in."""
    add = parts.add
    S, N, B, P, F, M, impaired, value = sh.S, sh.N, sh.B, sh.P, sh.F, sh.M, sh.impaired, sh.value
    rec = add("recorded samples", value * F, "samples")
    res = add("result arrays", value * (F + 2 * P) + 8 * S, "samples")
    res_tmp = add("result temporaries", value * max(7 * P - (F + 2 * P), 2 * P), "samples")
    out = add("writing the outputs", sh.writing, "samples")
    K = chunk_steps(sh.steps, B, N, P, M if impaired else 0)  # the engine's chunk
    refs = (3 if B == 1 else 6) * N * P
    filt = N * (P + 1) + (M * P if scn.options.coupling == "edge" and not impaired else 0) if sh.alg2 else 0
    chunk = add("step chunks", 8 * K * B * (refs + filt), "agents")
    chunk_tmp = add("chunk temporaries", 8 * K * B * 3 * N * P + (160 * K * M * B if impaired else 0), "agents")
    state = add("state", 8 * N * B * (30 * P + 10) + 8 * M * B * (4 * P + 4), "agents")
    stepping = (rec, chunk, chunk_tmp, state)
    if impaired:
        stepping += (add("delay ring", 3 * 8 * sh.ring * N * B * (P + 1), "delays"),)
    return {"stepping": stepping, "results": (rec, res, res_tmp, chunk, state), "outputs": (res, out)}


def _run_phases(scn: Scenario, sh: _Shape, parts: _Parts) -> dict[str, tuple[str, ...]]:
    """The parts of a networked run (:func:`estimate`, ``mode="run"``) and the phases they are alive in."""
    add = parts.add
    steps, S, N, P, F = sh.steps, sh.S, sh.N, sh.P, sh.F
    realtime = scn.run.mode == "realtime"
    agent_samples = agent_logs = logged = 0
    for a in scn.agents:
        widths = [P, P, len(a.theta_hat0)] + ([P, P] if sh.alg2 else [])
        agent_samples += S * (32 + sum(SAMPLE_OBJECT_BYTES + 16 * w for w in widths))
        d = len(a.neighbours)
        values = steps * d + (steps * (2 + d) if realtime else 0)
        agent_logs += 12 * values + (6 * steps * (2 + d) if realtime else 0)
        logged += values
    running = (
        add("agent processes", (N + 2) * PROCESS_BASELINE_BYTES, "agents"),
        add("agent samples", agent_samples, "samples"),
        add("agent step logs", agent_logs, "steps"),
    )
    if sh.impaired:
        running += (add("messages in flight", MESSAGE_BYTES * sh.M * sh.ring, "delays"),)
    assembling = (
        add("launcher samples", 8 * S * N * (2 * F + 7 * P) + sh.writing, "samples"),
        add("launcher step logs", 20 * logged, "steps"),
    )
    return {"running": running, "assembling": assembling}


def estimate_bytes(scn: Scenario, batch: int = 1, mode: str = "sim", figure: bool = True) -> int:
    """Total bytes of :func:`estimate`."""
    return estimate(scn, batch, mode, figure).total


def _max_delay_steps(scn: Scenario) -> int:
    """Steps of the longest delay a run is likely to draw on any link, at most the run's length.

    Bounded kinds give their bound; a normal delay ``mean + std sqrt(2 ln n)`` and an
    uncapped Pareto ``scale n ** (1 / shape)``, about the largest of its ``n`` draws
    (one per message of the link). A copy that would arrive after the run is never kept.
    """
    run = scn.run
    n = max(2.0, float(run.n_steps))
    longest = 0.0
    for lk in scn.links():
        longest = max(longest, _delay_bound(lk.model.delay, n))
    return int(min(longest, run.T) / run.dt)


def _delay_bound(d: Delay, n: float) -> float:
    if d.kind == "constant":
        return d.value
    if d.kind == "uniform":
        return d.high
    if d.kind == "empirical":
        return max(d.samples, default=0.0)
    if d.kind == "normal":
        return d.mean + d.std * math.sqrt(2.0 * math.log(n))
    return min(d.cap, d.scale * n ** (1.0 / d.shape))  # pareto


def available_bytes() -> int | None:
    """Memory available to a new allocation now: ``MemAvailable``, within the cgroup's limit; None if unknown.

    ``MemAvailable`` counts the page cache the kernel can drop, which the free page count
    (``SC_AVPHYS_PAGES``, the fallback) does not; in a container the cgroup's limit is
    what the kernel enforces, whatever the host has.
    """
    avail: int | None = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    room = _cgroup_room()
    if room is not None:
        avail = room if avail is None else min(avail, room)
    return avail


def _cgroup_room() -> int | None:
    """The cgroup v2 ``memory.max`` less what the group uses that the kernel cannot reclaim; None without a limit."""
    base = Path("/sys/fs/cgroup")
    try:
        limit = (base / "memory.max").read_text().strip()
        if limit == "max":
            return None
        used = int((base / "memory.current").read_text())
        stat = dict(line.split() for line in (base / "memory.stat").read_text().splitlines() if line.count(" ") == 1)
        used -= int(stat.get("inactive_file", 0))
        return max(0, int(limit) - used)
    except (OSError, ValueError):
        return None


def human(n: float) -> str:
    """Bytes in binary units: ``'74.5 GiB'``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"  # pragma: no cover - the loop returns


def check(
    scn: Scenario,
    batch: int = 1,
    mode: str = "sim",
    figure: bool = True,
    available: int | None = None,
    force: bool = False,
) -> Estimate:
    """Refuse a run this machine cannot hold in memory, or that could not end in ``MAX_RUN_S``.

    Parameters
    ----------
    scn : Scenario
    batch, mode, figure
        As :func:`estimate`.
    available : int, optional
        Bytes available; default :func:`available_bytes` (the memory check is
        skipped when that is unknown).
    force : bool
        Skip :func:`check_team` (``--force``): try a team the machine likely cannot run.

    Returns
    -------
    Estimate
        The estimate of a run that may go ahead.

    Raises
    ------
    ScenarioError
        One line: the estimate, what is available and the fix; or the step count
        and the least time it takes.
    """
    run = scn.run
    steps = n_steps_float(scn)
    if not math.isfinite(steps):
        raise ScenarioError(
            f"run.dt: T / dt = {run.T!r} / {run.dt!r} is too many steps to count; shorten run.T or raise run.dt"
        )
    avail = available_bytes() if available is None else available
    if mode == "run" and not force:
        check_team(team_of(scn), "run", avail)
    est = estimate(scn, batch, mode, figure)
    if avail is not None and est.total > avail:
        big = est.largest
        raise ScenarioError(
            f"run: needs about {human(est.total)} of memory for {_count(est.n_samples)} samples of "
            f"{len(scn.agents)} agents over {_count(est.n_steps)} steps (the largest part, {big}: "
            f"{human(est.parts[big])}) but {human(avail)} is available; {est.fixes[big]}"
        )
    least = est.n_steps * STEP_FLOOR_S
    if least > MAX_RUN_S:
        raise ScenarioError(
            f"run.dt: T / dt = {_count(est.n_steps)} steps would take at least {_duration(least)} even at "
            f"{STEP_FLOOR_S * 1e6:g} us a step; shorten run.T or raise run.dt"
        )
    return est


@dataclass(frozen=True)
class Team:
    """What a run asks of the machine, counted without parsing its agents (:func:`prescan`) or from a scenario.

    Attributes
    ----------
    n_agents, n_links : int
        Agents, and directed links (each edge twice; 0 when the graph is not known yet).
    dt, timeout_s : float
    realtime : bool
    n_samples : int or None
        Samples the run records (None: not known).
    """

    n_agents: int
    n_links: int
    dt: float
    timeout_s: float
    realtime: bool
    n_samples: int | None = None


def cores() -> int:
    """CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _links_of(graph: Any, n: int) -> int:
    """Directed links of a ``[graph]`` table over ``n`` agents (0 if it cannot be told)."""
    if not isinstance(graph, dict):
        return 0
    if isinstance(graph.get("edges"), list):
        return 2 * len(graph["edges"])
    kind = graph.get("kind")
    if kind == "complete":
        return n * (n - 1)
    if kind == "ring":
        return 2 * n if n > 2 else 2 * (n - 1)
    if kind in ("path", "star"):
        return 2 * max(0, n - 1)
    if kind == "random":
        deg = graph.get("mean_degree", min(4.0, n - 1.0))
        return int(n * deg) if isinstance(deg, int | float) else 0
    return 0


def prescan(path: str | Path, overrides: Sequence[str] = ()) -> Team | None:
    """The team of a scenario file, from its ``[[agents]]`` headers and what comes before the first of them.

    Only the head of the file (``[run]``, ``[graph]``, ...) is parsed; the agents are
    counted, not parsed. None when the file cannot be read or its head is not
    TOML on its own (:func:`sim.scenario.model.load` then says what is wrong).
    ``--set`` items of ``run.*`` and ``graph.*`` are applied to the head.
    """
    from sim.scenario.overrides import apply_override

    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    first = data.find(b"[[agents]]")
    head_bytes = data if first < 0 else data[:first]
    try:
        head = tomllib.loads(head_bytes.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    for item in overrides:
        if item.split("=", 1)[0].split(".")[0] in ("run", "graph"):
            try:
                apply_override(head, item)
            except (ScenarioError, ValueError, TypeError):
                return None
    n = data.count(b"[[agents]]")
    run = head.get("run") if isinstance(head.get("run"), dict) else {}
    dt, T = run.get("dt", 1e-3), run.get("T", 10.0)
    timeout = run.get("timeout_s", 10.0)
    if not all(isinstance(v, int | float) and v > 0 for v in (dt, T, timeout)):
        return None
    sample = run.get("sample_dt", dt)
    every = max(1, round(sample / dt)) if isinstance(sample, int | float) and sample > 0 else 1
    steps = T / dt
    S = n_samples(int(steps), every) if math.isfinite(steps) and steps < 1e15 else None
    return Team(n, _links_of(head.get("graph"), n), float(dt), float(timeout), run.get("mode") == "realtime", S)


def team_of(scn: Scenario) -> Team:
    """The :class:`Team` of a parsed scenario."""
    run = scn.run
    M = sum(len(a.neighbours) for a in scn.agents)
    S = n_samples(run.n_steps, run.sample_every)
    return Team(len(scn.agents), M, run.dt, run.timeout_s, run.mode == "realtime", S)


def check_team(team: Team, mode: str = "run", available: int | None = None, n_cores: int | None = None) -> None:
    """Refuse a team this machine cannot run, in one line with the figure; nothing for one it can.

    ``mode="run"`` (one process per agent): the processes' memory (:data:`PROCESS_BASELINE_BYTES`
    each), their start (:data:`AGENT_START_CPU_S` each, over the cores, against
    ``run.timeout_s``, which the start barrier waits for the last agent) and, in
    realtime, the message rate (:data:`MESSAGE_CPU_S` a message, ``n_links / dt``
    messages a second, against the cores). ``mode="sim"``: the recorded samples'
    memory, at least ``8 S N 5`` bytes (position, velocity and one estimate in 2-D).

    Raises
    ------
    ScenarioError
    """
    avail = available_bytes() if available is None else available
    ncpu = cores() if n_cores is None else n_cores
    N, M = team.n_agents, team.n_links
    if mode == "sim":
        if team.n_samples is not None and avail is not None and 8 * team.n_samples * N * 5 > avail:
            need = 8 * team.n_samples * N * 5
            raise ScenarioError(
                f"run: {N} agents over {_count(team.n_samples)} samples need at least {human(need)} of memory "
                f"but {human(avail)} is available; run fewer agents, raise run.sample_dt or shorten run.T "
                "(--force to try anyway)"
            )
        return
    fix = "run fewer agents, or in process (hetdat sim); --force to try anyway"
    procs = (N + 2) * PROCESS_BASELINE_BYTES
    if avail is not None and procs > avail:
        raise ScenarioError(
            f"run: {N} agent processes need about {human(procs)} of memory "
            f"({human(PROCESS_BASELINE_BYTES)} each, with the router and the recorder) but {human(avail)} is "
            f"available; {fix}"
        )
    start = N * AGENT_START_CPU_S / ncpu
    if start > team.timeout_s:
        raise ScenarioError(
            f"run: {N} agent processes take about {start:.3g} s to start on {ncpu} CPU(s) "
            f"({AGENT_START_CPU_S:g} s of CPU each), more than run.timeout_s = {team.timeout_s:g} s that the start "
            f"barrier waits; {fix}, or raise run.timeout_s"
        )
    if team.realtime and M:
        need = M / team.dt * MESSAGE_CPU_S
        if need > ncpu:
            raise ScenarioError(
                f"run: {M} links at {1 / team.dt:g} Hz are {_count(round(M / team.dt))} messages a second, about "
                f"{need:.3g} CPUs of work ({MESSAGE_CPU_S * 1e6:g} us a message) on {ncpu} CPU(s); fewer agents or "
                "links, a longer run.dt, or a lockstep run; --force to try anyway"
            )


def prescan_check(path: str | Path, overrides: Sequence[str] = (), mode: str = "run") -> None:
    """:func:`prescan` and :func:`check_team`: refuse a team too big before its file is parsed in full."""
    team = prescan(path, overrides)
    if team is not None:
        check_team(team, mode)


def _count(n: int) -> str:
    """``1001`` as is, ``10000000001`` as ``1e10``."""
    return str(n) if n < 10**6 else f"{n:.3g}".replace("e+0", "e").replace("e+", "e")


def _duration(s: float) -> str:
    days = s / 86400.0
    return f"{days / 365.25:.3g} years" if days > 365.25 else f"{days:.3g} days"
