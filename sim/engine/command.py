"""``hetdat sim``: simulate a scenario in process, write its outputs, print its summary."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.node.endings import stop_on_signals
from agents.wire.atomic import write_atomic
from sim.engine.batch import Result, simulate
from sim.results.convergence import check_finest, convergence, same_realization
from sim.results.outputs import write_outputs
from sim.results.paths import default_out, output_dir
from sim.results.summary import show_summary, summary
from sim.scenario import budget, diskspace
from sim.scenario.model import Scenario, load


def progress_printer(label: str) -> Callable[[float], None] | None:
    """A progress callback that redraws one stderr line, or None when stderr is not a terminal."""
    if not sys.stderr.isatty():
        return None

    def show(frac: float) -> None:
        print(f"\r  {label}: {100 * frac:5.1f} %", end="", file=sys.stderr, flush=True)

    return show


STEP_CHECK_ENV = "HETDAT_STEP_CHECK"
"""Set to ``0`` to skip ``hetdat sim``'s default step check (the test suite does, in tests/conftest.py)."""


def step_check_plan(args: argparse.Namespace, scn: Scenario) -> tuple[bool | str, str | None]:
    """Which step check ``hetdat sim`` runs, and why none when none (:func:`check_plan` of its flags)."""
    return check_plan(scn, no_check=getattr(args, "no_check", False), full=getattr(args, "converge", False))


def check_plan(
    scn: Scenario, *, no_check: bool = False, full: bool = False, no_check_why: str = "--no-check was given"
) -> tuple[bool | str, str | None]:
    """Which step check a run of ``scn`` gets, and why none when none.

    ``(True, None)``: down to dt / 4; ``("adaptive", None)``: dt / 4 only where dt and dt / 2
    disagree; ``(False, why)``: skipped, with the reason.

    The command line wins over the file, the file over the environment: ``no_check`` (``--no-check``,
    said as ``no_check_why``), then ``run.converge = false``, then ``full`` (``--converge``) or
    ``run.converge = true`` (the full check, as before the check was the default), then
    ``HETDAT_STEP_CHECK=0``.
    """
    if no_check:
        return False, no_check_why
    if scn.run.converge is False:
        return False, "run.converge = false in the scenario"
    if full or scn.run.converge:
        return True, None
    if os.environ.get(STEP_CHECK_ENV, "").strip() == "0":
        return False, f"{STEP_CHECK_ENV}=0 in the environment (the test suite sets it; its own tests check the step)"
    return "adaptive", None


def run_in_process(
    scn: Scenario,
    out: Path | None,
    figure: bool = True,
    converge: bool | str = False,
    skip_why: str | None = None,
    reseed: Callable[[int], Scenario] | None = None,
    on_result: Callable[[Result], None] | None = None,
) -> dict[str, Any]:
    """Simulate ``scn`` in process, write its outputs (if ``out``), return the summary.

    With ``converge`` the run is redone at finer steps (:func:`sim.results.convergence.convergence`:
    True is dt / 2 and dt / 4, ``"adaptive"`` dt / 4 only where dt and dt / 2 disagree) and the
    summary gets its ``convergence`` block; without it, ``skip_why`` (when given) is written there
    as ``{"checked": false, "why": skip_why}``. A diverged or interrupted run is not checked (a
    finer step does not check a result that is not there), and says so. ``reseed`` (``scn`` at
    another ``run.seed``) lets a check whose levels draw different realizations judge them over
    ``run.check_seeds`` seeds; the outputs written stay ``scn``'s run. ``on_result`` is given the
    engine's result (its arrays) as soon as the run ends.
    """
    show = progress_printer(f"simulating {scn.name}")
    stop = threading.Event()
    # Ctrl-C ends the run between two steps; what was run is still written, marked incomplete.
    previous = stop_on_signals(stop, (signal.SIGINT,))
    try:
        res = simulate(scn, show, stop)
    finally:
        signal.signal(signal.SIGINT, previous[signal.SIGINT])
    if show is not None:
        print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
    if on_result is not None:
        on_result(res)
    summ = summary(scn, res, {"engine": "in-process"})
    if converge and (res.diverged or not res.complete):
        why = "the run diverged" if res.diverged else "the run was interrupted"
        summ["convergence"] = {"checked": False, "why": f"{why}: there is no result at dt to check"}
    elif not converge and skip_why is not None:
        summ["convergence"] = {"checked": False, "why": skip_why}
    # The run's own outputs first, so a Ctrl-C during the reruns still leaves what ran.
    if out is not None:
        write_outputs(out, scn, res, summ, figure)
    if converge and "convergence" not in summ:
        summ["convergence"] = _check(scn, summ, out, full=converge is True, reseed=reseed)
    return summ


def _check(
    scn: Scenario, summ: dict[str, Any], out: Path | None, full: bool, reseed: Callable[[int], Scenario] | None
) -> dict[str, Any]:
    """The step check of a written run, its cost printed before (from the run's wall time) and after."""
    wall, dt = summ["wall_time_s"], scn.run.dt
    later = "and" if full else "and, only if they disagree,"
    n = scn.run.check_seeds if reseed is not None and not same_realization(scn) else 1
    if n > 1:  # R seeds at every level: R times the check, and R - 1 more runs at dt
        print(
            f"hetdat sim: the steps draw different realizations of the random impairments: each is run at {n} seeds "
            f"(run.seed {scn.run.seed}..{scn.run.seed + n - 1}, run.check_seeds or --check-seeds), {n} times the "
            f"check, plus {n - 1} more runs at dt (about {(n - 1) * wall:.1f} s); the outputs stay run.seed's run",
            file=sys.stderr,
        )
    print(
        f"hetdat sim: checking the step: rerunning at dt/2 = {dt / 2:g} s (about {2 * n * wall:.1f} s) {later} at "
        f"dt/4 = {dt / 4:g} s (about {4 * n * wall:.1f} s more); --no-check skips it",
        file=sys.stderr,
    )
    start = time.perf_counter()
    try:
        conv = convergence(scn, first=summ["metrics"], adaptive=not full, reseed=reseed)
    except KeyboardInterrupt:
        summ["convergence"] = {"converged": None, "interrupted": True}
        rewrite_summary(out, summ)
        raise
    verdict = "converged" if conv.get("converged") else "NOT converged"
    print(f"hetdat sim: the step check took {time.perf_counter() - start:.1f} s: {verdict}", file=sys.stderr)
    summ["convergence"] = conv
    rewrite_summary(out, summ)
    return conv


def rewrite_summary(out: Path | None, summ: dict[str, Any]) -> None:
    """Replace ``out/summary.json`` by ``summ`` (the outputs beside it are already written)."""
    if out is not None:
        write_atomic(Path(out) / "summary.json", json.dumps(summ, indent=2) + "\n", share=True)


@dataclass(frozen=True)
class SimRun:
    """What ``hetdat sim`` ran (:func:`simulate_scenario`): its scenario, result and summary, and its exit code.

    Attributes
    ----------
    scenario : Scenario
        The run's scenario (with ``run.dt = "auto"``, the chosen step's; the given one when none passed).
    result : Result or None
        The engine's samples; None when ``run.dt = "auto"`` found no step (there is no result).
    summary : dict or None
        ``summary.json``'s content; None when there is no result.
    out : Path or None
        The folder written; None when nothing was written.
    code : int
        The exit code ``hetdat sim`` gives: 0, 1 (diverged, NOT converged, or no step passed), 130 (interrupted).
    dt_choice : dict or None
        The ``run.dt = "auto"`` search's record (``summary["dt_choice"]``, or ``dt_choice.json`` when none passed).
    """

    scenario: Scenario
    result: Result | None
    summary: dict[str, Any] | None
    out: Path | None
    code: int
    dt_choice: dict[str, Any] | None = None


def simulate_scenario(
    scn: Scenario,
    reload: Callable[[list[str]], Scenario],
    out: str | Path | None,
    *,
    write: bool = True,
    figure: bool = True,
    converge: bool | str = "adaptive",
    skip_why: str | None = None,
    force: bool = False,
    auto_unskipped: bool = False,
) -> SimRun:
    """``hetdat sim`` of a loaded scenario: its checks, the run, the step check; the outputs written if ``write``.

    Parameters
    ----------
    scn : Scenario
    reload : callable
        The same file loaded with these ``--set`` items added (a check over seeds, ``run.dt = "auto"``'s levels).
    out : str or Path, optional
        ``--out`` (None: ``out/<name>``); unused when ``write`` is False.
    write : bool
        Write the outputs (``summary.json``, ``trajectory.npz``, the figure when ``figure``).
    converge, skip_why
        The step check (:func:`check_plan`) and, when none, why.
    force : bool
        ``--force``: skip the budgets that refuse a run this machine likely cannot hold.
    auto_unskipped : bool
        With ``run.dt = "auto"``, say that a skip was asked for and not done (choosing is checking).
    """
    if scn.run.dt_auto:
        from sim.engine.autostep import auto_run

        chosen, res, summ, where, block = auto_run(
            scn, reload, out, write=write, figure=figure, force=force, unskipped=auto_unskipped
        )
        code = 1 if summ is None else (0 if summ["complete"] else 130)
        return SimRun(chosen, res, summ, where, code, block)
    budget.check(scn, mode="sim", figure=figure)
    if write:
        where = out if out is not None else default_out(scn.name)
        diskspace.check(scn, where, "sim", figure, force=force)
    if converge and not force:
        check_finest(scn)
    folder = output_dir(out, scn.name) if write else None
    if sys.stderr.isatty():  # as the progress line: a script reads them in summary.json, a person sees them now
        for w in scn.accuracy:
            print(f"hetdat sim: accuracy: {w}", file=sys.stderr)

    def reseed(seed: int) -> Scenario:
        return reload([f"run.seed={seed}"])

    ran: list[Result] = []
    summ = run_in_process(scn, folder, figure, converge, skip_why, reseed, ran.append)
    if not summ["complete"]:
        code = 130
    elif summ["metrics"]["diverged"] or (summ.get("convergence") or {}).get("converged") is False:
        code = 1  # diverged or not converged: a script must not take it as a result
    else:
        code = 0
    return SimRun(scn, ran[0], summ, folder, code)


def sim_command(args: argparse.Namespace) -> int:
    """``hetdat sim``: simulate in process, write the outputs, print the summary.

    The run's memory and length are checked (:func:`sim.scenario.budget.check`) and its output
    folder created and probed (:func:`sim.results.paths.output_dir`) before anything runs. The
    step is checked by default (:func:`step_check_plan`); a run whose check says it is not
    converged exits 1, as a diverged one. ``run.dt = "auto"`` chooses the step first
    (:func:`sim.engine.autostep.auto_run`). The work is :func:`simulate_scenario`, which
    ``sim.simulate`` calls too.
    """
    overrides = list(args.overrides)
    if getattr(args, "check_seeds", None) is not None:  # the flag is the key, validated where the key is
        overrides.append(f"run.check_seeds={args.check_seeds}")
        args.overrides = overrides
    force = getattr(args, "force", False)
    if not force:  # before the file is parsed in full (budget.prescan)
        budget.prescan_check(args.scenario, overrides, mode="sim")
    scn = load(args.scenario, overrides)
    converge, skip_why = step_check_plan(args, scn)
    unskipped = getattr(args, "no_check", False) or scn.run.converge is False
    ran = simulate_scenario(
        scn,
        lambda extra: load(args.scenario, [*overrides, *extra]),
        args.out,
        figure=not args.no_figure,
        converge=converge,
        skip_why=skip_why,
        force=force,
        auto_unskipped=unskipped,
    )
    if ran.summary is None:  # run.dt = "auto" and no step passed
        from sim.engine.autostep import print_no_step

        if args.json:  # a script reads the record on stdout as it would the summary
            print(json.dumps({"dt_choice": ran.dt_choice}, indent=2))
        print_no_step(ran.dt_choice or {})
        print(f"  wrote {ran.out}/dt_choice.json (no summary.json: there is no result)", file=sys.stderr)
        return ran.code
    show_summary(ran.summary, ran.out or "", figure=not args.no_figure, as_json=args.json)
    return ran.code
