"""Run outputs: ``summary.json``, ``trajectory.npz``, ``trajectories.png``; ``hetdat sim`` and ``hetdat demo``.

The same writer serves the in-process engine and the networked launcher, so
both produce the same files with the same keys (the networked summary adds a
``network`` block). Every file is written atomically (temporary file, then
``os.replace``), so an interrupted run never leaves a half-written output.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from agents.atomic import atomic_path
from sim.engine.batch import Result, simulate
from sim.results.impairments import impairments_block, write_links_csv
from sim.results.metrics import run_metrics
from sim.results.paths import output_dir, write_error
from sim.scenario import budget
from sim.scenario.model import Scenario, load

SCHEMA = 1
KIND_COLOURS = {"single": "tab:red", "double": "tab:blue", "euler-lagrange": "tab:green"}


def summary(scn: Scenario, res: Result, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``summary.json`` dictionary of a run (schema 1).

    Parameters
    ----------
    scn : Scenario
    res : Result
        A single-run result.
    extra : dict, optional
        Blocks merged at the top level (the launcher's ``network``, ``realtime``).
    """
    metrics, over = run_metrics(
        res.t, res.x, res.r, res.r_avg, scn.run.tail_from, bool(res.diverged), bool(res.complete)
    )
    out: dict[str, Any] = {
        "schema": SCHEMA,
        "scenario": scn.name,
        "algorithm": scn.algorithm,
        "mode": scn.mode,
        "options": {
            "sign": scn.options.sign,
            "eps": scn.options.eps if scn.options.sign == "sat" else None,
            "eps_auto": scn.options.eps_auto,
            "coupling": scn.options.coupling if scn.algorithm == 2 else None,
        },
        "dt": scn.run.dt,
        "T": scn.run.T,
        "tail_from": scn.run.tail_from,
        "seed": scn.run.seed,
        "n_agents": len(scn.agents),
        "kinds": {k: sum(a.kind == k for a in scn.agents) for k in KIND_COLOURS},
        "metrics": metrics,
        "metrics_over": over,
        "diverged_at": res.diverged_at,
        "complete": res.complete,
        "steps_done": res.steps_done,
        "wall_time_s": res.wall_time_s,
        "warnings": list(scn.warnings),
        "impairments": impairments_block(res.links, res.link_counts, scn.run.dt, res.stale_log),
        # Each agent's control period and offset, and its update rate in model time (a realtime run's
        # achieved rate in wall time is in its realtime block).
        "control": {
            str(a.id): {"period": a.period, "offset": a.offset, "update_rate_hz": 1.0 / (a.period * scn.run.dt)}
            for a in scn.agents
        },
    }
    if extra:
        out.update(extra)
    return out


def write_outputs(out_dir: str | Path, scn: Scenario, res: Result, summ: dict[str, Any], figure: bool = True) -> None:
    """Write ``summary.json``, ``trajectory.npz``, ``links.csv`` and (optionally) ``trajectories.png``.

    Raises
    ------
    sim.results.paths.OutputError
        On any OSError (disk full, permission): one line naming the file and the
        errno; each file is replaced atomically, so those written before it are whole.
    """
    out = Path(out_dir)
    target = out
    try:
        out.mkdir(parents=True, exist_ok=True)
        for target, write in _output_writers(out, scn, res, summ, figure):
            with atomic_path(target) as tmp:
                write(tmp)
    except OSError as exc:
        raise write_error(target, exc) from None


def _output_writers(
    out: Path, scn: Scenario, res: Result, summ: dict[str, Any], figure: bool
) -> Iterator[tuple[Path, Callable[[str], None]]]:
    """Each output file and the function that writes it to a temporary path, summary.json last."""
    arrays: dict[str, Any] = {
        "t": res.t,
        "x": res.x,
        "v": res.v,
        "r": res.r,
        "r_avg": res.r_avg,
        "theta_hat": res.theta_hat,
        "ids": np.array(res.ids),
        "kinds": np.array(res.kinds),
    }
    if res.p is not None:
        arrays["p"], arrays["q"] = res.p, res.q

    def npz(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    yield out / "trajectory.npz", npz
    if figure:
        yield out / "trajectories.png", lambda tmp: plot_trajectories(res, scn, tmp)
    if res.link_counts is not None and res.links:
        counts = res.link_counts
        yield out / "links.csv", lambda tmp: write_links_csv(tmp, res.links, counts, scn.run.dt)
    # Last, so a summary.json that is there always describes the files beside it.
    yield out / "summary.json", lambda tmp: Path(tmp).write_text(json.dumps(summ, indent=2) + "\n")


def plot_trajectories(res: Result, scn: Scenario, path: str | Path) -> None:
    """Each coordinate of every agent over time, coloured by kind, with the average (the paper's Fig. 2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = res.x.shape[-1]
    n_axes = min(p, 2)
    fig, axes = plt.subplots(n_axes, 1, figsize=(9, 3.2 * n_axes), sharex=True, squeeze=False)
    r_lo, r_hi = np.nanmin(res.r_avg), np.nanmax(res.r_avg)
    pad = 0.5 * (r_hi - r_lo) + 1.0
    for c in range(n_axes):
        ax = axes[c, 0]
        seen: set[str] = set()
        for i, kind in enumerate(res.kinds):
            label = kind if kind not in seen else None
            seen.add(kind)
            ax.plot(res.t, res.x[:, i, c], color=KIND_COLOURS[kind], lw=1.0, alpha=0.8, label=label)
        ax.plot(res.t, res.r_avg[:, c], color="black", lw=1.6, ls="--", label="average of references")
        ax.set_ylabel(f"x[{c}]")
        finite = res.x[..., c][np.isfinite(res.x[..., c])]
        if finite.size and (finite.min() < r_lo - 3 * pad or finite.max() > r_hi + 3 * pad):
            ax.set_ylim(r_lo - 3 * pad, r_hi + 3 * pad)  # a diverging agent would flatten the rest
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1, 0].set_xlabel("t [s]")
    opts = scn.options
    eps = f", eps = {opts.eps:.3g}" if opts.sign == "sat" else ""
    coupling = f", coupling {opts.coupling}" if scn.algorithm == 2 else ""
    # The name is a label the user wrote: a "$" in it must not start matplotlib's mathtext.
    name = scn.name.replace("$", r"\$")
    title = f"{name}: Algorithm {scn.algorithm}, mode {scn.mode} (sign {opts.sign}{eps}{coupling})"
    if res.diverged:
        title += f"; DIVERGED at t = {res.diverged_at:.3g} s"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def print_summary(summ: dict[str, Any], file: Any = None) -> None:
    """A readable summary of one run."""
    f = file or sys.stdout
    m = summ["metrics"]
    o = summ["options"]
    eps = f" eps={o['eps']:.3g}{' (auto)' if o.get('eps_auto') else ''}" if o["sign"] == "sat" else ""
    print(
        f"{summ['scenario']}: Algorithm {summ['algorithm']}, mode {summ['mode']} "
        f"(sign={o['sign']}{eps} coupling={o['coupling'] or 'n/a'}), {summ['n_agents']} agents, "
        f"T={summ['T']:g} s, dt={summ['dt']:g}",
        file=f,
    )
    for w in summ.get("warnings", []):
        print(f"  warning: {w}", file=f)
    if m["diverged"]:
        print(f"  DIVERGED at t = {summ['diverged_at']:.4g} s", file=f)
    if not summ.get("complete", True):
        over = summ.get("metrics_over") or {}
        upto = f"; metrics over t <= {over['until_s']:g} s only" if over.get("partial") and over.get("until_s") else ""
        print(f"  INCOMPLETE: stopped after {summ['steps_done']} steps{upto}", file=f)
    rows = [
        ("tracking error, max over tail", m["tracking_error_max_tail"]),
        ("tracking error, RMS over tail", m["tracking_error_rms_tail"]),
        ("mean error, max over tail", m["mean_error_max_tail"]),
        ("consensus error, max over tail", m["consensus_error_max_tail"]),
        ("settling time [s]", m["settling_time"]),
    ]
    for name, val in rows:
        print(f"  {name:<34} {_fmt(val)}", file=f)
    print(f"  tail is t >= {summ['tail_from']:g} s; wall time {summ['wall_time_s']:.2f} s", file=f)


def _fmt(val: float | None) -> str:
    return "n/a" if val is None else f"{val:.4g}"


_atomic = atomic_path  # the launcher's name for it until sim/net imports agents.atomic itself


def progress_printer(label: str) -> Callable[[float], None] | None:
    """A progress callback that redraws one stderr line, or None when stderr is not a terminal."""
    if not sys.stderr.isatty():
        return None

    def show(frac: float) -> None:
        print(f"\r  {label}: {100 * frac:5.1f} %", end="", file=sys.stderr, flush=True)

    return show


def run_in_process(scn: Scenario, out: Path | None, figure: bool = True) -> dict[str, Any]:
    """Simulate ``scn`` in process, write its outputs (if ``out``), return the summary."""
    show = progress_printer(f"simulating {scn.name}")
    stop = threading.Event()
    # Ctrl-C ends the run between two steps; what was run is still written, marked incomplete.
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        res = simulate(scn, show, stop)
    finally:
        signal.signal(signal.SIGINT, previous)
    if show is not None:
        print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
    summ = summary(scn, res, {"engine": "in-process"})
    if out is not None:
        write_outputs(out, scn, res, summ, figure)
    return summ


def sim_command(args: argparse.Namespace) -> int:
    """``hetdat sim``: simulate in process, write the outputs, print the summary.

    The run's memory and length are checked (:func:`sim.scenario.budget.check`) and its output
    folder created and probed (:func:`sim.results.paths.output_dir`) before anything runs.
    """
    scn = load(args.scenario, args.overrides)
    budget.check(scn, mode="sim", figure=not args.no_figure)
    out = output_dir(args.out, scn.name)
    summ = run_in_process(scn, out, figure=not args.no_figure)
    show_summary(summ, out, figure=not args.no_figure, as_json=args.json)
    return 0 if summ["complete"] else 130


def show_summary(summ: dict[str, Any], out: str | Path, figure: bool, as_json: bool) -> None:
    """Print a written run's summary: its JSON, or the table and the files written to ``out``."""
    if as_json:
        print(json.dumps(summ, indent=2))
    else:
        print_summary(summ)
        print(f"  wrote {out}/summary.json, trajectory.npz" + (", trajectories.png" if figure else ""))


DEMO_CASES = (
    ("alg1-paper", "examples/paper.toml", []),
    ("alg1-robust", "examples/paper.toml", ["algorithm.mode=robust"]),
    ("alg2-paper", "examples/paper-filter.toml", ["algorithm.mode=paper"]),
    ("alg2-robust", "examples/paper-filter.toml", []),
)


def demo_command(args: argparse.Namespace) -> int:
    """``hetdat demo``: the paper's example under both algorithms, each as written and corrected."""
    out = output_dir(args.out, "demo")
    scns = [(label, load(_example(path), sets)) for label, path, sets in DEMO_CASES]
    for _, scn in scns:
        budget.check(scn, mode="sim")
    rows = []
    start = time.perf_counter()
    for label, scn in scns:
        print(f"[{len(rows) + 1}/{len(DEMO_CASES)}] {label}: in process ...", file=sys.stderr, flush=True)
        summ = run_in_process(scn, out / label)
        rows.append((label, "in-process", summ))
    extra = _demo_networked(args, out)
    rows += extra
    table = comparison_table(rows)
    report = out / "report.md"
    text = (
        "# hetdat demo: the paper's example\n\n"
        "Six agents (2 single-integrators, 2 double-integrators, 2 Euler-Lagrange point masses) on the\n"
        "ring 1-2-3-4-5-6-1, the paper's references and initial states, T = 100 s, dt = 1e-3, tail t >= 60 s.\n"
        "`paper` is the equations as printed (sgn, node-wise filter coupling); `robust` is the corrected\n"
        'form (boundary layer of automatic width, edge-wise coupling). See README, "What the equations\n'
        'really do".\n\n' + table + "\n\nEach run's folder holds summary.json, trajectory.npz and trajectories.png.\n"
    )
    try:
        with atomic_path(report) as tmp:
            Path(tmp).write_text(text)
    except OSError as exc:
        raise write_error(report, exc) from None
    print(table)
    print(f"\nwrote {report} and one folder per run under {out}/ in {time.perf_counter() - start:.1f} s")
    return 0


def _demo_networked(args: argparse.Namespace, out: Path) -> list[tuple[str, str, dict[str, Any]]]:
    """The networked part of the demo, once the Zenoh runtime is installed; empty otherwise."""
    try:
        from sim.net import launch
    except ImportError:
        return []
    run_demo = getattr(launch, "demo_runs", None)
    return list(run_demo(out, _example)) if run_demo is not None else []


def comparison_table(rows: list[tuple[str, str, dict[str, Any]]]) -> str:
    """A Markdown table comparing runs by their tail metrics."""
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
            f"{_fmt(m['tracking_error_max_tail'])} | {_fmt(m['tracking_error_rms_tail'])} | "
            f"{_fmt(m['mean_error_max_tail'])} | {_fmt(m['consensus_error_max_tail'])} | "
            f"{_fmt(m['settling_time'])} | {s['wall_time_s']:.2f} |"
        )
    return head + "\n".join(lines)


def _example(rel: str) -> str:
    """Path of a shipped example, from the working directory or the source tree."""
    if Path(rel).exists():
        return rel
    return str(Path(__file__).resolve().parents[2] / rel)
