"""``hetdat demo``: the paper's example under both algorithms, each as printed and corrected, with a report.

Four in-process runs (:data:`DEMO_CASES`), and, when the Zenoh runtime is
installed, the networked rows of :func:`sim.net.launch.demo_runs`; the
comparison goes to ``report.md`` and stdout. The examples are found from the
working directory or, failing that, the source tree (:func:`example_path`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from agents.wire.atomic import atomic_path
from sim.args import Subparsers, lazy

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The source tree's root, which holds ``examples/``."""

DEMO_CASES = (
    ("alg1-paper", "examples/paper.toml", ["run.dt=1e-3"]),
    ("alg1-robust", "examples/paper.toml", ["algorithm.mode=robust", "run.dt=auto"]),
    ("alg2-paper", "examples/paper-filter.toml", ["algorithm.mode=paper", "run.dt=1e-3"]),
    ("alg2-robust", "examples/paper-filter.toml", ["run.dt=auto"]),
)
"""Each in-process run of the demo: its label, its example and its overrides.

The corrected forms choose their step (``run.dt = "auto"``) and are then checked at dt / 2 and
dt / 4, so their numbers are the algorithm's, not forward Euler's; the forms as printed run at
1e-3 s, where they diverge (why a smaller step does not help: docs/decisions.md)."""

Row = tuple[str, str, dict[str, Any]]

_INTRO = (
    "# hetdat demo: the paper's example\n\n"
    "Six agents (2 single-integrators, 2 double-integrators, 2 Euler-Lagrange point masses) on the\n"
    "ring 1-2-3-4-5-6-1, the paper's references and initial states, T = 100 s, tail t >= 60 s.\n"
    "`paper` is the equations as printed (sgn, node-wise filter coupling), run at dt = 1e-3 s; `robust` is\n"
    "the corrected form (boundary layer of automatic width, edge-wise coupling), at the step it chose\n"
    '(`run.dt = "auto"`: the largest 1e-3 / 2^k that agrees with its half) and checked at dt / 2 and\n'
    "dt / 4. The step check column says first whether a number holds. See docs/guide/algorithms.md,\n"
    '"What the equations really do".\n\n'
)


def register(sub: Subparsers) -> None:
    """Add ``hetdat demo`` to ``sub`` (the work: :func:`demo_command`)."""
    p = sub.add_parser("demo", help="the paper's example under both algorithms, with a comparison report")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.set_defaults(func=lazy("sim.demo", "demo_command"))


def demo_command(args: argparse.Namespace) -> int:
    """``hetdat demo``: the paper's example under both algorithms, each as written and corrected."""
    # imported here, so that registering the command (at every hetdat call) stays light
    from sim.results.paths import output_dir, write_error
    from sim.scenario import budget
    from sim.scenario.model import load

    out = output_dir(args.out, "demo")
    cases = [(label, example_path(path), list(sets)) for label, path, sets in DEMO_CASES]
    for _, path, sets in cases:
        budget.check(load(path, sets), mode="sim")
    rows: list[Row] = []
    start = time.perf_counter()
    for label, path, sets in cases:
        print(f"[{len(rows) + 1}/{len(DEMO_CASES)}] {label}: in process ...", file=sys.stderr, flush=True)
        rows.append((label, "in-process", demo_run(path, sets, out / label)))
    rows += [twin_checked(row, rows) for row in _demo_networked(out)]
    table = comparison_table(rows)
    report = out / "report.md"
    text = (
        _INTRO
        + table
        + "\n\nEach run's folder holds summary.json, trajectory.npz and trajectories.png.\n\n"
        + accuracy_section(rows)
    )
    try:
        with atomic_path(report) as tmp:
            Path(tmp).write_text(text)
    except OSError as exc:
        raise write_error(report, exc) from None
    print(table)
    print(f"\nwrote {report} and one folder per run under {out}/ in {time.perf_counter() - start:.1f} s")
    return 0


def demo_run(path: str, sets: list[str], out: Path) -> dict[str, Any]:
    """One in-process row: at the step the file gives, or the one ``run.dt = "auto"`` chooses; checked at dt/2, dt/4."""
    from sim.engine.autostep import choose
    from sim.engine.command import rewrite_summary, run_in_process
    from sim.scenario.model import load

    scn = load(path, sets)
    if not scn.run.dt_auto:
        return run_in_process(scn, out, converge=True)
    choice, found = choose(lambda dt: load(path, [*sets, f"run.dt={dt!r}"]), scn.run.converge_tolerance)
    if found is None:  # the corrected forms of the paper's example choose a step; say so if one day they do not
        raise SystemExit(f"hetdat demo: {path} {' '.join(sets)}: no step agrees with its half: {choice.block()}")
    summ = run_in_process(found[0], out, converge=True)
    summ["dt_choice"] = choice.block()
    rewrite_summary(out, summ)
    return summ


def twin_checked(row: Row, rows: list[Row]) -> Row:
    """A networked row marked by its in-process twin's step check, when the twin ran the same step to the same numbers.

    A lockstep networked run equals the in-process engine at the same step, so the twin's check is
    the networked number's; where they differ, the row says so instead of borrowing the mark.
    """
    label, engine, s = row
    twin = next((t for lb, _, t in rows if lb == label and t["dt"] == s["dt"]), None)
    if twin is None or s["metrics"]["diverged"]:
        return row
    from sim.results.convergence import TAIL_METRICS

    same = all(s["metrics"][k] == twin["metrics"][k] for k in TAIL_METRICS)
    if not same:
        why = "its tail metrics differ from the in-process run at the same step: the twin's check is not its own"
        return label, engine, {**s, "convergence": {"checked": False, "why": why}}
    conv = {**(twin.get("convergence") or {}), "by": f"the in-process run {label} at the same step (equal metrics)"}
    return label, f"{engine} (equals in-process)", {**s, "convergence": conv}


def _demo_networked(out: Path) -> list[Row]:
    """The networked part of the demo, once the Zenoh runtime is installed; empty otherwise."""
    try:
        from sim.net import launch
    except ImportError:
        return []
    run_demo = getattr(launch, "demo_runs", None)
    return list(run_demo(out, example_path)) if run_demo is not None else []


def step_verdict(s: dict[str, Any]) -> str:
    """A row's first word: DIVERGED (when, which agent), NOT converged, converged (how far it moved), or not checked."""
    if s["metrics"]["diverged"]:
        div = s.get("divergence") or {}
        who = f", agent {div['agent']} first" if div.get("agent") is not None else ""
        return f"**DIVERGED** at t = {s['diverged_at']:.3g} s{who}"
    conv = s.get("convergence") or {}
    chosen = " (dt chosen by auto)" if s.get("dt_choice") else ""
    if conv.get("checked") is False or not conv:
        return f"not checked{chosen}: {conv.get('why', 'no step check ran')}"
    moved = conv.get("worst_relative_change")
    moved_s = "n/a" if moved is None else f"{100 * moved:.2g} %"
    head = "converged" if conv.get("converged") else "**NOT converged**"
    steps = ", ".join(["dt", *(f"dt/{round(conv['dt'][0] / d)}" for d in conv["dt"][1:])])
    return f"{head}{chosen}: moved at most {moved_s} over {steps}"


def limit_text(s: dict[str, Any]) -> str:
    """The tail tracking error's Richardson estimate (dt -> 0) where the check found first order, else "-"."""
    trend = ((s.get("convergence") or {}).get("step_trend") or {}).get("tracking_error_max_tail") or {}
    est = trend.get("estimate")
    return "-" if est is None else f"{est:.4g}"


def comparison_table(rows: list[Row]) -> str:
    """A Markdown table comparing runs by their tail metrics, each row's step check first."""
    from sim.results.summary import fmt_value

    head = (
        "| run | engine | step check | dt [s] | sign | eps | coupling | tracking max | dt -> 0 | tracking RMS "
        "| mean err max | consensus max | settling [s] | wall [s] |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for label, engine, s in rows:
        m, o = s["metrics"], s["options"]
        eps = f"{o['eps']:.3g}" if o["eps"] is not None else "-"
        lines.append(
            f"| {label} | {engine} | {step_verdict(s)} | {s['dt']:g} | {o['sign']} | {eps} | {o['coupling'] or '-'} | "
            f"{fmt_value(m['tracking_error_max_tail'])} | {limit_text(s)} | "
            f"{fmt_value(m['tracking_error_rms_tail'])} | "
            f"{fmt_value(m['mean_error_max_tail'])} | {fmt_value(m['consensus_error_max_tail'])} | "
            f"{fmt_value(m['settling_time'])} | {s['wall_time_s']:.2f} |"
        )
    return head + "\n".join(lines)


def accuracy_section(rows: list[Row]) -> str:
    """What each run's step does not resolve (its summary's ``accuracy``): the step's numbers until checked."""
    lines = ["## Accuracy at this step", ""]
    for label, engine, s in rows:
        warned = s.get("accuracy")
        said = "; ".join(warned) or "nothing unresolved at this step" if warned is not None else "not recorded"
        lines.append(f"- {label} ({engine}): {said}")
    lines += [
        "",
        "These are the ratios a step is judged by before the run; the step check column says whether the numbers",
        "held at dt / 2 and dt / 4 (`hetdat sim` checks by default; `dt -> 0` is the Richardson estimate, given",
        "only where the three steps show first order). docs/guide/time-model.md; the study:",
        "docs/study/report.md.",
        "",
    ]
    return "\n".join(lines)


def example_path(rel: str) -> str:
    """Path of a shipped example, from the working directory or the source tree."""
    if Path(rel).exists():
        return rel
    return str(REPO_ROOT / rel)
