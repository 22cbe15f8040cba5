"""A sweep's step check: the runs its crossovers are drawn from, and a stated sample of the rest, rerun at finer steps.

After the sweep's runs at dt, :func:`step_check` finds the crossovers
(:func:`sim.study.crossover.crossovers`) and reruns at dt / 2 every run a crossover is
drawn from (the cells on both sides of it, both algorithms, every seed) and a seeded
sample of the other distinct runs (:data:`SAMPLE_FRACTION` of them, at most
:data:`SAMPLE_CAP`); at dt / 4 the runs whose pair disagrees and the runs of a crossover
that moved. A crossover is checked as itself: it is recomputed from its runs at each
step, and is converged when its value moves by at most the tolerance between dt and
dt / 2 (:func:`sim.results.convergence.step_trend` says which way and, where first
order, its limit). Where the bracket moves to other cells, those are rerun too, up to
the range swept. Each checked run's ``converged`` column is filled as ``--converge``
fills it, and ``check.json`` in the folder holds what was checked, how it was chosen,
each crossover at each step, and the cost. ``every=True`` (``--converge``) checks every
run at dt / 2 and dt / 4. The runs of the findings that are not crossovers (the asymmetric-loss
drift's two cells, the trade-off map's runs: :mod:`sim.study.findings`) are rerun too, outside
the sample. Where a run's levels draw different realizations of its random impairments, every
seed of its cell is rerun and the cell judged on the seeds' means (:mod:`sim.study.noisy`), and
a crossover of such runs whose value at dt / 2 lies in its seeds' interval at dt has not moved.
Each envelope crossover (each algorithm at its best tuning, :func:`sim.study.findings.envelope_found`)
is checked the same way on the runs of the tunings that were best at dt (``envelope_crossovers``).
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.results.convergence import TAIL_METRICS, judge, metrics_of, rescale, step_notes, step_trend
from sim.scenario.model import Scenario
from sim.study.crossover import TRACK, Found, crossing, crossovers
from sim.study.dataset import Stat, Sweep, read_sweep, stat
from sim.study.executors import Interrupted, run_local
from sim.study.grid import canon
from sim.study.noisy import RULE as NOISY_RULE
from sim.study.noisy import draws_differ, judge_seeds, within_interval
from sim.study.plan import DEFAULT_BATCH, Cell, Plan, Task, make_tasks, run_key
from sim.study.store import Store, write_shared

CHECK_FILE = "check.json"
ENV = "HETDAT_STEP_CHECK"
"""``HETDAT_STEP_CHECK=0`` skips the default check (the test suite sets it); ``--converge`` still checks."""
REALTIME_WHY = (
    "realtime: measured, not step-checked: a realtime run is not reproducible, so no rerun at dt/2 is the same run; "
    "its in-process twins (twin/) are checked as any in-process sweep"
)
"""Why a realtime sweep's own runs are not step-checked: said first wherever its check is shown."""
SAMPLE_FRACTION = 0.1
SAMPLE_CAP = 8
PROGRESS_EVERY_S = 20.0  # a line at most this often while the check runs
MAX_ROUNDS = 6  # rounds of moving a crossover's bracket to the next cells before it is said to be unresolved

Key = tuple[int, int]


def check_skipped_by_env() -> bool:
    """Whether ``HETDAT_STEP_CHECK=0`` (or ``false``/``no``) is set."""
    return os.environ.get(ENV, "").strip().lower() in ("0", "false", "no")


def check_task(task: Task, stop: threading.Event | None = None) -> list[dict[str, Any]] | None:
    """Simulate one batch at its (finer) step; each run's tail metrics and reference scale (None if stopped)."""
    from sim.engine.batch import simulate_batch

    res = simulate_batch(task.variants, stop=stop)
    if not res.complete:
        return None
    out = []
    for b, cell, scn in task.runs:
        v = res.variant(b)
        out.append({"cell": cell.cell, "rep": cell.rep, "metrics": metrics_of(scn, v),
                    "scale": float(np.nanmax(np.abs(v.r_avg))), "steps": scn.run.n_steps})  # fmt: skip
    return out


def _row_metrics(row: dict[str, Any]) -> dict[str, Any]:
    return {**{m: row.get(m) for m in TAIL_METRICS}, "diverged": bool(row.get("diverged"))}


def _run_id(cell: Cell) -> str:
    return json.dumps([canon(list(cell.values)), cell.seed], default=str)


def bracket(f: Found) -> tuple[int, int] | None:
    """The indices in ``f.points`` of the two cells around the first change of order (None if it does not cross)."""
    prev = None
    for i, p in enumerate(f.points):
        e1 = math.inf if p["e1"] is None else p["e1"]
        e2 = math.inf if p["e2"] is None else p["e2"]
        if math.isinf(e1) and math.isinf(e2):
            continue
        d = e2 - e1
        sg = 1 if d > 0 else -1 if d < 0 else 0
        if sg == 0:
            continue
        if prev is not None and sg != prev[1]:
            return prev[0], i
        prev = (i, sg)
    return None


class Levels:
    """Each run's tail metrics at each step checked: factor 1 (dt, from the rows), 2, 4."""

    def __init__(self, rows: dict[Key, dict[str, Any]]) -> None:
        self.at: dict[int, dict[Key, dict[str, Any]]] = {1: {k: _row_metrics(r) for k, r in rows.items()}, 2: {}, 4: {}}
        self.scale: dict[Key, float] = {}
        self.steps = 0

    def stats(self, sw: Sweep, f: Found, i: int, factor: int) -> tuple[Stat, Stat] | None:
        """Both algorithms' error at point ``i`` of ``f`` at ``dt / factor`` (None if a run was not rerun there)."""
        out = []
        for alg in (1, 2):
            rows = sw.where(alg, at_point(f, i, alg))
            got = [self.at[factor].get((r["cell"], r["rep"])) for r in rows]
            if not got or any(g is None for g in got):
                return None
            out.append(stat([{TRACK: g[TRACK], "diverged": g["diverged"]} for g in got], TRACK))  # type: ignore[index]
        return out[0], out[1]


def at_point(f: Found, i: int, alg: int) -> dict[str, Any]:
    """The grid values of ``alg``'s runs at point ``i`` of ``f``: held, the key, and an envelope point's tuning."""
    return {**f.held, f.key: f.points[i]["x"], **f.points[i].get(f"t{alg}", {})}


def _keys_at(sw: Sweep, f: Found, lo: int, hi: int) -> set[Key]:
    keys: set[Key] = set()
    for i in range(lo, hi + 1):
        for alg in (1, 2):
            keys |= {(r["cell"], r["rep"]) for r in sw.where(alg, at_point(f, i, alg))}
    return keys


class Tracked:
    """One crossover being checked: its cells (a range of ``f.points``) and its value at each step."""

    def __init__(self, f: Found, lo: int, hi: int) -> None:
        self.f, self.lo, self.hi = f, lo, hi
        self.first = (lo, hi)
        self.values: dict[int, float | None] = {}
        self.intervals: dict[int, tuple[float | None, float | None]] = {}
        self.noisy = False  # its runs' levels draw different realizations: a move within its interval is no move
        self.brackets: dict[int, tuple[float, float]] = {}
        self.why = ""
        self.lost = False  # the bracket left the range swept, or the order is undecided

    def evaluate(self, sw: Sweep, lv: Levels, factor: int) -> str:
        """``"ok"``, ``"missing"`` (runs to rerun), ``"moved"`` (the cells widened) or ``"lost"`` at ``dt / factor``."""
        xs, s1, s2 = [], [], []
        for i in range(self.lo, self.hi + 1):
            st = lv.stats(sw, self.f, i, factor)
            if st is None:
                return "missing"
            xs.append(float(self.f.points[i]["x"]))
            s1.append(st[0])
            s2.append(st[1])
        c = crossing(xs, s1, s2)
        if c.crosses:
            self.values[factor] = c.value
            self.intervals[factor] = (c.low, c.high)
            if c.value is None and c.low is not None and c.high is not None:
                self.brackets[factor] = (c.low, c.high)
            return "ok"
        step = f"dt/{factor}" if factor > 1 else "dt"
        if c.lower_first is None:
            self.lost, self.why = True, f"at {step} neither algorithm is lower in the cells checked"
            return "lost"
        right = c.lower_first == self.f.result.lower_first  # the order before the crossover holds on: it moved up
        n = len(self.f.points)
        if (right and self.hi + 1 >= n) or (not right and self.lo == 0):
            where = "above" if right else "below"
            self.lost, self.why = True, f"at {step} it moves {where} the range swept (no crossover there)"
            return "lost"
        self.hi, self.lo = (self.hi + 1, self.lo) if right else (self.hi, self.lo - 1)
        return "moved"

    def moved(self, a: float, b: float, tolerance: float) -> bool:
        """Whether it moved from ``a`` (dt) to ``b`` (dt/2): beyond the tolerance and, if noisy, its interval at dt."""
        span = float(self.f.range[1] - self.f.range[0])
        return moved_beyond(a, b, span, tolerance) and not (self.noisy and within_interval(b, self.intervals.get(1)))

    def as_json(self, dts: Sequence[float], tolerance: float) -> dict[str, Any]:
        """The crossover at each step, its trend, and whether it converged (``check.json``'s ``crossovers``)."""
        f = self.f
        factors = [k for k in (1, 2, 4) if k in self.values]
        vals = [self.values[k] for k in factors]
        trend = step_trend([dts[0] / k for k in factors], vals)
        span = float(f.range[1] - f.range[0])
        converged: bool | None = None
        why = self.why
        if not self.lost and len(vals) >= 2:
            a, b = vals[0], vals[1]
            if a is not None and b is not None:
                change = abs(a - b) / max(abs(b), 1e-3 * span, 1e-300)
                converged = not self.moved(a, b, tolerance)
                inside = self.noisy and moved_beyond(a, b, span, tolerance) and converged
                why = why or (f"moves {change:.1%} from dt to dt/2 (tolerance {tolerance:.0%})"
                              + (", within its seeds' 95 % interval at dt (noisy runs)" if inside else ""))  # fmt: skip
            else:
                same = self.brackets.get(1) == self.brackets.get(2) and 1 in self.brackets
                converged = bool(same)
                why = why or ("a diverged cell: not interpolated; " + ("the same cells bracket it at dt and dt/2"
                              if same else "other cells bracket it at dt/2"))  # fmt: skip
        elif self.lost:
            converged = False
        lo, hi = self.first
        pts = f.points[self.lo : self.hi + 1]
        tunings = {"tunings": [{str(a): p.get(f"t{a}") for a in (1, 2)} for p in pts]} if "t1" in f.points[0] else {}
        return {**tunings,
            "key": f.key, "held": f.held, "dt": [dts[0] / k for k in factors], "values": vals,
            "trend": trend, "converged": converged, "why": why, "tolerance": tolerance, "noisy": self.noisy,
            "interval": [list(self.intervals[k]) if k in self.intervals else None for k in factors],
            "bracket": [f.points[lo]["x"], f.points[hi]["x"]],
            "cells_checked": [p["x"] for p in f.points[self.lo : self.hi + 1]],
        }  # fmt: skip


class Runner:
    """Reruns the runs asked for at ``dt / factor``, each distinct run once, into :class:`Levels`."""

    def __init__(self, plan: Plan, lv: Levels, jobs: int, stop: threading.Event, batch: int) -> None:
        self.plan, self.lv, self.jobs, self.stop, self.batch = plan, lv, jobs, stop, batch
        self.by_key = {c.key: (c, s) for c, s in zip(plan.cells, plan.scenarios, strict=True)}
        groups: dict[Any, list[Key]] = {}
        for c, s in zip(plan.cells, plan.scenarios, strict=True):
            groups.setdefault(run_key(s), []).append(c.key)
        self.group_of = {k: g for g in groups.values() for k in g}
        self.groups = list(groups.values())
        self.distinct = {2: 0, 4: 0}
        self.repeat = plan.repeat
        self._differs: dict[int, bool] = {}

    def differs(self, key: Key) -> bool:
        """Whether the run's levels draw different realizations (:func:`sim.study.noisy.draws_differ`), cached."""
        g = id(self.group_of.get(key))
        if g not in self._differs:
            self._differs[g] = key in self.by_key and draws_differ(self.by_key[key][1])
        return self._differs[g]

    def seeds(self, key: Key) -> list[Key]:
        """Every seed of ``key``'s cell."""
        return [(key[0], r) for r in range(self.repeat)]

    def run(self, keys: set[Key], factor: int) -> None:
        """Rerun ``keys`` (and every run each stands for) at ``dt / factor`` where not yet done."""
        keys = set(keys) | {s for k in keys if self.differs(k) for s in self.seeds(k)}  # noisy: judged on its seeds
        todo = sorted({m for k in keys if k not in self.lv.at[factor] for m in self.group_of.get(k, [k])})
        todo = [k for k in todo if k not in self.lv.at[factor] and k in self.by_key]
        if not todo:
            return
        cells = [self.by_key[k][0] for k in todo]
        scns: list[Scenario] = [rescale(self.by_key[k][1], factor) for k in todo]
        tasks = make_tasks(cells, scns, self.batch, self.jobs)
        self.distinct[factor] += sum(len(t.variants) for t in tasks)
        self.lv.steps += sum(v.run.n_steps for t in tasks for v in t.variants)

        total, done, start = len(todo), [0], time.perf_counter()
        shown = [0.0]

        def on_rows(rows: list[dict[str, Any]]) -> None:
            for r in rows:
                self.lv.at[factor][(r["cell"], r["rep"])] = r["metrics"]
                self.lv.scale[(r["cell"], r["rep"])] = r["scale"]
            done[0] += len(rows)
            now = time.perf_counter() - start
            if now - shown[0] >= PROGRESS_EVERY_S or done[0] == total:  # long work shows it is moving
                shown[0] = now
                left = now / done[0] * (total - done[0])
                print(f"hetdat sweep: step check at dt/{factor}: {done[0]} of {total} runs ({now:.0f} s, about "
                      f"{left:.0f} s left)", file=sys.stderr, flush=True)  # fmt: skip

        run_local(tasks, self.jobs, self.stop, on_rows, fn=check_task)


def _sample(runner: Runner, taken: set[Key], seed: int) -> tuple[list[Key], int, int]:
    """A seeded sample of the distinct runs not in ``taken``: its keys, how many it drew and of how many."""
    rest = [g for g in runner.groups if not any(k in taken for k in g)]
    n = len(rest)
    k = min(SAMPLE_CAP, math.ceil(SAMPLE_FRACTION * n)) if n else 0
    picked = random.Random(seed).sample(range(n), k)
    return [key for i in sorted(picked) for key in rest[i]], k, n


def _distinct(runner: Runner, keys: set[Key]) -> set[int]:
    """The distinct runs (engine runs, one per group of identical rows) that ``keys`` stand for."""
    return {id(runner.group_of.get(k)) for k in keys}


def moved_beyond(a: float, b: float, span: float, tol: float) -> bool:
    """Whether a crossover moved from ``a`` (coarser step) to ``b`` by more than ``tol`` of ``|b|``.

    The floor, a thousandth of the range swept, keeps a crossover near 0 from being judged against itself.
    """
    return abs(a - b) > tol * max(abs(b), 1e-3 * span, 1e-300)


def _judge_pair(lv: Levels, runner: Runner, key: Key, tol: float) -> bool:
    if runner.differs(key):
        got = _seed_levels(lv, runner.seeds(key), (1, 2))
        return got is None or bool(judge_seeds([1.0, 0.5], got, lv.scale.get(key, math.nan), tol)["converged"])
    a, b = lv.at[1].get(key), lv.at[2].get(key)
    if a is None or b is None:
        return True
    return bool(judge([1.0, 0.5], [a, b], lv.scale.get(key, math.nan), tol)["converged"])


def _seed_levels(lv: Levels, seeds: list[Key], factors: Sequence[int]) -> list[list[dict[str, Any]]] | None:
    """Each seed's metrics at each of ``factors`` (None if a seed was not run at one)."""
    if any(k not in lv.at[f] for f in factors for k in seeds):
        return None
    return [[lv.at[f][k] for k in seeds] for f in factors]


def _rounds(sw: Sweep, tracked: list[Tracked], lv: Levels, runner: Runner, tol: float, every: bool) -> None:
    """Rerun until every crossover is found at each step its runs were rerun at, moving brackets as needed."""
    for _ in range(MAX_ROUNDS):
        need2 = set().union(*(_keys_at(sw, t.f, t.lo, t.hi) for t in tracked)) if tracked else set()
        runner.run(need2, 2)
        need4 = {k for k in lv.at[2] if every or not _judge_pair(lv, runner, k, tol)}
        moved = False
        for t in tracked:
            if t.lost:
                continue
            state = t.evaluate(sw, lv, 2)
            moved |= state == "moved"
            v1, v2 = t.values.get(1), t.values.get(2)
            off = state != "ok" or v1 is None or v2 is None or t.moved(v1, v2, tol)
            if every or (off and state != "lost"):
                need4 |= _keys_at(sw, t.f, t.lo, t.hi)
        if moved:
            continue  # the widened cells at dt/2 first
        runner.run(need4, 4)
        for t in tracked:
            if not t.lost and all(k in lv.at[4] for k in _keys_at(sw, t.f, t.lo, t.hi)):
                moved |= t.evaluate(sw, lv, 4) == "moved"
        if not moved:
            return
    for t in tracked:
        if not t.lost and 2 not in t.values:
            t.lost, t.why = True, f"its bracket kept moving after {MAX_ROUNDS} rounds of rerunning the next cells"


def step_check(
    plan: Plan, out: Path, jobs: int = 1, stop: threading.Event | None = None, every: bool = False,
    batch: int | None = None, sweep_wall_s: float | None = None, log: Callable[[str], None] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Check the sweep in ``out`` at finer steps; fill the checked runs' ``converged`` and write ``check.json``.

    Parameters
    ----------
    plan : Plan
        The sweep's plan (every run at dt is in ``out``).
    out : Path
    jobs : int
        Processes for the reruns.
    stop : threading.Event, optional
        Set to end the check; raises :class:`sim.study.executors.Interrupted` (nothing is written).
    every : bool
        Check every run at dt / 2 and dt / 4 (``--converge``) instead of the crossovers' runs and a sample.
    batch : int, optional
        Distinct runs per engine batch.
    sweep_wall_s : float, optional
        The sweep's own wall time, to state the check's cost against.
    log : callable, optional
        Where progress lines go.

    Returns
    -------
    dict
        What ``check.json`` holds.
    """
    t0 = time.perf_counter()
    stop = stop or threading.Event()
    store = Store(out, plan)
    sw = read_sweep(out)
    lv = Levels(store.rows)
    runner = Runner(plan, lv, jobs, stop, batch or DEFAULT_BATCH)
    tol = plan.scenarios[0].run.converge_tolerance
    from sim.study.findings import envelope_found, finding_runs  # the report's selection: imported here, not at load

    tracked, tracked_env = _tracked(sw, lv, runner, crossovers(sw)), _tracked(sw, lv, runner, envelope_found(sw))
    both = tracked + tracked_env
    bracket_keys = set().union(*(_keys_at(sw, t.f, t.lo, t.hi) for t in both)) if both else set()

    found = {name: keys & set(runner.by_key) for name, keys in finding_runs(sw).items()}
    own = bracket_keys.union(*found.values())
    seed = plan.scenarios[0].run.seed
    if every:
        sample, k, n = [c.key for c in plan.cells], 0, 0
    else:
        sample, k, n = _sample(runner, {m for b in own for m in runner.group_of.get(b, [b])}, seed)
    if log:
        named = "".join(f", the {len(_distinct(runner, v))} distinct runs of the {name}" for name, v in found.items())
        env = f", {len(tracked_env)} envelope crossover(s)" if tracked_env else ""
        log(f"checking the runs of {len(tracked)} crossover(s){env}{named}" + ("" if every else
            f" and a sample of {k} of the other {n} distinct runs") + " at dt/2")  # fmt: skip
    runner.run(set(sample) | own, 2)
    if every:
        runner.run(set(sample), 4)
    _rounds(sw, both, lv, runner, tol, every)
    runs = _fill(plan, store, lv, tol, runner)
    dts = sorted({float(s.run.dt) for s in plan.scenarios}, reverse=True)
    wall = time.perf_counter() - t0
    sweep_steps = sum(v.run.n_steps for v in {run_key(s): s for s in plan.scenarios}.values())
    result = {
        "schema": 1,
        "how": "every run" if every else "default",
        "tolerance": tol,
        "sample": {"fraction": SAMPLE_FRACTION, "cap": SAMPLE_CAP, "seed": seed, "drawn": k, "of": n,
                   "how": "random.Random(run.seed).sample of the distinct runs no crossover is drawn from"},
        "crossover_runs": len(_distinct(runner, bracket_keys)),
        "finding_runs": {name: len(_distinct(runner, v)) for name, v in found.items()},
        "reruns": {"dt/2": runner.distinct[2], "dt/4": runner.distinct[4]},
        "cost": {"wall_s": wall, "steps": lv.steps, "sweep_steps": sweep_steps, "sweep_wall_s": sweep_wall_s},
        "crossovers": [t.as_json(dts, tol) for t in tracked],
        "envelope_crossovers": [t.as_json(dts, tol) for t in tracked_env],
        "noisy": {"rule": NOISY_RULE, "runs_judged_on_seeds": sum(r.get("by") is not None for r in runs.values())},
        "runs": runs,
    }  # fmt: skip
    # compact: a study's check holds every rerun's metrics at each step
    write_shared(out / CHECK_FILE, json.dumps(result, separators=(",", ":"), default=str) + "\n")
    return result


def _tracked(sw: Sweep, lv: Levels, runner: Runner, found: Sequence[Found]) -> list[Tracked]:
    """A :class:`Tracked` for each crossover of ``found`` that crosses, evaluated at dt."""
    out = []
    for f in found:
        br = bracket(f) if f.result.crosses else None
        if br is not None:
            t = Tracked(f, *br)
            t.evaluate(sw, lv, 1)
            t.noisy = any(runner.differs(k) for k in _keys_at(sw, f, *br))
            out.append(t)
    return out


def _fill(plan: Plan, store: Store, lv: Levels, tol: float, runner: Runner) -> dict[str, Any]:
    """Judge every rerun run, fill its row's ``converged`` columns; each run's levels by grid values and seed."""
    by_key = {c.key: (c, s) for c, s in zip(plan.cells, plan.scenarios, strict=True)}
    runs: dict[str, Any] = {}
    for key in sorted(lv.at[2]):
        if key not in store.rows or key not in by_key:
            continue
        cell, scn = by_key[key]
        factors = [f for f in (1, 2, 4) if key in lv.at[f]]
        j = judge([scn.run.dt / f for f in factors], [lv.at[f][key] for f in factors], lv.scale.get(key, math.nan),
                  tol, step_notes(scn, factors))  # fmt: skip
        entry = {"cell": cell.cell, "rep": cell.rep, "dt": j["dt"], "metrics": j["metrics"],
                 "converged": j["converged"], "notes": j["notes"]}  # fmt: skip
        seeds = runner.seeds(key)
        got = _seed_levels(lv, seeds, [f for f in factors if all(k in lv.at[f] for k in seeds)])
        if runner.differs(key) and got is not None and len(got) >= 2:
            fs = [f for f in factors if all(k in lv.at[f] for k in seeds)]
            js = judge_seeds([scn.run.dt / f for f in fs], got, lv.scale.get(key, math.nan), tol)
            j = {**j, "converged": js["converged"], "worst_relative_change": js["worst_relative_change"]}
            entry.update(converged=js["converged"], by=js["by"], seeds_judged=js)
        store.rows[key].update(converged=j["converged"], converge_worst_change=j["worst_relative_change"])
        runs[_run_id(cell)] = entry
    store.write()
    return runs


def skipped(out: Path, why: str) -> dict[str, Any]:
    """Write ``check.json`` saying the check was skipped and why; return it."""
    result = {"schema": 1, "how": "skipped", "why": why, "crossovers": [], "runs": {}}
    write_shared(out / CHECK_FILE, json.dumps(result, indent=1) + "\n")
    return result


def read_check(folder: str | Path) -> dict[str, Any] | None:
    """A sweep folder's ``check.json`` (None if it has none, a folder from before the default check)."""
    path = Path(folder) / CHECK_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        return None


def cost_line(res: dict[str, Any]) -> str:
    """The check's extra cost in one line, with what it reran and how the sample was drawn."""
    c, s, r = res["cost"], res["sample"], res["reruns"]
    what = ("every distinct run" if res["how"] == "every run" else
            f"the {res['crossover_runs']} distinct runs the crossovers are drawn from, "
            + "".join(f"the {n} of the {name}, " for name, n in res.get("finding_runs", {}).items())
            + "and a seeded sample of "
            f"{s['drawn']} of the other {s['of']} distinct runs ({s['fraction']:.0%}, at most {s['cap']}, "
            f"seed {s['seed']})")  # fmt: skip
    extra = f", +{c['wall_s'] / c['sweep_wall_s']:.0%} of the sweep's time" if c.get("sweep_wall_s") else ""
    return (f"step check: {what}: {r['dt/2']} distinct runs rerun at dt/2 and {r['dt/4']} at dt/4; "
            f"{c['wall_s']:.1f} s{extra}, {c['steps'] / max(1, c['sweep_steps']):.1f}x the sweep's steps")  # fmt: skip


__all__ = ["CHECK_FILE", "ENV", "REALTIME_WHY", "SAMPLE_CAP", "SAMPLE_FRACTION", "Interrupted", "bracket",
           "check_skipped_by_env", "check_task", "cost_line", "read_check", "skipped", "step_check"]  # fmt: skip
