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
    ("alg1-paper", "examples/paper.toml", []),
    ("alg1-robust", "examples/paper.toml", ["algorithm.mode=robust"]),
    ("alg2-paper", "examples/paper-filter.toml", ["algorithm.mode=paper"]),
    ("alg2-robust", "examples/paper-filter.toml", []),
)
"""Each in-process run of the demo: its label, its example and its overrides."""

Row = tuple[str, str, dict[str, Any]]

_INTRO = (
    "# hetdat demo: the paper's example\n\n"
    "Six agents (2 single-integrators, 2 double-integrators, 2 Euler-Lagrange point masses) on the\n"
    "ring 1-2-3-4-5-6-1, the paper's references and initial states, T = 100 s, dt = 1e-3, tail t >= 60 s.\n"
    "`paper` is the equations as printed (sgn, node-wise filter coupling); `robust` is the corrected\n"
    'form (boundary layer of automatic width, edge-wise coupling). See README, "What the equations\n'
    'really do".\n\n'
)


def register(sub: Subparsers) -> None:
    """Add ``hetdat demo`` to ``sub`` (the work: :func:`demo_command`)."""
    p = sub.add_parser("demo", help="the paper's example under both algorithms, with a comparison report")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.set_defaults(func=lazy("sim.demo", "demo_command"))


def demo_command(args: argparse.Namespace) -> int:
    """``hetdat demo``: the paper's example under both algorithms, each as written and corrected."""
    # imported here, so that registering the command (at every hetdat call) stays light
    from sim.engine.command import run_in_process
    from sim.results.paths import output_dir, write_error
    from sim.scenario import budget
    from sim.scenario.model import load

    out = output_dir(args.out, "demo")
    scns = [(label, load(example_path(path), sets)) for label, path, sets in DEMO_CASES]
    for _, scn in scns:
        budget.check(scn, mode="sim")
    rows: list[Row] = []
    start = time.perf_counter()
    for label, scn in scns:
        print(f"[{len(rows) + 1}/{len(DEMO_CASES)}] {label}: in process ...", file=sys.stderr, flush=True)
        summ = run_in_process(scn, out / label)
        rows.append((label, "in-process", summ))
    rows += _demo_networked(out)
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


def _demo_networked(out: Path) -> list[Row]:
    """The networked part of the demo, once the Zenoh runtime is installed; empty otherwise."""
    try:
        from sim.net import launch
    except ImportError:
        return []
    run_demo = getattr(launch, "demo_runs", None)
    return list(run_demo(out, example_path)) if run_demo is not None else []


def comparison_table(rows: list[Row]) -> str:
    """A Markdown table comparing runs by their tail metrics."""
    from sim.results.summary import fmt_value

    head = (
        "| run | engine | sign | eps | coupling | diverged | tracking max | tracking RMS | mean err max "
        "| consensus max | settling [s] | wall [s] |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for label, engine, s in rows:
        m, o = s["metrics"], s["options"]
        eps = f"{o['eps']:.3g}" if o["eps"] is not None else "-"
        div = f"yes (t={s['diverged_at']:.3g})" if m["diverged"] else "no"
        lines.append(
            f"| {label} | {engine} | {o['sign']} | {eps} | {o['coupling'] or '-'} | {div} | "
            f"{fmt_value(m['tracking_error_max_tail'])} | {fmt_value(m['tracking_error_rms_tail'])} | "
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
        "A number from a run whose step does not resolve its loops belongs to forward Euler at that step, not to the",
        "algorithm: `hetdat sim <example> --converge` reruns it at dt / 2 and dt / 4 and says whether it holds",
        '(README, "Time model and convergence"; the converged study is docs/study/report.md).',
        "",
    ]
    return "\n".join(lines)


def example_path(rel: str) -> str:
    """Path of a shipped example, from the working directory or the source tree."""
    if Path(rel).exists():
        return rel
    return str(REPO_ROOT / rel)
