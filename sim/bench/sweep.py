"""``hetdat bench sweep``: how many cells a minute an in-process sweep runs.

The workload is the issue's: the paper's example (``examples/paper.toml``, mode
``robust``, 100 s at dt = 1e-3) over 4 comm delays x 3 comm losses x 2
algorithms x 2 sensing noises = 48 cells, one seed each, on all cores, into a
fresh folder each time. ``cells_per_minute`` is the median over the repeats of
48 / wall time x 60, the wall time covering the whole sweep (planning, process
start, batches, writing the results).

The sweep simulates a run once for all the cells it stands for: Algorithm 1
reads only the sensing channel, so its 24 cells are 2 distinct runs (one per
sensing noise), and Algorithm 2's are 12 (one per delay and loss). So that the
figure is not mistaken for the engine's speed on 48 runs,
``cells_per_minute_every_cell_simulated`` times the same sweep with every cell
simulated (one repeat, timed first, so that it counts the parent process loading the
compiled engine, which its workers are forked with); ``runs_per_minute`` is the same
figure counted in runs (one seed a cell: 48 runs, every one simulated).

``naive_runs_per_minute`` is what the naive reference loop of
:mod:`sim.bench.naive` would do on the same cores: one of the sweep's runs
(Algorithm 1, the paper's example, ideal links: the naive loop has no channel,
and the sensing noise would only add to its cost) timed over ``NAIVE_T`` seconds of
simulated time, scaled to the sweep's T (its cost is the same at every step), and
one such run per core at once (perfect parallel scaling, in the naive loop's
favour). ``runs_over_naive`` is ``runs_per_minute`` over it. ``runs_over_naive_cpu``
is the same ratio in CPU time, which a shared machine does not inflate: the naive
run's CPU seconds over the every-cell sweep's CPU seconds a run (this process and
its workers).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from sim.bench.common import EXAMPLES, judge
from sim.bench.naive import naive_alg1
from sim.scenario.model import load
from sim.study.plan import make_plan
from sim.study.sweep import run_sweep

TARGETS = {"cells_per_minute": (">=", 200.0), "runs_over_naive_cpu": (">=", 100.0)}
# Simulated seconds of the naive reference's timed run (a full 100 s takes it about a minute).
NAIVE_T = 10.0
GRID = {
    "network.comm.delay.value": [0.0, 0.005, 0.02, 0.05],
    "network.comm.loss.p": [0.0, 0.1, 0.3],
    "algorithm.id": [1, 2],
    "network.sensing.noise.std": [0.0005, 0.001],
}


def _cpu_s() -> float:
    """CPU seconds of this process and of its children that have ended."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _one(T: float, jobs: int, dedup: bool) -> dict[str, Any]:
    plan = make_plan(EXAMPLES / "paper.toml", ["algorithm.mode=robust", f"run.T={T}", f"run.tail_from={0.6 * T}"], GRID)
    cpu0 = _cpu_s()
    with tempfile.TemporaryDirectory(prefix="hetdat-bench-sweep-") as tmp:
        res = run_sweep(plan, Path(tmp) / "sweep", jobs=jobs, progress=False, dedup=dedup)
    cpu = _cpu_s() - cpu0
    assert not res.interrupted and len(res.rows) == len(plan.cells), "the benchmark sweep did not finish"
    rows = res.rows.values() if isinstance(res.rows, dict) else res.rows
    # A diverged run stops early and costs less: say how many cells did not run their 100 s.
    diverged = sum(bool(r.get("diverged")) for r in rows)
    return {
        "wall_s": res.wall_s,
        "cpu_s": cpu,
        "cells": len(plan.cells),
        "simulated": res.distinct_runs,
        "batches": res.tasks,
        "diverged": diverged,
    }


def naive_run_s(T: float, timed_T: float) -> tuple[float, float]:
    """Wall and CPU time of the naive reference on the sweep's Algorithm 1 run of ``T`` s, timed over ``timed_T`` s."""
    timed_T = min(T, timed_T)
    scn = load(EXAMPLES / "paper.toml", ["algorithm.mode=robust", f"run.T={timed_T}", f"run.tail_from={0.6 * timed_T}"])
    t0, c0 = time.perf_counter(), time.process_time()
    naive_alg1(scn)
    return (time.perf_counter() - t0) * T / timed_T, (time.process_time() - c0) * T / timed_T


def bench_sweep(repeats: int = 3, quick: bool = False) -> dict[str, Any]:
    """Time the sweep of the module docstring; see there for the keys."""
    T = 10.0 if quick else 100.0
    jobs = os.cpu_count() or 1
    # The machine may be shared: the load says how much of it the sweep had.
    load_before = os.getloadavg()[0]
    rep = 1 if quick else repeats
    # Every cell simulated first: its parent process loads the engine (to fork the workers from) in the time counted.
    every = _one(T, jobs, False)
    runs = [_one(T, jobs, True) for _ in range(rep)]
    walls = [r["wall_s"] for r in runs]
    cells = runs[0]["cells"]
    med = statistics.median(walls)
    cpm = 60.0 * cells / med
    rpm = 60.0 * cells / every["wall_s"]  # one seed a cell: every cell is one run
    naive_s, naive_cpu_s = naive_run_s(T, 1.0 if quick else NAIVE_T)
    over_cpu = naive_cpu_s / (every["cpu_s"] / cells)
    naive_rpm = 60.0 * jobs / naive_s
    return {
        "cells_per_minute": cpm,
        "cells_per_minute_runs": [60.0 * cells / w for w in walls],
        "wall_s": med,
        "cells": cells,
        "simulated_runs": runs[0]["simulated"],
        "diverged_cells": runs[0]["diverged"],
        "batches": runs[0]["batches"],
        "cells_per_minute_every_cell_simulated": 60.0 * cells / every["wall_s"],
        "every_cell_wall_s": every["wall_s"],
        "every_cell_batches": every["batches"],
        "runs_per_minute": rpm,
        "naive_run_s": naive_s,
        "naive_timed_T": min(T, 1.0 if quick else NAIVE_T),
        "naive_runs_per_minute": naive_rpm,
        "runs_over_naive": rpm / naive_rpm,
        "every_cell_cpu_s": every["cpu_s"],
        "naive_run_cpu_s": naive_cpu_s,
        "runs_over_naive_cpu": over_cpu,
        "T": T,
        "dt": 1e-3,
        "jobs": jobs,
        "repeats": rep,
        "quick": quick,
        "machine": {"cpus": jobs, "load_avg_1min_before": load_before, "load_avg_1min_after": os.getloadavg()[0]},
        # A quick run's cells are 10 s long, so it judges nothing.
        "targets": judge(TARGETS, {"cells_per_minute": cpm, "runs_over_naive_cpu": over_cpu}, not quick),
    }


def bench_sweep_command(args: argparse.Namespace) -> dict[str, Any]:
    """The ``bench sweep`` result for ``hetdat bench``'s arguments (``--repeats``, ``--quick``)."""
    return bench_sweep(min(args.repeats, 3), args.quick)
