"""A run's ``summary.json`` dictionary (schema 1), and how it is printed.

The same summary serves the in-process engine and the networked launcher, so
both write the same keys (the networked summary adds a ``network`` block).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from sim.engine.batch import Result
from sim.results.colours import KINDS
from sim.results.impairments import impairments_block
from sim.results.metrics import run_metrics
from sim.scenario.model import Scenario

SCHEMA = 1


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
        "kinds": {k: sum(a.kind == k for a in scn.agents) for k in KINDS},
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
        print(f"  {name:<34} {fmt_value(val)}", file=f)
    print(f"  tail is t >= {summ['tail_from']:g} s; wall time {summ['wall_time_s']:.2f} s", file=f)


def show_summary(summ: dict[str, Any], out: str | Path, figure: bool, as_json: bool) -> None:
    """Print a written run's summary: its JSON, or the table and the files written to ``out``."""
    if as_json:
        print(json.dumps(summ, indent=2))
    else:
        print_summary(summ)
        figures = ", trajectories.png, trajectories.pdf" if figure else ""
        print(f"  wrote {out}/summary.json, trajectory.npz{figures}")


def fmt_value(val: float | None) -> str:
    """A metric as printed: four significant digits, or ``n/a`` when there is none."""
    return "n/a" if val is None else f"{val:.4g}"
