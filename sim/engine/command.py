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
from pathlib import Path
from typing import Any

from agents.node.endings import stop_on_signals
from agents.wire.atomic import write_atomic
from sim.engine.batch import simulate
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
    """Which step check ``hetdat sim`` runs, and why none when none.

    ``(True, None)``: down to dt / 4; ``("adaptive", None)``: dt / 4 only where dt and dt / 2
    disagree; ``(False, why)``: skipped, with the reason.

    The command line wins over the file, the file over the environment: ``--no-check``, then
    ``run.converge = false``, then ``--converge`` or ``run.converge = true`` (the full check, as
    before the check was the default), then ``HETDAT_STEP_CHECK=0``.
    """
    if getattr(args, "no_check", False):
        return False, "--no-check was given"
    if scn.run.converge is False:
        return False, "run.converge = false in the scenario"
    if getattr(args, "converge", False) or scn.run.converge:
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
) -> dict[str, Any]:
    """Simulate ``scn`` in process, write its outputs (if ``out``), return the summary.

    With ``converge`` the run is redone at finer steps (:func:`sim.results.convergence.convergence`:
    True is dt / 2 and dt / 4, ``"adaptive"`` dt / 4 only where dt and dt / 2 disagree) and the
    summary gets its ``convergence`` block; without it, ``skip_why`` (when given) is written there
    as ``{"checked": false, "why": skip_why}``. A diverged or interrupted run is not checked (a
    finer step does not check a result that is not there), and says so. ``reseed`` (``scn`` at
    another ``run.seed``) lets a check whose levels draw different realizations judge them over
    ``run.check_seeds`` seeds; the outputs written stay ``scn``'s run.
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


def sim_command(args: argparse.Namespace) -> int:
    """``hetdat sim``: simulate in process, write the outputs, print the summary.

    The run's memory and length are checked (:func:`sim.scenario.budget.check`) and its output
    folder created and probed (:func:`sim.results.paths.output_dir`) before anything runs. The
    step is checked by default (:func:`step_check_plan`); a run whose check says it is not
    converged exits 1, as a diverged one. ``run.dt = "auto"`` chooses the step first
    (:func:`sim.engine.autostep.auto_command`).
    """
    overrides = list(args.overrides)
    if getattr(args, "check_seeds", None) is not None:  # the flag is the key, validated where the key is
        overrides.append(f"run.check_seeds={args.check_seeds}")
        args.overrides = overrides
    if not getattr(args, "force", False):  # before the file is parsed in full (budget.prescan)
        budget.prescan_check(args.scenario, overrides, mode="sim")
    scn = load(args.scenario, overrides)
    if scn.run.dt_auto:
        from sim.engine.autostep import auto_command

        return auto_command(args, scn)
    budget.check(scn, mode="sim", figure=not args.no_figure)
    where = args.out if args.out is not None else default_out(scn.name)
    diskspace.check(scn, where, "sim", not args.no_figure, force=getattr(args, "force", False))
    converge, skip_why = step_check_plan(args, scn)
    if converge and not getattr(args, "force", False):
        check_finest(scn)
    out = output_dir(args.out, scn.name)
    if sys.stderr.isatty():  # as the progress line: a script reads them in summary.json, a person sees them now
        for w in scn.accuracy:
            print(f"hetdat sim: accuracy: {w}", file=sys.stderr)

    def reseed(seed: int) -> Scenario:
        return load(args.scenario, [*overrides, f"run.seed={seed}"])

    summ = run_in_process(scn, out, not args.no_figure, converge, skip_why, reseed)
    show_summary(summ, out, figure=not args.no_figure, as_json=args.json)
    if not summ["complete"]:
        return 130
    if summ["metrics"]["diverged"] or (summ.get("convergence") or {}).get("converged") is False:
        return 1  # diverged or not converged: a script must not take it as a result
    return 0
