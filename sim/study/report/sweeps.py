"""The report's opening: the table of the sweep folders, the team, and which folders were merged."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sim.study.check import read_check
from sim.study.dataset import Merge, Sweep
from sim.study.report.runs import seeds_per_cell
from sim.study.report.text import fmt, fmt_value


def time_model_text(rows: Sequence[dict[str, Any]]) -> str:
    """The time model of ``rows`` as the report names it: continuous-time, or digital at its slowest control rate."""
    cont = any(r.get("time_model") == "continuous-time" for r in rows)
    digital = [r["control_period_s"] for r in rows if r.get("time_model") == "digital" and r.get("control_period_s")]
    out = ["continuous-time"] if cont else []
    if digital:
        lo, hi = min(digital), max(digital)  # each row's longest period
        ms = " to ".join(dict.fromkeys(fmt(p * 1e3) for p in (lo, hi)))
        hz = " to ".join(dict.fromkeys(fmt(1 / p) for p in (hi, lo)))
        out.append(f"digital: longest control period {ms} ms ({hz} Hz), zero-order hold")
    return "; ".join(out) or "-"


def sweeps_table(sweeps: Sequence[Sweep]) -> str:
    """The Markdown table of the sweep folders: scenario, runs, grid, run times and time model of each."""
    lines = [
        "| folder | scenario | runs (cells x seeds) | grid | T, dt, tail | time model |",
        "|---|---|---|---|---|---|",
    ]
    for sw in sweeps:
        grid = "; ".join(f"`{k}` = " + ", ".join(fmt_value(k, v) for v in vs) for k, vs in sw.grid.items())
        run = sw.manifest.get("run", {})
        rt = f"T = {run.get('T')} s, dt = {run.get('dt')} s, tail t >= {run.get('tail_from')} s" if run else "-"
        n_cells = len({r["cell"] for r in sw.rows})
        lines.append(
            f"| `{sw.path}` | `{sw.manifest.get('scenario')}` | {len(sw.rows)} ({n_cells} x {seeds_per_cell(sw)}) "
            f"| {grid} "
            f"| {rt} | {time_model_text(sw.rows)} |"
        )
    return "\n".join(lines)


def check_text(sweeps: Sequence[Sweep]) -> list[str]:
    """A line per folder: how its step was chosen (``dt_choice``), how it was checked, and the noisy rule if used."""
    lines = []
    for sw in sweeps:
        chk = read_check(sw.path) or {}
        choice = sw.manifest.get("dt_choice") or chk.get("dt_choice")
        parts = []
        if choice:
            verdicts = {True: "its crossovers converged", False: "NOT converged at the finest step"}
            ok = verdicts.get(choice.get("converged"), "not decided")
            why = choice.get("why", "")
            parts.append(f'dt = {choice.get("chosen")} s chosen by `run.dt = "auto"` ({ok}; {why})')
        how = chk.get("how")
        if how == "skipped":
            parts.append(f"step check **skipped** ({chk.get('why')})")
        elif how:
            s = chk.get("sample") or {}
            what = ("every run at dt/2 and dt/4" if how == "every run" else
                    f"each crossover's runs, the stated findings' runs and a sample of {s.get('drawn')} of "
                    f"{s.get('of')} other distinct runs at dt/2, at dt/4 where they disagree")  # fmt: skip
            parts.append(f"step check: {what}")
        else:
            parts.append("no step check (a folder from before it)")
        noisy = chk.get("noisy") or {}
        if noisy.get("runs_judged_on_seeds"):
            parts.append(f"{noisy['runs_judged_on_seeds']} noisy runs judged on their seeds: {noisy.get('rule')}")
        lines.append(f"`{sw.path}`: " + "; ".join(parts) + ".")
    return lines


def team_text(sw: Sweep) -> str:
    """The team in a phrase: ``6 agents (2 single, 2 double, 2 euler-lagrange), 6 edges``."""
    team = sw.team
    kinds = team["kinds"]
    counts = ", ".join(f"{kinds.count(k)} {k}" for k in dict.fromkeys(kinds))
    return f"{team['n_agents']} agents ({counts}), {len(team['edges'])} edges"


def merge_text(mg: Merge) -> list[str]:
    """Sentences naming the folders merged into the data set, and each folder left out with the reason."""
    lines = []
    if len(mg.merged) > 1:
        lines.append(
            "Merged into one data set (same scenario, `--set` items and mode; they differ only in grid values and "
            "seeds): "
            + ", ".join(f"`{m}`" for m in mg.merged)
            + (f"; {mg.duplicates} runs present in more than one were counted once" if mg.duplicates else "")
            + "."
        )
    if len(mg.stream_versions) > 1:
        versions = ", ".join(str(v) for v in mg.stream_versions)
        lines.append(
            f"These runs drew their impairments from different random streams (versions {versions}): each run is "
            "still a draw of its scenario's laws, but a run and its namesake (cell and seed) from another version "
            "are different realizations, and the duplicates were counted once."
        )
    for lo in mg.left_out:
        lines.append(f"Not merged, and not used below: `{lo['folder']}`: {lo['why']}.")
    return lines
