"""``hetdat sweep``: a grid of experiments, batched, spread over processes or a Dask cluster, resumable.

A sweep is a scenario and a grid: every combination of the grid's values (a *cell*),
each run with ``repeat`` seeds (``run.seed`` + 0 .. repeat - 1). Grid keys are the
keys ``--set`` accepts, on the command line (``--grid network.comm.delay.value=0,0.005``)
or in the scenario file's ``[sweep]`` table::

    [sweep]
    repeat = 3
    grid = { "network.comm.delay.value" = [0, 0.005], "algorithm.id" = [1, 2] }

(``[sweep.grid]`` with dotted keys works too: nested tables are read down to the
first list.) A ``--grid`` key replaces the file's key of the same name, ``--repeat``
the file's ``repeat``. Every cell is loaded and validated before anything runs; a
bad key or value is one line, exit 2.

How it runs, in process: cells whose scenarios may share one call of
:func:`sim.engine.batch.simulate_batch` (same agents' ids, kinds, plant models, graph,
algorithm, options, dt, T, sampling: what the engine's ``_check_compatible``
compares) are batched, at most ``batch_size`` runs per batch; cells whose resolved
scenarios are identical (Algorithm 1 does not read the comm channel, Algorithm 2
does not read sensing, so a cell differing only in a channel the algorithm ignores
is the same run) are simulated once and reported in every cell they stand for.
The batches go to ``jobs`` processes, or to a Dask scheduler (``--cluster``).
``--networked`` runs each cell instead as a run of one OS process per agent
(:func:`sim.net.launch.launch`), one at a time. A lockstep cell is checked against its
in-process twin. A realtime cell (``run.mode = "realtime"``) is measured: its repeats are
independent samples (a realtime run is not reproducible; the seed still sets the impairment
draws), its row carries the measured latency, data age, deadline misses, message counts and
whether it degraded (:data:`sim.study.columns.MEASURED_COLUMNS`), and its twin, the same runs
in the engine, is an in-process sweep of its own in ``OUT/twin`` run first
(:func:`sim.study.plan.twin_plan`), which ``hetdat report`` sets beside it. A realtime run is
not step-checked (no rerun at dt / 2 is the same run: :data:`sim.study.check.REALTIME_WHY`);
its twins are, as any in-process sweep. A realtime run refused before it started (its
admission, its budget) is named in ``OUT/errors.json`` and run again by the same command.

The folder holds ``sweep.json`` (what was asked: scenario digest, grid, repeat,
``--set`` items), ``results.json`` and ``results.csv`` (one row per cell and seed,
:data:`sim.study.columns.COLUMNS`), and ``cells.json`` and ``cells.csv`` (one row per cell: each
metric's mean and 95 % Student-t interval over its seeds). Every finished run is
appended to ``runs.jsonl`` at once and the result files are rebuilt every few
seconds (:mod:`sim.study.store`), and batches are of a few runs
(:data:`sim.study.plan.DEFAULT_BATCH`), so an interrupted sweep (Ctrl-C, SIGTERM)
loses only the runs in flight, and the same command resumes it. The same command
with new grid values, a new key the scenario sets, or more seeds grows the folder's
sweep (:func:`sim.study.plan.widen`): the runs it holds are kept. A changed scenario,
other ``--set`` items or ``--networked`` is another sweep, refused unless ``--force``.

After the runs at dt the sweep checks its step (:mod:`sim.study.check`): the runs each
crossover is drawn from (the cells on both sides of it, both algorithms, every seed) and a
seeded sample of the other distinct runs (10 %, at most 8) are rerun at dt / 2, and at dt / 4
where their pair disagrees or their crossover moved; each crossover is recomputed at every
step and is converged when its value moves by at most the tolerance. The extra cost is
printed and ``check.json`` records it all. ``--converge`` checks every run at both steps;
``--no-check`` (or ``HETDAT_STEP_CHECK=0`` in the environment, which the test suite sets)
skips it, and the report then says every finding is unchecked. The check also reruns the
runs of the findings that are not crossovers (:mod:`sim.study.findings`: the asymmetric-loss
drift's two cells, the trade-off map's runs), and judges a noisy cell on its seeds where the
levels draw different realizations (:mod:`sim.study.noisy`).

``run.dt = "auto"`` (:mod:`sim.study.autodt`): the step is chosen once, on each algorithm at
the smallest and largest value of every swept key (the others at their first value, first
seed), as the largest ``1e-3 / 2**k`` at which they agree with the half step; the whole sweep
runs there and is checked, and is rerun whole at half the step while a crossover moves by more
than the tolerance, up to k = 6. ``check.json`` and ``sweep.json`` record it (``dt_choice``).
Such a sweep does not resume or grow a folder: it starts it over. A dt given as a number stays.

The parts live beside this module: the grid in :mod:`sim.study.grid`, the plan and
its batches in :mod:`sim.study.plan`, the columns in :mod:`sim.study.columns`, the
folder in :mod:`sim.study.store`, the executors in :mod:`sim.study.executors`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.node.endings import stop_on_signals
from sim.results.convergence import check_finest
from sim.scenario import budget
from sim.scenario.fields import ScenarioError
from sim.scenario.runconfig import AUTO_LEVELS
from sim.study import autodt
from sim.study.check import CHECK_FILE, ENV, REALTIME_WHY, check_skipped_by_env, cost_line, skipped, step_check
from sim.study.executors import Interrupted, read_errors, run_cluster, run_local, run_networked
from sim.study.grid import SweepError, parse_grid_args
from sim.study.plan import DEFAULT_BATCH, Plan, Task, has_realtime, make_plan, make_tasks, twin_plan, widen
from sim.study.store import (
    MANIFEST,
    TWIN_DIR,
    Store,
    prepare_folder,
    read_manifest,
    same_sweep_family,
    write_shared,
)

TWIN_TOL = 1e-9


# --------------------------------------------------------------------------- progress
def _bar_class() -> type:
    from tqdm import tqdm

    class Bar(tqdm):
        """tqdm without its monitor thread: the sweep forks its workers only from a process without other threads."""

        monitor_interval = 0

    return Bar


class Progress:
    """A tqdm bar on a terminal; plain lines (tqdm's own meter text) when stderr is not one."""

    def __init__(self, total: int, initial: int, label: str, stream: Any = None) -> None:
        from tqdm import tqdm

        bar_class = _bar_class()
        self.stream = stream or sys.stderr
        self.total, self.n, self.initial = total, initial, initial
        self.start = time.perf_counter()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._tqdm = tqdm
        self.bar = (
            bar_class(total=total, initial=initial, desc=label, unit="run", file=self.stream, dynamic_ncols=True)
            if self.tty
            else None
        )
        if not self.tty:
            print(f"{label}: {initial}/{total} runs done, {total - initial} to go", file=self.stream, flush=True)

    def update(self, n: int, current: str) -> None:
        """``n`` more runs done; ``current`` names the latest."""
        self.n += n
        if self.bar is not None:
            self.bar.set_postfix_str("last: " + current[:60], refresh=False)
            self.bar.update(n)
            return
        elapsed = time.perf_counter() - self.start
        rate = (self.n - self.initial) / elapsed if elapsed > 0 else None
        meter = self._tqdm.format_meter(self.n, self.total, elapsed, rate=rate, unit="run")
        print(f"{meter} last: {current}", file=self.stream, flush=True)

    def close(self) -> None:
        """End the bar."""
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- the sweep
@dataclass
class Outcome:
    """What a sweep did: rows now in the folder, runs added by this call, whether it was interrupted."""

    out: Path
    total: int
    done_before: int
    added: int
    interrupted: bool
    wall_s: float
    tasks: int
    distinct_runs: int
    rows: list[dict[str, Any]]
    plan: Plan | None = None
    grown: bool = False
    twin: Outcome | None = None  # a realtime sweep's in-process twin (OUT/twin)


def run_sweep(
    plan: Plan,
    out: str | Path,
    jobs: int | None = None,
    cluster: str | None = None,
    batch_size: int | None = DEFAULT_BATCH,
    force: bool = False,
    stop: threading.Event | None = None,
    progress: bool = True,
    stream: Any = None,
    dedup: bool = True,
) -> Outcome:
    """Run the runs of ``plan`` not yet in ``out``; write the results as batches finish.

    Parameters
    ----------
    plan : Plan
    out : str or Path
    jobs : int, optional
        Processes for the in-process batches (default: all cores).
    cluster : str, optional
        Address of a Dask scheduler (``tcp://host:8786``) to send the batches to instead.
    batch_size : int
        Distinct runs per engine batch, at most.
    force : bool
        Start a folder holding another sweep over.
    stop : threading.Event, optional
        Set to end the sweep: the batches in flight are dropped, the rest is kept.
    progress : bool
        Show progress on ``stream`` (stderr).
    dedup : bool
        Simulate identical runs once (the benchmark turns it off to time every cell).
    """
    start = time.perf_counter()
    out = Path(out)
    stop = stop or threading.Event()
    batch_size = DEFAULT_BATCH if batch_size is None else batch_size
    if batch_size < 1:
        raise SweepError(f"--batch-size: must be >= 1, got {batch_size}")
    n_jobs = (os.cpu_count() or 1) if jobs is None else jobs
    if n_jobs < 1:
        raise SweepError(f"--jobs: must be >= 1, got {jobs}")
    old = None if force else read_manifest(out)
    grown = False
    if old is not None and not same_sweep_family(old, plan):
        wider = widen(plan, old.get("identity", {}))
        grown = wider.identity["grid"] != plan.identity["grid"] or wider.repeat != plan.repeat
        plan = wider  # the folder's runs and the new ones: one grid
    prepare_folder(out, plan, force)
    store = Store(out, plan)
    if store.stray:
        raise SweepError(f"{out}: {store.stray} rows are not runs of this sweep; use --force to start it over")
    todo = [n for n, c in enumerate(plan.cells) if c.key not in store.rows]
    done_before = len(plan.cells) - len(todo)
    bar = Progress(len(plan.cells), done_before, f"sweep {plan.name}", stream) if progress and todo else None
    added = 0
    by_key = {c.key: c for c in plan.cells}

    def on_rows(rows: list[dict[str, Any]]) -> None:
        nonlocal added
        n = store.add(rows)
        added += n
        if bar is not None:
            last = rows[-1]
            bar.update(n, plan.describe(by_key[(last["cell"], last["rep"])]))

    interrupted = False
    tasks: list[Task] = []
    distinct = 0
    twin = None
    try:
        if plan.networked:
            if has_realtime(plan):  # the model's runs first: seconds, beside the realtime runs' minutes
                twin = run_sweep(twin_plan(plan), out / TWIN_DIR, jobs, None, batch_size, force, stop, False, stream)
                if twin.interrupted:
                    raise Interrupted
            distinct = len(todo)
            run_networked(plan, todo, out, stop, on_rows)
        else:
            tasks = make_tasks([plan.cells[n] for n in todo], [plan.scenarios[n] for n in todo], batch_size,
                               1 if cluster else n_jobs, dedup)  # fmt: skip
            distinct = sum(len(t.variants) for t in tasks)
            if cluster:
                run_cluster(tasks, cluster, stop, on_rows)
            else:
                run_local(tasks, n_jobs, stop, on_rows)
    except (Interrupted, KeyboardInterrupt):
        interrupted = True
    finally:
        store.flush()  # every finished run into the result files (an empty folder gets empty ones)
        if bar is not None:
            bar.close()
    return Outcome(out, len(plan.cells), done_before, added, interrupted, time.perf_counter() - start,
                   len(tasks), distinct, store.sorted_rows(), plan, grown, twin)  # fmt: skip


@dataclass
class Auto:
    """A ``run.dt = "auto"`` sweep: its ``dt_choice`` record, the last sweep run (None: none) and its check."""

    block: dict[str, Any]
    res: Outcome | None
    checked: dict[str, Any] | None


def plan_warnings(plan: Plan, most: int = 10) -> list[str]:
    """The scenario warnings of the plan's runs, each once, with how many runs it concerns."""
    count: dict[str, int] = {}
    for scn in plan.scenarios:
        for w in scn.warnings:
            count[w] = count.get(w, 0) + 1
    n = len(plan.scenarios)
    lines = [w if c == n else f"{w} ({c} of {n} runs)" for w, c in count.items()]
    return lines[:most] + ([f"and {len(lines) - most} more warnings"] if len(lines) > most else [])


def _grid_text(plan: Plan | None) -> str:
    if plan is None:
        return "-"
    return "; ".join(f"{k} = {len(v)} values" for k, v in plan.grid.items()) + f"; {plan.repeat} seeds"


def check_budget(plan: Plan, batch_size: int | None, check: bool = False, every: bool = False) -> None:
    """Refuse, before any run, a sweep whose largest run (with its finest rerun when checked) cannot fit.

    ``check``: the sweep's step check will rerun runs at dt / 4 (:mod:`sim.study.check`); ``every``:
    all of them (``--converge``, which the error then names).

    Raises
    ------
    ScenarioError
        As :func:`sim.scenario.budget.check`: the estimate and the fix, naming the step when
        it is the finest rerun that does not fit (:func:`sim.results.convergence.check_finest`).
    """
    if not plan.scenarios:
        return
    worst = max(plan.scenarios, key=lambda s: (s.run.n_steps * len(s.agents), s.run.T / s.run.sample_dt))
    batch = min(batch_size or DEFAULT_BATCH, len(plan.scenarios))
    budget.check(worst, batch=batch, mode="sim", figure=False)
    if worst.run.converge or every:
        check_finest(worst, batch)  # a task's variants are rerun as one batch
    elif check:
        try:
            check_finest(worst, batch)
        except ScenarioError as exc:
            raise ScenarioError(str(exc).replace("--converge:", "the step check (--no-check skips it):", 1)) from None


def _why_no_check(no_check: bool, every: bool, networked: bool, realtime: bool = False) -> str | None:
    """Why the sweep's step check does not run (None: it runs)."""
    if realtime:
        return REALTIME_WHY  # said first, --no-check or not: no check could hold for these runs
    if no_check:
        return "--no-check"
    if networked:
        return "--networked runs are checked against their in-process twins, not in dt"
    if not every and check_skipped_by_env():
        return f"{ENV}=0 in the environment"
    return None


def _run_check(res: Outcome, args: argparse.Namespace, stop: threading.Event, every: bool) -> dict[str, Any] | None:
    """The step check of the sweep just run (None if stopped); its cost printed."""
    from sim.study.executors import Interrupted as Stopped

    n_jobs = (os.cpu_count() or 1) if args.jobs is None else args.jobs
    try:
        out = step_check(res.plan, res.out, n_jobs, stop, every, args.batch_size, res.wall_s,
                         log=lambda m: print(f"hetdat sweep: {m}", file=sys.stderr, flush=True))  # fmt: skip
    except (Stopped, KeyboardInterrupt):
        return None
    print(f"hetdat sweep: {cost_line(out)}", file=sys.stderr)
    every_x = checked_crossovers(out)
    bad = [c for c in every_x if c["converged"] is not True]
    if bad:
        print(f"hetdat sweep: NOT converged in dt: {len(bad)} of {len(every_x)} crossovers (envelopes' included) "
              "move by more than the tolerance (check.json, hetdat report); exit 1", file=sys.stderr)  # fmt: skip
    return out


def _check_twin(twin: Outcome, args: argparse.Namespace, stop: threading.Event, no_check: bool) -> tuple[bool, bool]:
    """The step check of a realtime sweep's in-process twin, as of any in-process sweep: (stopped, not converged)."""
    why = _why_no_check(no_check, False, False)
    if why is not None:
        skipped(twin.out, why)
        print(f"hetdat sweep: the in-process twin's step check skipped ({why}): its findings are unchecked in dt",
              file=sys.stderr)  # fmt: skip
        return False, False
    print(f"hetdat sweep: the in-process twin ({twin.out}) is step-checked as any in-process sweep", file=sys.stderr)
    checked = _run_check(twin, args, stop, False)
    if checked is None:
        return True, False
    return False, any(c["converged"] is not True for c in checked_crossovers(checked))


def _realtime_verdict(res: Outcome) -> int:
    """Say which realtime runs degraded or were refused before they started; 1 if any did, else 0."""
    rt = [r for r in res.rows if r.get("run_mode") == "realtime"]
    bad = [r for r in rt if r.get("degraded") or not r.get("complete")]
    refused = read_errors(res.out)
    if bad:
        print(f"hetdat sweep: DEGRADED: {len(bad)} of {len(rt)} realtime runs (degraded and degraded_why in "
              f"results.csv); the first, cell {bad[0]['cell']} seed {bad[0]['seed']}: "
              f"{'; '.join(bad[0].get('degraded_why') or []) or 'it did not complete'}", file=sys.stderr)  # fmt: skip
    if refused:
        first = next(iter(refused.values()))
        print(f"hetdat sweep: REFUSED before they started: {len(refused)} realtime runs ({res.out}/errors.json); the "
              f"first, cell {first['cell']} seed {first['seed']}: {first['error']}. The same command runs them again; "
              "here --force starts the folder over and admits nothing: HETDAT_REALTIME_CAPACITY_HZ=<Hz> sets the rate "
              "this machine is taken to hold (hetdat bench load measures it).",
              file=sys.stderr)  # fmt: skip
    return 1 if bad or refused else 0


def checked_crossovers(checked: dict[str, Any]) -> list[dict[str, Any]]:
    """Every crossover a check judged as itself: the default tuning's and the envelopes'."""
    return [*checked.get("crossovers", []), *checked.get("envelope_crossovers", [])]


def _say(line: str) -> None:
    print(f'hetdat sweep: run.dt = "auto": {line}', file=sys.stderr, flush=True)


def _auto_sweep(plan: Plan, args: argparse.Namespace, out: Path, stop: threading.Event, every: bool) -> Auto:
    """Choose the step on the choice cells, run the sweep there, halve and rerun it whole until its crossovers hold."""
    if plan.networked:
        raise SweepError('run.dt = "auto" with --networked: run the sweep in process first, then give the step it '
                         "chose with --set run.dt=<dt_choice.chosen in sweep.json>")  # fmt: skip
    n_jobs = (os.cpu_count() or 1) if args.jobs is None else args.jobs
    k0, base, skipped_steps = autodt.first_plan(plan)
    for sk in skipped_steps:
        _say(f"dt = {sk['dt']:g} s not tried: {sk['why']}")
    tol = base.scenarios[0].run.converge_tolerance
    ch = autodt.Chooser(base, k0, n_jobs, stop, _say)
    _say(f"choosing the step on {len(ch.idx)} runs ({autodt.CELLS_RULE}), from {autodt.step_of(k0):g} s")
    k = ch.choose(tol)
    block = autodt.record(ch, tol, skipped_steps)
    if k is None:
        block["why"] = "no step passed on the choice cells: there is no result"
        return Auto(block, None, None)
    block["first_choice"] = autodt.step_of(k)
    _say(f"chose dt = {autodt.step_of(k):g} s on the choice cells; now the whole sweep there")
    force = autodt.start_over(out, plan, bool(args.force))
    if force and not args.force:
        _say(f"{out} holds this sweep (at some step): it is started over, its step chosen again")
    while True:
        lvl = autodt.at_level(base, k0, k, plan.identity)
        res = run_sweep(lvl, out, args.jobs, args.cluster, args.batch_size, force, stop)
        if res.interrupted:
            return Auto(block, res, None)
        checked = _run_check(res, args, stop, every)
        if checked is None:
            res.interrupted = True
            return Auto(block, res, None)
        cx = checked_crossovers(checked)
        moved = [c for c in cx if c["converged"] is not True]
        block["refinements"].append({"dt": autodt.step_of(k), "sweep_wall_s": res.wall_s,
                                     "check_wall_s": checked["cost"]["wall_s"], "crossovers": [
            {f: c[f] for f in ("key", "held", "dt", "values", "converged", "why")} for c in cx]})  # fmt: skip
        block["chosen"] = autodt.step_of(k)
        if not moved:
            block["converged"] = True
            block["why"] = (f"{len(cx)} crossover(s), each moving by at most the tolerance between dt and dt/2"
                            if cx else "no crossover in the sweep: the step is the choice cells' one")  # fmt: skip
            _say(f"dt = {autodt.step_of(k):g} s: " + block["why"])
            return Auto(block, res, checked)
        if k + 1 >= AUTO_LEVELS:
            block["converged"] = False
            block["why"] = (f"NOT converged: {len(moved)} of {len(cx)} crossover(s) still move by more than the "
                            f"tolerance at dt = {autodt.step_of(k):g} s, the finest candidate (k = {k}); no "
                            "crossover is stated as converged")  # fmt: skip
            _say(block["why"])
            return Auto(block, res, checked)
        _say(f"dt = {autodt.step_of(k):g} s: {len(moved)} of {len(cx)} crossover(s) move by more than the tolerance "
             f"between dt and dt/2; rerunning the whole sweep at {autodt.step_of(k + 1):g} s")  # fmt: skip
        k, force = k + 1, True


def _no_auto_result(chosen: Auto, out: Path, got: list[int]) -> int:
    """A ``run.dt = "auto"`` sweep that chose no step (exit 1, the table of each step) or was stopped choosing."""
    if not chosen.block:
        print('hetdat sweep: stopped while choosing the step (run.dt = "auto"); nothing was run', file=sys.stderr)
        return 128 + (got[0] if got else signal.SIGINT)
    out.mkdir(parents=True, exist_ok=True)
    write_shared(out / "dt_choice.json", json.dumps(chosen.block, indent=1, default=str) + "\n")
    b = chosen.block
    print(f'hetdat sweep: run.dt = "auto": NO step passed: at none of the steps tried do the {len(b["cells"])} '
          f"choice runs agree with their half within {b['tolerance']:g}; the finest tried is "
          f"{b['tried'][-1]['dt']:g} s. There is no result (see {out}/dt_choice.json).", file=sys.stderr)  # fmt: skip
    change = {p["dt"][0]: p for p in b["comparisons"]}
    for lv in b["tried"]:
        div = sum(r["diverged"] for r in lv["runs"])
        p = change.get(lv["dt"])
        cmp = "" if p is None else f"; worst change to its half {p['worst_relative_change']:.3g}"
        print(f"  dt = {lv['dt']:g} s: {div} of {len(lv['runs'])} runs diverged{cmp}", file=sys.stderr)
        for r in lv["runs"]:
            vals = ", ".join(f"{m} {'n/a' if v is None else f'{v:.4g}'}" for m, v in r["metrics"].items())
            print(f"    {r['cell']}: {'diverged; ' if r['diverged'] else ''}{vals}", file=sys.stderr)
        for line in lv["accuracy"]:
            print(f"    accuracy at {lv['dt']:g} s: {line}", file=sys.stderr)
    return 1


def sweep_command(args: argparse.Namespace) -> int:
    """``hetdat sweep``: run (or resume) a grid of experiments; exit 130/143 when stopped by SIGINT/SIGTERM."""
    grid = parse_grid_args(args.grid)
    every = bool(getattr(args, "converge", False))  # every distinct run redone at dt/2 and dt/4
    no_check = bool(getattr(args, "no_check", False))
    if every and args.networked:
        raise SweepError("--converge and --networked: check convergence in process (the networked twin is equal)")
    if every and no_check:
        raise SweepError("--converge and --no-check: choose one (--converge checks every run, --no-check none)")
    plan = make_plan(args.scenario, args.overrides, grid, args.repeat, args.networked)
    realtime = bool(args.networked) and has_realtime(plan)
    why_not = _why_no_check(no_check, every, args.networked, realtime)
    auto = autodt.is_auto(plan)
    out = Path(args.out) if args.out else Path("out") / f"{plan.name}-sweep"
    if args.networked and args.cluster:
        raise SweepError("--networked and --cluster: choose one (networked runs are started from this machine)")
    if not args.networked:
        check_budget(plan, args.batch_size, check=why_not is None or auto, every=every)
    stop = threading.Event()
    got: list[int] = []
    for line in plan_warnings(plan):
        print(f"hetdat sweep: warning: {line}", file=sys.stderr)
    if realtime:  # said first: no number of these runs will be said converged
        print(f"hetdat sweep: {REALTIME_WHY}; each run is set beside its twin by hetdat report", file=sys.stderr)
    previous = stop_on_signals(stop, (signal.SIGINT, signal.SIGTERM), got)
    unconverged = False
    try:
        if auto:
            if why_not is not None:
                _say(f"the step check is not skipped ({why_not}): choosing the step is comparing it with its half")
                why_not = None
            try:
                chosen = _auto_sweep(plan, args, out, stop, every)
            except (Interrupted, KeyboardInterrupt):
                chosen = Auto({}, None, None)
            if chosen.res is None:
                return _no_auto_result(chosen, out, got)
            res = chosen.res
            unconverged = chosen.block.get("converged") is False
            if not res.interrupted:
                for name in (MANIFEST, CHECK_FILE):
                    autodt.add_to_folder(out, chosen.block, name)
        else:
            for stale in (CHECK_FILE, "dt_choice.json"):  # a check is of the runs as they are at its end, or none
                (out / stale).unlink(missing_ok=True)
            res = run_sweep(plan, out, args.jobs, args.cluster, args.batch_size, args.force, stop)
            if not res.interrupted and why_not is None:
                checked = _run_check(res, args, stop, every)
                res.interrupted = checked is None
                unconverged = checked is not None and any(
                    c["converged"] is not True for c in checked_crossovers(checked)
                )
            if not res.interrupted and res.twin is not None:
                res.interrupted, twin_moved = _check_twin(res.twin, args, stop, no_check)
                unconverged = unconverged or twin_moved
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    have = len(res.rows)
    if why_not is not None and not res.interrupted:
        skipped(out, why_not)
        print(f"hetdat sweep: step check skipped ({why_not}): every finding in its report is unchecked in dt",
              file=sys.stderr)  # fmt: skip
    if res.grown:
        print(f"hetdat sweep: {out} grew to the grid {_grid_text(res.plan)}; its earlier runs are kept",
              file=sys.stderr)  # fmt: skip
    if res.interrupted:
        print(
            f"hetdat sweep: stopped; {have} of {res.total} runs are in {out}/results.csv. "
            "Run the same command again to finish the rest.",
            file=sys.stderr,
        )
        return 128 + (got[0] if got else signal.SIGINT)
    print(
        f"hetdat sweep: {have} of {res.total} runs in {out}/results.csv, results.json, cells.csv "
        f"({res.added} run now, {res.done_before} before; {res.distinct_runs} simulated in {res.tasks} batches; "
        f"{res.wall_s:.1f} s)",
        file=sys.stderr,
    )
    if realtime and _realtime_verdict(res) != 0:
        return 1
    if plan.networked:
        lockstep = [r for r in res.rows if r.get("run_mode") != "realtime"]  # a realtime run is measured, not equal
        bad = [r for r in lockstep if r["twin_max_abs_diff"] is None or not r["twin_max_abs_diff"] <= TWIN_TOL]
        if bad:
            worst = max((r["twin_max_abs_diff"] or math.inf) for r in bad)
            print(
                f"hetdat sweep: {len(bad)} networked runs differ from their in-process twins by more than "
                f"{TWIN_TOL:g} (largest {worst:.3g}); see twin_max_abs_diff in results.csv",
                file=sys.stderr,
            )
            return 1
    # every run is there, but a finding's number moves with the step: a script must not take it as the result
    return 1 if unconverged else 0


__all__ = ["TWIN_TOL", "Outcome", "Progress", "run_sweep", "sweep_command"]
