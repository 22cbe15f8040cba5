"""``hetdat bench engine``: speed of the in-process engine, medians of several runs in this process.

Workloads:

- ``single_run_wall_s``: the paper's example, 100 s at dt = 1e-3, one run,
  under Algorithm 1 with the boundary layer (mode ``robust``), the compiled
  loop warm (loaded from its cache). As printed (mode ``paper``) it diverges
  at t = 2.5 s and stops, which would time nothing. ``single_run_wall_s_alg2``
  is ``examples/paper-filter.toml`` (Algorithm 2).
- ``naive_reference_wall_s``: the same run by the naive numpy loop of
  :mod:`sim.bench.naive`, timed once in the same invocation;
  ``single_over_naive`` is its time over the engine's, ``naive_max_abs_diff``
  the largest difference of their positions.
- ``first_run_wall_s``: the same run in a fresh process whose compiled-code
  cache is an empty folder: compilation included (``first_run_process_wall_s``
  adds the interpreter's start and the imports, ``first_run_cpu_s`` is the
  process's CPU time for it, which a busy machine does not inflate).
- ``batch_agent_steps_per_s``: 1,000 variants of the paper's example (initial
  positions and gains beta_i drawn at random, references shared), Algorithm 1.
  ``batch_distinct_refs_agent_steps_per_s`` draws every variant its own
  references, which costs the sin/cos of every agent at every step.
  ``batch_over_naive`` is its agent-steps per second over the naive loop's.
- ``large_graph_agent_steps_per_s``: N = 10,000 agents (a third of each kind)
  on a random connected graph of mean degree 6, Algorithm 1 with the layer,
  references ``a_i [sin(pi t / 25), cos(pi t / 50)]`` with a_i drawn per agent.

- ``draw_normal_ns`` and ``draw_uniform_ns``: one standard normal (the ziggurat
  of :mod:`agents.channel.normal`) and one uniform of the channel's streams, as
  the compiled loops draw them, per draw: the median of several passes over
  2,000,000 counters.

``*_alg2`` keys give the same workloads under Algorithm 2 (robust).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

from agents.model.references import sinusoid
from sim.bench.common import EXAMPLES, IMPAIRMENTS, judge
from sim.bench.naive import naive_alg1
from sim.engine.batch import simulate, simulate_batch
from sim.scenario.model import Scenario, from_dict, load

TARGETS = {
    "single_run_wall_s": ("<=", 3.0),
    "single_over_naive": (">=", 100.0),
    "batch_over_naive": (">=", 1000.0),
    "first_run_wall_s": ("<=", 30.0),
    "impaired_over_clean_engine": ("<=", 2.0),
    "draw_normal_ns": ("<=", 10.0),
    "draw_uniform_ns": ("<=", 3.0),
    "complete_graph_impaired_peak_mb": ("<=", 500.0),
    "batch_agent_steps_per_s": (">=", 2e7),
    "large_graph_agent_steps_per_s": (">=", 1e7),
}


def _median_time(fn: Callable[[], Any], repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def batch_variants(base: Scenario, n: int, seed: int, distinct_refs: bool) -> list[Scenario]:
    """``n`` variants of ``base``: initial positions and beta_i (and optionally references) drawn at random."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        agents = []
        for a in base.agents:
            kw: dict[str, Any] = {
                "x0": tuple(np.array(a.x0) + rng.normal(size=a.dim)),
                "gains": dataclasses.replace(a.gains, beta=float(rng.uniform(25.0, 35.0))),
            }
            if distinct_refs:
                kw["reference"] = sinusoid(
                    rng.uniform(3, 24, a.dim), rng.uniform(0.05, 0.15, a.dim), rng.uniform(0, 3, a.dim)
                )
            agents.append(dataclasses.replace(a, **kw))
        out.append(dataclasses.replace(base, agents=tuple(agents)))
    return out


def large_graph(n: int, algorithm: int, T: float, seed: int = 0) -> Scenario:
    """N agents, a third of each kind, on a random connected graph of mean degree 6."""
    rng = np.random.default_rng(seed)
    w = [np.pi / 25, np.pi / 50]
    agents = []
    for i in range(n):
        a = float(rng.uniform(1.0, 5.0))
        kind = ("single", "double", "euler-lagrange")[i % 3]
        entry: dict[str, Any] = {
            "id": i + 1,
            "kind": kind,
            "x0": rng.normal(scale=3.0, size=2).tolist(),
            "reference": {"kind": "sinusoid", "amplitude": [3 * a, 4 * a], "omega": w, "phase": [0.0, np.pi / 2]},
        }
        if kind == "euler-lagrange":
            entry["plant"] = {"model": "point-mass", "m": float(rng.uniform(0.8, 1.6)), "c": 0.5}
        agents.append(entry)
    raw = {
        "name": f"random-{n}",
        "run": {"T": T, "dt": 1e-3, "tail_from": 0.0, "sample_dt": 0.1},
        "algorithm": {"id": algorithm, "mode": "robust"},
        "graph": {"kind": "random", "mean_degree": 6.0, "seed": seed},
        "agents": agents,
    }
    return from_dict(raw)


def bench_engine(repeats: int = 5, quick: bool = False, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the engine workloads of the module docstring; medians in agent-steps/s or seconds."""
    say = log or (lambda msg: None)
    rep = 1 if quick else repeats
    out: dict[str, Any] = {}
    single_T = 10.0 if quick else 100.0
    for key, path, sets in (
        ("single_run_wall_s", "paper.toml", ["algorithm.mode=robust"]),
        ("single_run_wall_s_alg2", "paper-filter.toml", []),
    ):
        scn = load(EXAMPLES / path, sets + [f"run.T={single_T}", f"run.tail_from={0.6 * single_T}"])
        say(f"{key}: {path} {' '.join(sets)}, T = {single_T:g} s, {rep} run(s)")
        res = simulate(scn)
        assert not res.diverged, f"{key}: the benchmark run diverged"
        med, times = _median_time(lambda s=scn: simulate(s), rep)
        out[key], out[f"{key}_runs"] = med, times
        if key == "single_run_wall_s":
            out.update(bench_naive(scn, res.x, med, say))
            out.update(bench_first_run(sets + [f"run.T={single_T}", f"run.tail_from={0.6 * single_T}"], say))

    out.update(bench_impaired(single_T, rep, say))
    say("draw_normal_ns, draw_uniform_ns: one draw of the channel's compiled streams")
    out.update(bench_draws(200_000 if quick else 2_000_000, max(rep, 3)))
    say("complete_graph_impaired_peak_mb: 200 agents on a complete graph (39,800 links), impaired comm, 5 s")
    out.update(bench_memory(40 if quick else 200, 0.5 if quick else 5.0))

    n_batch, batch_T = (100, 0.2) if quick else (1000, 2.0)
    for key, path, distinct in (
        ("batch_agent_steps_per_s", "paper.toml", False),
        ("batch_distinct_refs_agent_steps_per_s", "paper.toml", True),
        ("batch_agent_steps_per_s_alg2", "paper-filter.toml", False),
    ):
        sets = [f"run.T={batch_T}", f"run.tail_from={batch_T / 2}", "run.sample_dt=0.1"]
        base = load(EXAMPLES / path, sets + (["algorithm.mode=robust"] if path == "paper.toml" else []))
        scns = batch_variants(base, n_batch, seed=1, distinct_refs=distinct)
        say(f"{key}: {n_batch} variants x {len(base.agents)} agents x {base.run.n_steps} steps, {rep} run(s)")
        med, times = _median_time(lambda s=scns: simulate_batch(s), rep)
        work = n_batch * len(base.agents) * base.run.n_steps
        out[key], out[f"{key}_runs"] = work / med, [work / t for t in times]
    out["batch_over_naive"] = out["batch_agent_steps_per_s"] / out["naive_agent_steps_per_s"]

    n_large, large_T = (2000, 0.2) if quick else (10_000, 1.0)
    for key, alg in (("large_graph_agent_steps_per_s", 1), ("large_graph_agent_steps_per_s_alg2", 2)):
        scn = large_graph(n_large, alg, large_T)
        say(f"{key}: {n_large} agents, {len(scn.edges)} edges, {scn.run.n_steps} steps, {rep} run(s)")
        med, times = _median_time(lambda s=scn: simulate(s), rep)
        work = n_large * scn.run.n_steps
        out[key], out[f"{key}_runs"] = work / med, [work / t for t in times]

    # A quick run's workloads are smaller than the targets', so it judges nothing.
    out["targets"] = judge(TARGETS, out, not quick)
    out["quick"] = quick
    out["repeats"] = rep
    out["machine"] = {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "load_average": os.getloadavg(),
    }
    return out


def bench_naive(scn: Scenario, x: Any, engine_s: float, say: Callable[[str], None]) -> dict[str, Any]:
    """The naive reference loop on ``scn``, timed once, against the engine's median ``engine_s`` and positions ``x``."""
    say(f"naive_reference_wall_s: the same run by sim/bench/naive.py, once ({scn.run.n_steps} steps)")
    t0 = time.perf_counter()
    naive_x = naive_alg1(scn)
    wall = time.perf_counter() - t0
    return {
        "naive_reference_wall_s": wall,
        "naive_agent_steps_per_s": len(scn.agents) * scn.run.n_steps / wall,
        "naive_max_abs_diff": float(np.abs(naive_x - x).max()),
        "single_over_naive": wall / engine_s,
    }


def bench_first_run(sets: list[str], say: Callable[[str], None]) -> dict[str, Any]:
    """The paper's run in a fresh process with an empty compiled-code cache: the first run after an install."""
    say("first_run_wall_s: paper.toml in a fresh process, empty cache folder (compiles the engine)")
    code = (
        "import sys, time, json\n"
        "t0 = time.perf_counter()\n"
        "from sim.engine.batch import simulate\n"
        "from sim.scenario.model import load\n"
        "scn = load(sys.argv[1], sys.argv[2:])\n"
        "t1, c1 = time.perf_counter(), time.process_time()\n"
        "simulate(scn)\n"
        "print(json.dumps({'run_s': time.perf_counter() - t1, 'cpu_s': time.process_time() - c1}))\n"
    )
    root = str(EXAMPLES.parent)
    with tempfile.TemporaryDirectory(prefix="hetdat-numba-") as cache:
        env = {
            **os.environ,
            "NUMBA_CACHE_DIR": cache,
            "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]),
        }
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", code, str(EXAMPLES / "paper.toml"), *sets],
            env=env, cwd=root, capture_output=True, text=True, timeout=1800, check=True,
        )  # fmt: skip
        wall = time.perf_counter() - t0
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    return {
        "first_run_wall_s": got["run_s"],
        "first_run_cpu_s": got["cpu_s"],  # the compilation's own work, whatever else the machine runs
        "first_run_process_wall_s": wall,
        "first_run_said_compiling": "compiling the engine" in proc.stderr,
    }


def bench_draws(n: int, repeats: int) -> dict[str, Any]:
    """Nanoseconds per normal and per uniform draw of the engine's compiled channel kernels."""
    from sim.engine.compiled import CHANNEL_LOOPS

    normal, unit = CHANNEL_LOOPS["normal_scalar"], CHANNEL_LOOPS["unit"]

    def summed(draw: Callable[..., float]) -> Callable[[np.uint64, int], float]:
        def loop(st: np.uint64, n: int) -> float:
            total = 0.0  # a sum, so the draws are not optimised away
            for j in range(n):
                total += draw(st, np.uint64(j))
            return total

        return numba.njit(loop)

    out: dict[str, Any] = {}
    for key, draw in (("draw_normal_ns", normal), ("draw_uniform_ns", unit)):
        fn = summed(draw)
        fn(np.uint64(12345), 10)
        med, times = _median_time(lambda f=fn: f(np.uint64(12345), n), repeats)
        out[key], out[f"{key}_runs"] = med / n * 1e9, [t / n * 1e9 for t in times]
    return out


def bench_impaired(T: float, repeats: int, say: Callable[[str], None]) -> dict[str, Any]:
    """The paper example with and without the impairments of :data:`sim.bench.common.IMPAIRMENTS`, interleaved.

    ``impaired_over_clean_engine`` is the larger of the two algorithms' time ratios.
    """
    out: dict[str, Any] = {}
    # Algorithm 1's boundary layer is 0.5, clean and impaired alike: at the automatic width the
    # sensing noise makes the Euler-Lagrange agents' adaptation drift until the run diverges.
    workloads = ((1, "paper.toml", ["algorithm.mode=robust", "algorithm.eps=0.5"]), (2, "paper-filter.toml", []))
    for alg, path, sets in workloads:
        base = sets + [f"run.T={T}", f"run.tail_from={0.6 * T}"]
        clean, impaired = load(EXAMPLES / path, base), load(EXAMPLES / path, base + IMPAIRMENTS[alg])
        say(f"impaired_alg{alg}: {path}, T = {T:g} s, clean and impaired interleaved, {repeats} run(s) each")
        t_clean, t_imp = [], []
        for _ in range(repeats):
            for scn, times in ((clean, t_clean), (impaired, t_imp)):
                t0 = time.perf_counter()
                res = simulate(scn)
                times.append(time.perf_counter() - t0)
                assert not res.diverged, f"impaired_alg{alg}: the benchmark run diverged at {res.diverged_at} s"
        key = f"impaired_wall_s_alg{alg}"
        out[key], out[f"{key}_runs"] = statistics.median(t_imp), t_imp
        out[f"clean_wall_s_alg{alg}"] = statistics.median(t_clean)
        out[f"impaired_over_clean_engine_alg{alg}"] = statistics.median(t_imp) / statistics.median(t_clean)
    out["impaired_over_clean_engine"] = max(out[f"impaired_over_clean_engine_alg{a}"] for a in (1, 2))
    return out


def complete_graph_impaired(n: int = 200, T: float = 5.0) -> Scenario:
    """``n`` single integrators on a complete graph (n (n - 1) directed links), comm delay and loss, Algorithm 2."""
    agents = [
        {
            "id": i + 1,
            "kind": "single",
            "x0": [float(i), 0.0],
            "reference": {"kind": "sinusoid", "amplitude": [1.0 + i % 7, 2.0], "omega": [0.1, 0.2]},
        }
        for i in range(n)
    ]
    raw = {
        "name": f"complete-{n}",
        "run": {"T": T, "dt": 1e-3, "tail_from": T / 2, "sample_dt": 0.1},
        "algorithm": {"id": 2, "mode": "robust"},
        "graph": {"kind": "complete"},
        "network": {
            "comm": {
                "delay": {"kind": "normal", "mean": 0.02, "std": 0.005},
                "loss": {"kind": "gilbert-elliott", "p": 0.01, "r": 0.3},
                "stale_after": 0.5,
            }
        },
        "agents": agents,
    }
    return from_dict(raw)


def _peak_rss_of(n: int, T: float, queue: Any) -> None:  # pragma: no cover - runs in a spawned process
    import resource

    simulate(complete_graph_impaired(n, T))
    queue.put(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)


def bench_memory(n: int = 200, T: float = 5.0) -> dict[str, Any]:
    """Peak resident memory of one impaired run of ``n`` agents on a complete graph, in a fresh process."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    t0 = time.perf_counter()
    proc = ctx.Process(target=_peak_rss_of, args=(n, T, q))
    proc.start()
    peak = q.get(timeout=3600)
    proc.join()
    return {"complete_graph_impaired_peak_mb": peak, "complete_graph_impaired_wall_s": time.perf_counter() - t0,
            "complete_graph_impaired_links": n * (n - 1)}  # fmt: skip
