"""Where a sweep's runs go: in-process batches in this process or a pool, a Dask cluster, or networked runs.

Each executor calls ``on_rows`` with the rows of every batch as it finishes and
raises :class:`Interrupted` when ``stop`` is set. Networked runs (``--networked``)
are runs of one OS process per agent (:func:`sim.net.launch.launch`), one at a
time: a lockstep run is checked against its in-process twin, a realtime run is
measured (the report sets it beside its twin).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import queue
import re
import signal
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sim.scenario.model import Scenario
from sim.study.columns import summary_row
from sim.study.grid import SweepError, canon
from sim.study.plan import Cell, Plan, Task
from sim.study.store import write_shared

CLUSTER_TIMEOUT_S = 20.0  # to reach a Dask scheduler
FORK = True  # workers forked from a parent with the engine loaded (see pool_context); False: always spawned
WARM_STEPS = 10  # steps of the run that loads the engine in the parent


def _worker_init() -> None:  # pragma: no cover - runs in the pool's processes
    # The parent decides what a Ctrl-C means (write what finished, stop the pool);
    # a worker must not die of the terminal's SIGINT on its own, nor outlive the parent.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # forked, it has the parent's handler: terminate() must kill
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Interrupted(Exception):
    """The sweep was stopped (``stop`` set, or a batch ended early): what finished is written, the rest is not."""


def drain(
    n_tasks: int,
    q: queue.Queue,
    stop: threading.Event,
    on_rows: Callable[[list[dict[str, Any]]], None],
    resolve: Callable[[Any], Any] | None = None,
) -> None:
    """Take finished batches off ``q`` until all ``n_tasks`` are in, or ``stop`` is set."""
    done = 0
    while done < n_tasks:
        if stop.is_set():
            # batches that finished before the stop are written; only those in flight are lost
            while True:
                try:
                    _, payload = q.get_nowait()
                except queue.Empty:
                    raise Interrupted from None
                rows = _payload(payload, resolve)
                if rows is not None:
                    on_rows(rows)
        try:
            _, payload = q.get(timeout=0.1)
        except queue.Empty:
            continue
        rows = _payload(payload, resolve)
        if rows is None:
            raise Interrupted  # the batch saw the stop and ended early
        done += 1
        on_rows(rows)


def _payload(payload: Any, resolve: Callable[[Any], Any] | None) -> list[dict[str, Any]] | None:
    """A finished batch's rows (None if it ended early); the task's exception raised here."""
    if resolve is not None:
        payload = resolve(payload)  # raises the task's exception, if it had one
    if isinstance(payload, BaseException):
        raise payload
    return payload


def run_local(
    tasks: list[Task],
    jobs: int,
    stop: threading.Event,
    on_rows: Callable[[list[dict[str, Any]]], None],
    fn: Callable[..., list[dict[str, Any]] | None] | None = None,
) -> None:
    """Run ``tasks`` in this process (``jobs`` 1, or one task) or a pool of ``jobs`` spawned processes.

    ``fn`` (a module-level function, default :func:`run_task`) turns a task into its rows: the
    step check passes its own, which returns each run's metrics at the finer step.
    """
    fn = fn or run_task
    if jobs <= 1 or len(tasks) <= 1:
        for task in tasks:
            rows = fn(task, stop)
            if rows is None or stop.is_set():
                raise Interrupted
            on_rows(rows)
        return
    ctx = pool_context(tasks[0])
    q: queue.Queue = queue.Queue()
    pool = ctx.Pool(min(jobs, len(tasks)), initializer=_worker_init)
    try:
        for i, task in enumerate(tasks):
            pool.apply_async(
                fn, (task,), callback=lambda r, i=i: q.put((i, r)), error_callback=lambda e, i=i: q.put((i, e))
            )
        pool.close()
        drain(len(tasks), q, stop, on_rows)
    finally:
        pool.terminate()  # the batches in flight, if any, are lost: they were never written
        pool.join()


def pool_context(task: Task) -> Any:
    """The processes' start method: forked from this process with the engine loaded, unless a thread runs here.

    A spawned worker imports numba and the engine and loads the compiled code from its cache
    before its first run, about a second each (docs/decisions.md); forked, it has them already.
    A forked copy of a process with other threads (a Dask client, a progress monitor) can
    deadlock on a lock one of them held, so then the workers are spawned.
    """
    if FORK and "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1:
        warm_engine(task)
        if threading.active_count() == 1:  # loading the engine started none
            return multiprocessing.get_context("fork")
    return multiprocessing.get_context("spawn")


def warm_engine(task: Task) -> None:
    """Load the compiled engine in this process, from its cache, by a few steps of ``task``'s first run."""
    import sim.results.summary  # noqa: F401 - what run_task imports, so that a forked worker has it
    from sim.engine.batch import simulate_batch

    scn = task.variants[0]
    short = dataclasses.replace(scn.run, T=WARM_STEPS * scn.run.dt, tail_from=0.0)
    simulate_batch([dataclasses.replace(scn, run=short)])


def run_cluster(
    tasks: list[Task], address: str, stop: threading.Event, on_rows: Callable[[list[dict[str, Any]]], None]
) -> None:
    """Send ``tasks`` to the Dask scheduler at ``address``; a missing client or scheduler is a :class:`SweepError`."""
    try:
        from distributed import Client
    except ImportError:
        raise SweepError(
            "--cluster: needs Dask's distributed scheduler client; pip install 'hetdat[cluster]'"
        ) from None
    try:
        client = Client(address, timeout=CLUSTER_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"--cluster {address}: cannot reach the Dask scheduler ({exc})") from None
    q: queue.Queue = queue.Queue()
    try:
        futures = [client.submit(run_task, t, pure=False) for t in tasks]
        for i, fut in enumerate(futures):
            # Dask runs done-callbacks in a thread of its own: hand the future to the main
            # thread, which fetches the rows (or the task's exception) with the client.
            fut.add_done_callback(lambda f, i=i: q.put((i, f)))
        try:
            drain(len(tasks), q, stop, on_rows, resolve=lambda f: f.result())
        finally:
            if stop.is_set():
                client.cancel(futures)
    finally:
        client.close()


REALTIME = "realtime"
ERRORS = "errors.json"  # the runs of the last call that were refused before they started, and why


def admission_refusal(exc: BaseException) -> str | None:
    """The text of a refusal to start a run (its measured capacity, budget or disk), else None: a crash.

    Every cell was loaded and validated by the plan, so a :class:`~sim.scenario.fields.ScenarioError`
    from :func:`sim.net.launch.launch` is a refusal of the run as it would be on this machine now
    (``sim.scenario.budget``'s estimates, the realtime admission by measured capacity): the cell
    did not run, which its sweep records and says, and the next cells still run.
    """
    from sim.scenario.fields import ScenarioError

    return str(exc) if isinstance(exc, ScenarioError) else None


def run_networked(
    plan: Plan,
    todo: list[int],
    out: Path,
    stop: threading.Event,
    on_rows: Callable[[list[dict[str, Any]]], None],
) -> None:
    """Run the runs ``todo`` of ``plan`` networked, one at a time into ``out/cells``.

    A lockstep run is checked against its in-process twin (``twin_max_abs_diff``); a realtime run is
    measured (its repeats are independent samples) and its twin is the in-process sweep in
    ``out/twin`` (:func:`sim.study.sweep.run_sweep`), which the report sets beside it. A realtime run
    refused before it started (:func:`admission_refusal`) is written to ``out/errors.json``, not to
    the results: the next call runs it again.
    """
    scenario_file = _plain_scenario_file(plan, out)
    errors: dict[str, Any] = {}
    (out / ERRORS).unlink(missing_ok=True)  # what this call refuses; a refused run is retried by the next
    for n in todo:
        cell, scn = plan.cells[n], plan.scenarios[n]
        if scn.run.mode == REALTIME:
            row = _realtime_run(cell, scn, scenario_file, out, stop)
            if isinstance(row, str):
                errors[cell_folder(cell)] = {"cell": cell.cell, "rep": cell.rep, "seed": cell.seed,
                                             "values": list(cell.values), "error": row}  # fmt: skip
                write_shared(out / ERRORS, json.dumps({"schema": 1, "refused": errors}, indent=1, default=str) + "\n")
                continue
        else:
            row = _lockstep_run(cell, scn, scenario_file, out, stop)
        on_rows([row])


def _launch(cell: Cell, scenario_file: Path, out: Path, stop: threading.Event) -> tuple[dict[str, Any], float, Path]:
    """One networked run of ``cell`` through a router into its folder; its summary, wall time and folder."""
    from sim.net.launch import launch

    cdir = out / "cells" / cell_folder(cell)
    t0 = time.perf_counter()
    summ = launch(scenario_file, list(cell.overrides), out=cdir, topology="router", record=False, figure=False,
                  stop=stop, log=lambda msg: None)  # fmt: skip
    return summ, time.perf_counter() - t0, cdir


def _timing(wall: float) -> dict[str, Any]:
    return {
        "wall_time_s": wall,
        "batch_wall_time_s": wall,
        "batch_runs": 1,
        "worker": f"{os.uname().nodename}:{os.getpid()}",
    }


def _lockstep_run(cell: Cell, scn: Scenario, scenario_file: Path, out: Path, stop: threading.Event) -> dict[str, Any]:
    """A lockstep networked run's row, with its largest difference from the in-process twin."""
    from sim.engine.batch import simulate

    summ, wall, cdir = _launch(cell, scenario_file, out, stop)
    if stop.is_set() or not summ.get("complete", False):
        raise Interrupted
    twin = simulate(scn)
    with np.load(cdir / "trajectory.npz") as z:
        xn = z["x"]
    row = summary_row(cell, scn, {**summ, "engine": "networked"})
    row.update(twin_max_abs_diff=_max_abs_diff(xn, twin.x), **_timing(wall))
    return row


def _realtime_run(
    cell: Cell, scn: Scenario, scenario_file: Path, out: Path, stop: threading.Event
) -> dict[str, Any] | str:
    """A realtime networked run's row, as measured; the refusal's text if it was refused before it started.

    A run that did not complete (an agent lost, the start window passed) is a row too: it is
    degraded, and its summary says why. Only a stop ends the sweep.
    """
    try:
        summ, wall, _ = _launch(cell, scenario_file, out, stop)
    except Exception as exc:  # a refusal is the cell's error; anything else is the sweep's crash
        why = admission_refusal(exc)
        if why is None:
            raise
        return why
    if stop.is_set():
        raise Interrupted
    row = summary_row(cell, scn, {**summ, "engine": "networked"})
    row.update(_timing(wall))
    return row


def read_errors(out: str | Path) -> dict[str, Any]:
    """The runs the last networked call refused before they started (``errors.json``), by run folder; {} if none."""
    path = Path(out) / ERRORS
    if not path.exists():
        return {}
    try:
        return dict(json.loads(path.read_text()).get("refused", {}))
    except (ValueError, AttributeError):
        return {}


def cell_folder(cell: Cell) -> str:
    """A networked run's folder under ``cells/``: named by its grid values and seed, not its cell number.

    A grown sweep numbers its cells anew, so a number would name another run's folder.
    """
    digest = hashlib.sha256(json.dumps([canon(list(cell.values)), cell.seed], default=str).encode())
    return f"{digest.hexdigest()[:12]}-seed{cell.seed}"


def _max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b|, NaN where exactly one is NaN counting as infinite; inf if the shapes differ."""
    if a.shape != b.shape:
        return math.inf
    both = np.isnan(a) & np.isnan(b)
    d = np.where(both, 0.0, np.abs(a - b))
    return float(np.nan_to_num(d, nan=math.inf).max()) if d.size else 0.0


_SWEEP_HEADER = re.compile(r"^\s*\[\s*sweep\s*(\.|\])")
_HEADER = re.compile(r"^\s*\[")


def _plain_scenario_file(plan: Plan, out: Path) -> Path:
    """A scenario file the agents can load: the original, or (if it has a [sweep] table) a copy without it.

    The copy drops the lines of the ``[sweep]`` tables and is checked to parse to the
    same scenario; relative file names in it would then point into ``out``, so a
    scenario that names files must keep its grid on the command line instead.
    """
    if not plan.had_sweep_table:
        return plan.scenario
    keep, skipping = [], False
    for line in plan.scenario.read_text().splitlines():
        if _HEADER.match(line):
            skipping = bool(_SWEEP_HEADER.match(line))
        if not skipping:
            keep.append(line)
    text = "\n".join(keep) + "\n"
    try:
        same = tomllib.loads(text) == plan.raw
    except tomllib.TOMLDecodeError:
        same = False
    if not same:
        raise SweepError(
            f"--networked: cannot separate the [sweep] table of {plan.scenario} from the scenario (is it an inline "
            "table before the others?); give the grid with --grid instead"
        )
    if '"file"' in json.dumps(plan.raw) or "'file'" in repr(plan.raw):
        raise SweepError(
            f"--networked: {plan.scenario} names a file relative to its folder and has a [sweep] table; "
            "give the grid with --grid instead"
        )
    path = out / "scenario.toml"
    write_shared(path, text)
    return path


def _convergence(task: Task, res: Any, stop: threading.Event | None) -> list[dict[str, Any]] | None:
    """Each variant's ``convergence`` block when its ``run.converge`` is set ([] when none is; None if stopped).

    The batch is run again at dt / 2 and dt / 4 (:func:`sim.results.convergence.rescale`),
    as one batch per step: every distinct run of the sweep is checked.
    """
    from sim.engine.batch import simulate_batch
    from sim.results.convergence import FACTORS, judge, metrics_of, rescale, step_notes

    if not any(v.run.converge for v in task.variants):
        return []
    levels = [[metrics_of(v, res.variant(b)) for b, v in enumerate(task.variants)]]
    scale = [math.nan] * len(task.variants)
    for f in FACTORS[1:]:
        finer = [rescale(v, f) for v in task.variants]
        fres = simulate_batch(finer, stop=stop)
        if not fres.complete:
            return None
        levels.append([metrics_of(s, fres.variant(b)) for b, s in enumerate(finer)])
        scale = [float(np.nanmax(np.abs(fres.variant(b).r_avg))) for b in range(len(finer))]
    return [
        judge([v.run.dt / f for f in FACTORS], [lv[b] for lv in levels], scale[b], v.run.converge_tolerance,
              step_notes(v))
        for b, v in enumerate(task.variants)
    ]  # fmt: skip


def run_task(task: Task, stop: threading.Event | None = None) -> list[dict[str, Any]] | None:
    """Simulate one batch; the rows of every run it stands for (None if ``stop`` ended it early)."""
    from sim.engine.batch import simulate_batch
    from sim.results.summary import summary

    res = simulate_batch(task.variants, stop=stop)
    if not res.complete:
        return None
    conv = _convergence(task, res, stop)
    if conv is None:
        return None
    worker = f"{os.uname().nodename}:{os.getpid()}"
    share = res.wall_time_s / len(task.variants)
    rows = []
    for b, cell, scn in task.runs:
        summ = summary(scn, res.variant(b), {"engine": "in-process"})
        if conv:
            summ["convergence"] = conv[b]
        row = summary_row(cell, scn, summ)
        row.update(wall_time_s=share, batch_wall_time_s=res.wall_time_s, batch_runs=len(task.variants), worker=worker)
        rows.append(row)
    return rows
