"""``hetdat sim``: simulate a scenario in process, write its outputs, print its summary."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from agents.node.endings import stop_on_signals
from agents.wire.atomic import write_atomic
from sim.engine.batch import simulate
from sim.results.convergence import check_finest, convergence
from sim.results.outputs import write_outputs
from sim.results.paths import output_dir
from sim.results.summary import show_summary, summary
from sim.scenario import budget
from sim.scenario.model import Scenario, load


def progress_printer(label: str) -> Callable[[float], None] | None:
    """A progress callback that redraws one stderr line, or None when stderr is not a terminal."""
    if not sys.stderr.isatty():
        return None

    def show(frac: float) -> None:
        print(f"\r  {label}: {100 * frac:5.1f} %", end="", file=sys.stderr, flush=True)

    return show


def run_in_process(scn: Scenario, out: Path | None, figure: bool = True, converge: bool = False) -> dict[str, Any]:
    """Simulate ``scn`` in process, write its outputs (if ``out``), return the summary.

    With ``converge`` (or ``run.converge``) the run is redone at dt / 2 and dt / 4
    (:func:`sim.results.convergence.convergence`) and the summary gets its ``convergence`` block.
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
    # The run's own outputs first, so a Ctrl-C during the reruns still leaves what ran.
    if out is not None:
        write_outputs(out, scn, res, summ, figure)
    if (converge or scn.run.converge) and res.complete:
        if show is not None:
            print(f"  convergence: rerunning {scn.name} at dt/2 and dt/4", file=sys.stderr)
        try:
            summ["convergence"] = convergence(scn, first=summ["metrics"])
        except KeyboardInterrupt:
            summ["convergence"] = {"converged": None, "interrupted": True}
            _rewrite_summary(out, summ)
            raise
        _rewrite_summary(out, summ)
    return summ


def _rewrite_summary(out: Path | None, summ: dict[str, Any]) -> None:
    """Replace ``out/summary.json`` by ``summ`` (the outputs beside it are already written)."""
    if out is not None:
        write_atomic(Path(out) / "summary.json", json.dumps(summ, indent=2) + "\n", share=True)


def sim_command(args: argparse.Namespace) -> int:
    """``hetdat sim``: simulate in process, write the outputs, print the summary.

    The run's memory and length are checked (:func:`sim.scenario.budget.check`) and its output
    folder created and probed (:func:`sim.results.paths.output_dir`) before anything runs.
    """
    if not getattr(args, "force", False):  # before the file is parsed in full (budget.prescan)
        budget.prescan_check(args.scenario, args.overrides, mode="sim")
    scn = load(args.scenario, args.overrides)
    budget.check(scn, mode="sim", figure=not args.no_figure)
    converge = bool(getattr(args, "converge", False)) or scn.run.converge
    if converge and not getattr(args, "force", False):
        check_finest(scn)
    out = output_dir(args.out, scn.name)
    if sys.stderr.isatty():  # as the progress line: a script reads them in summary.json, a person sees them now
        for w in scn.accuracy:
            print(f"hetdat sim: accuracy: {w}", file=sys.stderr)
    summ = run_in_process(scn, out, figure=not args.no_figure, converge=converge)
    show_summary(summ, out, figure=not args.no_figure, as_json=args.json)
    return 130 if not summ["complete"] else 1 if summ["metrics"]["diverged"] else 0
