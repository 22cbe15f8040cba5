"""The convergence section: the runs redone at dt / 2 and dt / 4, each listed once, and whether they moved."""

from __future__ import annotations

from sim.study.dataset import Sweep
from sim.study.report.runs import rows_at, unread
from sim.study.report.text import TRACK, Section, fmt, fmt_value, short_key


def convergence_section(sw: Sweep) -> Section | None:
    """The runs checked at dt / 2 and dt / 4: their cell, tail tracking error at dt and largest relative change.

    A run stands for every cell that differs from it only in a channel its algorithm does not
    read; it is listed once, with those values as ``-``.
    """
    n_checked = sum(1 for r in sw.rows if r.get("converged") is not None)
    runs = [r for r in rows_at(sw, {}) if r.get("converged") is not None]  # each checked run once
    if not runs:
        return None
    keys = list(sw.grid)
    cols = [*(short_key(k) for k in keys), "seed", "tail tracking error at dt", "worst change", "converged"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * (len(keys) + 4)]
    for r in sorted(runs, key=lambda r: (r.get("_folder", ""), r["cell"], r["seed"])):
        alg = r.get("algorithm")
        vals = " | ".join("-" if unread(k, alg, r.get(k)) else fmt_value(k, r.get(k)) for k in keys)
        worst = r.get("converge_worst_change")
        lines.append(
            f"| {vals} | {r['seed']} | {fmt(r.get(TRACK))} | {fmt(worst) if worst is not None else 'n/a'} "
            f"| {'yes' if r['converged'] else '**no**'} |"
        )
    bad = sum(1 for r in runs if not r["converged"])
    text = (
        f"{len(runs)} distinct runs (standing for {n_checked} of the data set's {len(sw.rows)} rows) were redone "
        f"at dt / 2, and at dt / 4 where their pair disagreed or their crossover moved, with every duration kept in "
        "seconds (the sweep's step check: the runs of each crossover and a seeded sample of the rest; "
        f"`hetdat sweep --converge` redoes every run at both); {bad} moved by more "
        "than their tolerance or diverged. The worst change is the largest relative change of a tail metric "
        "(tracking max and RMS, mean, consensus) between consecutive steps. Algorithm 1 reads only the sensing "
        "channel and Algorithm 2 only the comm channel: a run is listed once, with the other channel's values as -."
        "\n\n" + "\n".join(lines)
    )
    return Section("Convergence in dt", text, [])
