"""The asymmetric-loss section: the drift of the mean when one direction of a link is lossier than its reverse."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.study import figures
from sim.study.dataset import Sweep, stat
from sim.study.findings import link_key, link_points
from sim.study.report.marks import mark_convergence
from sim.study.report.runs import seeds_per_cell
from sim.study.report.text import LINKS_KEY, LOSS_KEY, MEAN, METRIC_NAMES, TRACK, Section, fmt, held_text, one_way_loss


def _link_names(sw: Sweep, lkey: str) -> str:
    if lkey == LINKS_KEY:
        return next(one_way_loss(v)[1] for v in sw.grid[LINKS_KEY] if one_way_loss(v))  # type: ignore[index]
    n = int(lkey.split(".")[2])
    links = sw.scenario_value(LINKS_KEY)
    e = links[n] if isinstance(links, list) and n < len(links) and isinstance(links[n], dict) else {}
    return f"{e.get('from', '?')}->{e.get('to', '?')}"


def asym_section(
    sweeps: Sequence[Sweep], out: Path, name: str
) -> tuple[Section | None, str | None, list[str], list[dict[str, Any]]]:
    """The lossy-link section of the first of ``sweeps`` that overrides a link's loss, drawn as ``out / name``.

    Returns
    -------
    (Section or None, str or None, list of str, list of dict)
        The section (None when no sweep overrides a link's loss), why not, its findings, and each
        one-way point's drift of the mean against the symmetric run (``report.json``'s ``lossy_links``).
    """
    sw = next((s for s in sweeps if link_key(s)), None)
    if sw is None:
        return None, "the lossy-link figure needs a network.links grid key of comm loss overrides", [], []
    lkey = link_key(sw)
    assert lkey is not None
    sym = sw.grid.get(LOSS_KEY, [None])
    held = sw.held([lkey, LOSS_KEY])
    algs = [a for a in sw.algorithms if a == 2] or sw.algorithms
    links = _link_names(sw, lkey)
    fig, axes = figures.new_figure(10, 3.8, ncols=2)
    facts: list[str] = []
    drifts: list[dict[str, Any]] = []
    missing_base = False
    for ax, metric in zip(axes, (MEAN, TRACK), strict=True):
        for alg in algs:
            for n, p_sym in enumerate(sym):
                pts = []
                for x, v, marker in link_points(sw, lkey, p_sym):
                    fixed = {**held, lkey: v} | ({LOSS_KEY: p_sym} if p_sym is not None else {})
                    st = stat(sw.where(alg, fixed), metric)
                    if st.n:
                        pts.append((x, st, marker, v, fixed))
                colour = f"C{n}"
                every = f"every link's loss {p_sym:g}" if p_sym is not None else "the scenario's loss on every link"
                drawn = [p for p in pts if not math.isnan(p[0])]
                x_arr = np.array([p[0] for p in drawn])
                m = np.array([np.nan if p[1].mean is None else p[1].mean for p in drawn])
                h = np.array([0.0 if p[1].half is None else p[1].half for p in drawn])
                ax.plot(x_arr, m, "-", color=colour, label=f"Alg. {alg}, {every}")
                ax.fill_between(x_arr, np.maximum(m - h, 0), m + h, color=colour, alpha=0.2, lw=0)
                for x, st, marker, *_ in drawn:
                    ax.plot([x], [np.nan if st.mean is None else st.mean], "o" if marker == "symmetric" else "s",
                            color=colour, mfc="white" if marker == "symmetric" else colour)  # fmt: skip
                sym_pt = next((p for p in pts if p[2] == "symmetric"), None)
                if sym_pt is not None and sym_pt[1].mean is not None:
                    ax.axhline(sym_pt[1].mean, color=colour, ls=":", lw=1)  # the symmetric baseline
                if metric != MEAN:
                    continue
                if sym_pt is None:
                    missing_base = True
                for x, st, marker, v, _ in pts:
                    if marker != "one-way":
                        continue
                    base_m = sym_pt[1].mean if sym_pt else None
                    drifts.append({
                        "algorithm": alg, "held": held, "every_link_loss": p_sym, "link": links, "key": lkey,
                        "value": v, "one_way_loss": x, "mean_error": st.mean, "mean_error_ci95": st.half,
                        "baseline": base_m, "baseline_ci95": sym_pt[1].half if sym_pt else None,
                        "drift": None if base_m is None or st.mean is None else st.mean - base_m,
                    })  # fmt: skip
                worst = max((p for p in pts if p[2] == "one-way"), key=lambda p: p[0], default=None)
                if worst:
                    base_txt = (f"{fmt(sym_pt[1].mean)} with both directions alike and " if sym_pt
                                else "(no symmetric run in the folders) ")  # fmt: skip
                    lead = f"loss {p_sym:g} on every link" if p_sym is not None else "the scenario's loss on every link"
                    fact = (f"Algorithm {alg}, {lead}: the tail mean error is {base_txt}"
                            f"{fmt(worst[1].mean)} when one direction loses {worst[0]:g} instead.")  # fmt: skip
                    # marked by the check of exactly the runs its two numbers come from
                    own = sw.where(alg, worst[4]) + (sw.where(alg, sym_pt[4]) if sym_pt else [])
                    facts += mark_convergence(own, [fact])
        ax.set_xlabel(figures.wrapped(f"loss probability of the overridden direction ({links})", 4.5, 10))
        ax.set_ylabel(METRIC_NAMES[metric])
        ax.grid(alpha=0.3)
    # one legend for both panels (the same lines), below them: many loss values would hide the data
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(3, max(1, len(labels))), fontsize=7)
    title = f"One direction of {links} lossier than the other ({held_text(held)})"
    fig.suptitle(figures.wrapped(title, 10, 9), fontsize=9)
    figures.save(fig, out, name)
    how = ("add network.links=[] (no override) to the grid" if lkey == LINKS_KEY
           else "add the channel's loss to the grid of " + lkey)  # fmt: skip
    text = (
        f"![drift of the mean under asymmetric loss]({name})\n\n"
        f"Link {links} (one direction only) loses the fraction on the x axis, its reverse and every other link "
        "the loss of the line (hollow circle and dotted line: no override, the symmetric case). With the edge-wise "
        "filter coupling, each end of an edge computes the edge's term from what it last received of the other end; "
        "a lost message leaves the two ends with different values, the terms no longer cancel in the sum, and "
        f"the mean of the filters drifts from the mean of the references. Held: {held_text(held)}; "
        f"{seeds_per_cell(sw)} seeds; grid key `{lkey}`.\n\n"
        + "\n".join(f"- {f}" for f in facts)
        + (f"\n\nThe symmetric baseline is missing for some lines: {how}." if missing_base else "")
    )
    return Section("Drift of the mean under asymmetric loss", text, [name]), None, facts, drifts
