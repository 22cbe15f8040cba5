"""``run.dt = "auto"`` for a sweep: the step chosen once on the cells its findings come from, then refined.

The rule (:data:`CELLS_RULE`): for each algorithm, the cells with each swept key at its smallest
and at its largest value, every other key at its first listed value, first seed (a sensing
interval swept is one of those keys, so its finest value is among them). Those runs are made at
``1e-3 / 2**k`` (k = 0 .. 6) from the coarsest step the file loads at, each finer level a
:func:`sim.results.convergence.rescale` of it (a count given in steps keeps its duration, as in
``hetdat sim``'s search, :mod:`sim.engine.autostep`), and the first step at which every one of
them agrees with its half (:func:`sim.results.convergence.judge` at ``run.converge_tolerance``;
a diverged run fails) is the sweep's first step. The whole sweep is run there and checked
(:func:`sim.study.check.step_check`); while a crossover moves by more than the tolerance between
dt and dt / 2, the step is halved and the WHOLE sweep run again (every finding then comes from one
step), up to k = 6. ``check.json`` and ``sweep.json`` get ``dt_choice``: the rule, the cells, each
step tried with each cell's metrics, each comparison, each refinement's crossovers, and the outcome.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sim.results.convergence import TAIL_METRICS, judge, rescale
from sim.scenario.runconfig import AUTO_LEVELS, AUTO_START, step_of
from sim.study.check import check_task
from sim.study.executors import run_local
from sim.study.grid import SweepError, canon
from sim.study.plan import DEFAULT_BATCH, Plan, make_plan, make_tasks
from sim.study.store import read_manifest, same_sweep_family, write_shared

CELLS_RULE = (
    "for each algorithm, each swept key at its smallest and at its largest value (numbers; other values: the "
    "first and last listed), every other key at its first listed value, the first seed; a swept sensing "
    "interval is one of those keys, so its finest value is among them"
)
RULE = (
    f"the largest step {AUTO_START:g} / 2^k, k = 0..{AUTO_LEVELS - 1}, at which every choice cell's tail metrics "
    "agree with the half step's within run.converge_tolerance (a diverged run fails); then the whole sweep at "
    "that step, halved and rerun whole while a crossover moves by more than the tolerance between dt and dt/2"
)

CHOSEN_TAG = "(chosen by run.dt = auto)"
"""Ends the ``--set``-like item that names the chosen step in a folder's identity."""


def is_auto(plan: Plan) -> bool:
    """Whether the sweep's runs have ``run.dt = "auto"``.

    Raises
    ------
    SweepError
        When some runs have it and others a number (a grid over ``run.dt`` mixing both).
    """
    flags = {bool(s.run.dt_auto) for s in plan.scenarios}
    if len(flags) > 1:
        raise SweepError('--grid run.dt: "auto" and numbers in one sweep; choose one (the sweep chooses one step)')
    return flags == {True}


def _ends(values: list[Any]) -> list[Any]:
    nums = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    lo, hi = (min(values), max(values)) if nums else (values[0], values[-1])
    return [lo] if canon(lo) == canon(hi) else [lo, hi]


def choice_cells(plan: Plan) -> list[int]:
    """Indices in ``plan.cells`` of the runs the step is chosen on (:data:`CELLS_RULE`)."""
    keys = list(plan.keys)
    alg_at = keys.index("algorithm.id") if "algorithm.id" in keys else None
    first = [plan.grid[k][0] for k in keys]
    wanted: set[str] = set()
    algs = plan.grid["algorithm.id"] if alg_at is not None else [None]
    for alg in algs:
        base = list(first)
        if alg_at is not None:
            base[alg_at] = alg
        wanted.add(canon(base))
        for i, k in enumerate(keys):
            if i == alg_at:
                continue
            for v in _ends(plan.grid[k]):
                wanted.add(canon([*base[:i], v, *base[i + 1 :]]))
    return [n for n, c in enumerate(plan.cells) if c.rep == 0 and canon(list(c.values)) in wanted]


def first_plan(plan: Plan) -> tuple[int, Plan, list[dict[str, Any]]]:
    """The sweep loaded at the coarsest candidate whose durations are whole steps, and the candidates skipped."""
    skipped = []
    for k in range(AUTO_LEVELS):
        try:
            p = make_plan(plan.scenario, (*plan.sets, f"run.dt={step_of(k)!r}"), plan.grid, plan.repeat, plan.networked)
        except SweepError as exc:
            skipped.append({"dt": step_of(k), "why": str(exc)})
            continue
        return k, p, skipped
    raise SweepError(f'run.dt = "auto": no step {AUTO_START:g} / 2^k holds the sweep: {skipped[-1]["why"]}')


def at_level(base: Plan, k0: int, k: int, identity: dict[str, Any]) -> Plan:
    """The sweep at ``step_of(k)``: every run of ``base`` (loaded at ``step_of(k0)``) rescaled, its step named."""
    scns = [rescale(s, 2 ** (k - k0)) for s in base.scenarios]
    ident = {**identity, "sets": [*identity.get("sets", []), f"run.dt={step_of(k)!r} {CHOSEN_TAG}"]}
    return dataclasses.replace(base, scenarios=scns, identity=ident)


class Chooser:
    """Runs the choice cells at each candidate step (each distinct run once) and compares each with its half."""

    def __init__(self, base: Plan, k0: int, jobs: int, stop: threading.Event, say: Callable[[str], None]) -> None:
        self.base, self.k0, self.jobs, self.stop, self.say = base, k0, jobs, stop, say
        self.idx = choice_cells(base)
        self.at: dict[int, dict[tuple[int, int], dict[str, Any]]] = {}
        self.tried: list[dict[str, Any]] = []
        self.pairs: list[dict[str, Any]] = []

    def level(self, k: int) -> dict[tuple[int, int], dict[str, Any]]:
        """Each choice cell's metrics, reference scale and step count at ``step_of(k)``."""
        if k in self.at:
            return self.at[k]
        cells = [self.base.cells[n] for n in self.idx]
        scns = [rescale(self.base.scenarios[n], 2 ** (k - self.k0)) for n in self.idx]
        got: dict[tuple[int, int], dict[str, Any]] = {}

        def on_rows(rows: list[dict[str, Any]]) -> None:
            got.update({(r["cell"], r["rep"]): r for r in rows})

        run_local(make_tasks(cells, scns, DEFAULT_BATCH, self.jobs), self.jobs, self.stop, on_rows, fn=check_task)
        self.at[k] = got
        div = sum(bool(r["metrics"].get("diverged")) for r in got.values())
        self.say(f"dt = {step_of(k):g} s: {len(got)} choice runs done" + (f", {div} diverged" if div else ""))
        self.tried.append({"dt": step_of(k), "runs": [
            {"cell": self.base.describe(c), "metrics": {m: got[c.key]["metrics"].get(m) for m in TAIL_METRICS},
             "diverged": bool(got[c.key]["metrics"].get("diverged"))} for c in cells],
            "accuracy": sorted({w for s in scns for w in s.accuracy})})  # fmt: skip
        return got

    def choose(self, tol: float) -> int | None:
        """The first k whose choice runs all agree with k + 1 (None: no candidate did)."""
        for k in range(self.k0, AUTO_LEVELS):
            coarse, fine = self.level(k), self.level(k + 1)
            worst, ok, why = 0.0, True, []
            for n in self.idx:
                key = self.base.cells[n].key
                a, b = coarse[key]["metrics"], fine[key]["metrics"]
                j = judge([step_of(k), step_of(k + 1)], [a, b], fine[key]["scale"], tol)
                if not j["converged"]:
                    ok = False
                    why.append(self.base.describe(self.base.cells[n]))
                w = j["worst_relative_change"]
                worst = math.inf if w is None else max(worst, w)
            self.pairs.append({"dt": [step_of(k), step_of(k + 1)], "worst_relative_change": worst, "agree": ok,
                               "disagree": why})  # fmt: skip
            state = "agree" if ok else f"disagree ({len(why)} of {len(self.idx)} runs; worst change {worst:.3g})"
            self.say(f"dt = {step_of(k):g} s against {step_of(k + 1):g} s: {state}")
            if ok:
                return k
        return None


def record(ch: Chooser, tol: float, skipped: list[dict[str, Any]]) -> dict[str, Any]:
    """The ``dt_choice`` block so far: the rules, the cells, each step tried, each comparison."""
    return {
        "rule": RULE, "cells_rule": CELLS_RULE, "tolerance": tol,
        "cells": [ch.base.describe(ch.base.cells[n]) for n in ch.idx],
        "not_whole_steps": skipped, "tried": ch.tried, "comparisons": ch.pairs,
        "first_choice": None, "refinements": [], "chosen": None, "converged": None, "why": "",
    }  # fmt: skip


def start_over(out: Path, plan: Plan, force: bool) -> bool:
    """Whether the folder must be started over for the auto sweep ``plan``; refuse one holding another sweep.

    An auto sweep does not resume or grow a folder (its step is chosen again, and may differ): a
    folder holding this sweep (the same scenario and ``--set`` items, at any step) is started over.

    Raises
    ------
    SweepError
        When the folder holds another sweep and ``force`` was not given.
    """
    old = None if force else read_manifest(out)
    if old is None:
        return force
    ident = dict(old.get("identity", {}))
    ident["sets"] = [x for x in ident.get("sets", []) if not str(x).endswith(CHOSEN_TAG)]
    base = dataclasses.replace(plan, identity={**plan.identity, "sets": [
        x for x in plan.identity.get("sets", []) if not str(x).endswith(CHOSEN_TAG)]})  # fmt: skip
    if same_sweep_family({"identity": ident}, base):
        raise SweepError(f'{out}: holds another sweep; use --force to start it over, or another --out (a run.dt = '
                         '"auto" sweep does not grow a folder: its step is chosen again)')  # fmt: skip
    return True


def add_to_folder(out: Path, block: dict[str, Any], name: str) -> None:
    """Add ``dt_choice`` to the folder's ``name`` (``sweep.json`` or ``check.json``)."""
    path = out / name
    doc = json.loads(path.read_text()) if path.exists() else {}
    doc["dt_choice"] = block
    write_shared(path, json.dumps(doc, indent=1, default=str) + "\n")


__all__ = ["CELLS_RULE", "CHOSEN_TAG", "RULE", "Chooser", "add_to_folder", "at_level", "choice_cells", "first_plan",
           "is_auto", "record", "start_over", "step_of"]  # fmt: skip
