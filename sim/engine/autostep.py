"""``run.dt = "auto"``: the largest step ``1e-3 / 2**k`` (k = 0 .. 6) whose tail metrics agree with its half.

The search runs 1e-3 s and 5e-4 s and compares them (:func:`sim.results.convergence.judge`, at
``run.converge_tolerance``); where they disagree, 5e-4 s against 2.5e-4 s, and so on, each run
reused. A level that diverges (or is not complete) fails. The chosen step's check is the
comparison that chose it. The levels are the scenario loaded at the first step whose durations
given in seconds are whole steps (1e-3 s for most files), then :func:`sim.results.convergence.rescale`
of it, so a count given in steps (an agent's ``period``, a channel's ``every``) is a count of
that first step's steps and keeps its duration in seconds at every finer one, as ``--converge``
does. Budgets are checked at the finest step the search may run, ``1e-3 / 2**7`` (the half of the
finest candidate), before anything runs.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.wire.atomic import write_atomic
from sim.engine.batch import Result, simulate
from sim.results.convergence import (
    TAIL_METRICS,
    check_seeds,
    judge,
    judge_seeds,
    metrics_of,
    rescale,
    same_realization,
    step_notes,
    trends,
)
from sim.results.outputs import write_outputs
from sim.results.paths import output_dir
from sim.results.summary import summary
from sim.scenario import budget
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario
from sim.scenario.runconfig import AUTO_LEVELS, AUTO_START, step_of

RULE = (
    f"the largest step {AUTO_START:g} / 2^k, k = 0..{AUTO_LEVELS - 1}, whose tail metrics agree with the half step's "
    "within run.converge_tolerance; a diverged level fails"
)


@dataclass
class Choice:
    """The search's record: each level run, each comparison, and the chosen level (None when none passed)."""

    tolerance: float
    levels: dict[int, dict[str, Any]] = field(default_factory=dict)
    pairs: list[dict[str, Any]] = field(default_factory=list)
    chosen: int | None = None
    skipped: list[dict[str, Any]] = field(default_factory=list)

    def block(self) -> dict[str, Any]:
        """The ``dt_choice`` block of ``summary.json``."""
        tried = [self.levels[k] for k in sorted(self.levels)]
        return {
            "rule": RULE,
            "tolerance": self.tolerance,
            "tried": tried,
            "comparisons": self.pairs,
            "not_whole_steps": self.skipped,
            "chosen": None if self.chosen is None else self.levels[self.chosen]["dt"],
            "finest_tried": tried[-1]["dt"] if tried else None,
        }


def first_level(loader: Callable[[float], Scenario]) -> tuple[int, Scenario, list[dict[str, Any]]]:
    """The coarsest candidate at which the scenario loads (its durations whole steps), and the ones that did not.

    Raises
    ------
    ScenarioError
        When no candidate step can hold the scenario's durations (cannot happen for a file that
        loaded with ``dt = "auto"``: it was validated at the finest candidate).
    """
    skipped = []
    for k in range(AUTO_LEVELS):
        try:
            return k, loader(step_of(k)), skipped
        except ScenarioError as exc:
            skipped.append({"dt": step_of(k), "why": str(exc)})
    raise ScenarioError(f'run.dt = "auto": no step {AUTO_START:g} / 2^k holds the scenario: {skipped[-1]["why"]}')


def choose(
    loader: Callable[[float], Scenario],
    tolerance: float,
    say: Callable[[str], None] = lambda _: None,
    reload: Callable[[float, int], Scenario] | None = None,
) -> tuple[Choice, tuple[Scenario, Result, dict[str, Any]] | None]:
    """Search the candidates: the record, and the chosen level's scenario, run and comparison (None if none passed).

    Parameters
    ----------
    loader : callable
        The scenario at a given step (the file loaded with ``run.dt`` set to it).
    tolerance : float
        The run's ``converge_tolerance``.
    say : callable
        Told one line per level run (the command prints them).
    reload : callable, optional
        The scenario at a given step and ``run.seed``. Where a step and its half draw different
        realizations (:func:`sim.results.convergence.same_realization`) both are then run at
        ``run.check_seeds`` seeds and compared on the seeds' means
        (:func:`sim.results.convergence.judge_seeds`); the chosen run stays ``run.seed``'s.
    """
    k0, base, skipped = first_level(loader)
    for sk in skipped:
        say(f"dt = {sk['dt']:g} s not tried: {sk['why']}")
    choice = Choice(tolerance, skipped=skipped)
    runs: dict[int, tuple[Scenario, Result]] = {}
    seeds = check_seeds(base)
    reseeded: dict[int, Scenario] = {}  # the first level at each other seed, rescaled for the finer ones
    others: dict[int, list[dict[str, Any]]] = {}  # level -> the other seeds' metrics

    def other_seeds(k: int) -> list[dict[str, Any]]:
        if k not in others and reload is not None:
            say(
                f"dt = {step_of(k):g} s: the steps draw different realizations, so it runs at run.seed "
                f"{seeds[1]}..{seeds[-1]} too ({len(seeds)} times the runs; run.check_seeds or --check-seeds)"
            )
            out = []
            for sd in seeds[1:]:
                if sd not in reseeded:
                    reseeded[sd] = reload(step_of(k0), sd)
                scn = rescale(reseeded[sd], 2 ** (k - k0))
                res = simulate(scn)
                out.append(metrics_of(scn, res))
            others[k] = out
        return others[k]

    def level(k: int) -> tuple[Scenario, Result]:
        if k not in runs:
            scn = rescale(base, 2 ** (k - k0))
            res = simulate(scn)
            m = metrics_of(scn, res)
            choice.levels[k] = {
                "dt": scn.run.dt,
                "metrics": {key: m.get(key) for key in TAIL_METRICS},
                "diverged": bool(res.diverged),
                "diverged_at": res.diverged_at if res.diverged else None,
                "complete": bool(res.complete),
                "accuracy": list(scn.accuracy),
                "wall_time_s": res.wall_time_s,
            }
            state = f"diverged at t = {res.diverged_at:.4g} s" if res.diverged else "ran"
            say(f"dt = {scn.run.dt:g} s {state} ({res.wall_time_s:.1f} s)")
            runs[k] = (scn, res)
            for old in [j for j in runs if j < k - 1]:  # only the pair being compared is kept
                del runs[old]
        return runs[k]

    for k in range(k0, AUTO_LEVELS):
        scn, res = level(k)
        if res.diverged or not res.complete:
            continue  # a diverged level fails; the next is the next candidate
        fine, fres = level(k + 1)
        scale = float(np.nanmax(np.abs(fres.r_avg))) if fres.r_avg.size else math.nan
        metrics = [choice.levels[j]["metrics"] | {"diverged": choice.levels[j]["diverged"]} for j in (k, k + 1)]
        dts = [scn.run.dt, fine.run.dt]
        if reload is not None and not same_realization(scn, (1, 2)):
            per = [[metrics[0], *other_seeds(k)], [metrics[1], *other_seeds(k + 1)]]
            notes = step_notes(scn, (1, 2))
            pair = judge_seeds(dts, per, scale, tolerance, notes, seeds) | {"realization": "different"}
        else:
            pair = judge(dts, metrics, scale, tolerance) | {"realization": "same"}
        choice.pairs.append(
            {"dt": pair["dt"], "worst_relative_change": pair["worst_relative_change"], "agree": pair["converged"]}
            | ({"seeds": pair["seeds"]} if pair["realization"] == "different" else {})
        )
        if pair["converged"]:
            choice.chosen = k
            return choice, (scn, res, pair)
    return choice, None


def auto_run(
    scn: Scenario,
    reload: Callable[[list[str]], Scenario],
    out: str | Path | None,
    *,
    write: bool = True,
    figure: bool = True,
    force: bool = False,
    unskipped: bool = False,
) -> tuple[Scenario, Result | None, dict[str, Any] | None, Path | None, dict[str, Any]]:
    """``hetdat sim`` of a ``run.dt = "auto"`` scenario ``scn``: choose the step, then write that step's run.

    Parameters
    ----------
    scn : Scenario
    reload : callable
        The same file loaded with these ``--set`` items added (each level's ``run.dt``, a seed).
    out : str or Path, optional
        ``--out`` (None: ``out/<name>``); unused when ``write`` is False.
    write, figure, force
        Write the outputs (and the figure); skip the budget of the finest level.
    unskipped : bool
        Say that a skipped step check was asked for and is not skipped (choosing the step is checking it).

    Returns
    -------
    tuple
        The chosen level's scenario, its result and summary, the folder written (None when nothing
        was), and the search's record. When no candidate agrees with its half: the given scenario,
        None, None (there is no result; ``dt_choice.json`` is written, no ``summary.json``).
    """
    if not force:
        finest = rescale(scn, 2)  # the half of the finest candidate: the finest step the search may run
        try:
            budget.check(finest, mode="sim", figure=figure)
        except ScenarioError as exc:
            raise ScenarioError(f'run.dt = "auto": the search may run at dt = {finest.run.dt:g} s: {exc}') from None
    where = output_dir(out, scn.name) if write else None

    def say(line: str) -> None:
        print(f'hetdat sim: run.dt = "auto": {line}', file=sys.stderr, flush=True)

    tol = scn.run.converge_tolerance
    if unskipped:
        say("the step check is not skipped: choosing the step is comparing each step with its half")
    say(f"trying {AUTO_START:g} s and halving until a step agrees with its half ({RULE})")

    def again(dt: float, seed: int) -> Scenario:
        return reload([f"run.dt={dt!r}", f"run.seed={seed}"])

    choice, found = choose(lambda dt: reload([f"run.dt={dt!r}"]), tol, say, again)
    block = choice.block()
    if found is None:
        if where is not None:
            write_atomic(where / "dt_choice.json", json.dumps(block, indent=2) + "\n", share=True)
        return scn, None, None, where, block
    chosen, res, pair = found
    say(f"chose dt = {chosen.run.dt:g} s (it agreed with {chosen.run.dt / 2:g} s)")
    summ = summary(chosen, res, {"engine": "in-process"})
    summ["dt_choice"] = block
    summ["convergence"] = {**pair, "checked": True, **trends(pair), "by": "the dt = auto choice (its half agreed)"}
    if where is not None:
        write_outputs(where, chosen, res, summ, figure)
    return chosen, res, summ, where, block


def print_no_step(block: dict[str, Any], file: Any = None) -> None:
    """The table of a search where no step passed: each step's tail metrics, divergence and accuracy ratios."""
    f = file or sys.stderr
    print(
        f'hetdat sim: run.dt = "auto": NO step passed: none of the steps tried agrees with its half within '
        f"{block['tolerance']:g}; the finest tried is {block['finest_tried']:g} s. There is no result.",
        file=f,
    )
    change = {tuple(p["dt"])[0]: p["worst_relative_change"] for p in block["comparisons"]}
    heads = " ".join(f"{k:<25}" for k in TAIL_METRICS)
    print(f"  {'dt [s]':<12} {'diverged':<18} {heads} change to half", file=f)
    for lv in block["tried"]:
        div = f"at t = {lv['diverged_at']:.4g} s" if lv["diverged"] else "no"
        vals = " ".join(f"{'n/a' if v is None else f'{v:.4g}':<25}" for v in lv["metrics"].values())
        c = change.get(lv["dt"])
        print(f"  {lv['dt']:<12g} {div:<18} {vals} {'n/a' if c is None else f'{c:.3g}'}", file=f)
        for w in lv["accuracy"]:
            print(f"      accuracy at {lv['dt']:g}: {w}", file=f)
    print(
        "  fix: loosen run.converge_tolerance, shorten the gains or the stiff part the accuracy lines name, "
        "or give run.dt as a number (then checked at dt/2, and the result says whether it converged)",
        file=f,
    )
