"""The trade-off map section: Algorithm 1 at each sensing quality against Algorithm 2 at each comm quality.

With its table of the largest comm delay at which Algorithm 2 is still lower, per sensing quality.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.study import figures
from sim.study.dataset import Sweep
from sim.study.report.draw import map_figure
from sim.study.report.marks import mark_convergence
from sim.study.report.runs import LAW_KEY, MapData, combos, map_data, map_laws, rows_at
from sim.study.report.text import DELAY_KEYS, Section, combo_label, fmt, fmt_value, held_text


def _crossover(sw: Sweep, md: MapData) -> tuple[str, list[str]]:
    """The crossover table (per sensing quality and loss: largest delay at which Algorithm 2 is still lower)."""
    dkey = next((k for k in md.comm_keys if k in DELAY_KEYS), None)
    if dkey is None:
        return "", []
    others = [k for k in md.comm_keys if k != dkey]
    other_combos = combos(sw, others)
    delays = sw.grid[dkey]
    head = "| sensing | " + " | ".join(combo_label(others, o) or "-" for o in other_combos) + " |"
    lines = [head, "|---" * (1 + len(other_combos)) + "|"]
    sentences = []
    for i, s in enumerate(md.sense):
        cells = []
        for o in other_combos:
            wins = []
            for d in delays:
                j = md.comm.index(tuple(_reorder(md.comm_keys, {dkey: d, **dict(zip(others, o, strict=True))})))
                wins.append(md.winner(i, j) == 2)
            upto = None
            for d, w in zip(delays, wins, strict=True):
                if not w:
                    break
                upto = d
            if upto is None:
                cell = "never lower"
            elif upto == delays[-1]:
                cell = f"lower at every delay (up to {fmt_value(dkey, upto)})"
            else:
                nxt = delays[delays.index(upto) + 1]
                word = "only at" if upto == delays[0] else "up to"
                cell = f"lower {word} {fmt_value(dkey, upto)} (not at {fmt_value(dkey, nxt)})"
            cells.append(cell)
            if i == 0:
                sentences.append(_sentence(md, i, s, o, others, dkey, upto, delays))
        lines.append(f"| {combo_label(md.sense_keys, s)} | " + " | ".join(cells) + " |")
    return "\n".join(lines), sentences


def _reorder(keys: Sequence[str], values: dict[str, Any]) -> list[Any]:
    return [values[k] for k in keys]


def _sentence(
    md: MapData, i: int, s: tuple[Any, ...], o: tuple[Any, ...], others: list[str], dkey: str, upto: Any, delays: list
) -> str:
    e1 = md.e1[i][0].mean
    where = f" at {combo_label(others, o)}" if others else ""
    a1 = (
        f"Algorithm 1's error ({fmt(e1)}, {combo_label(md.sense_keys, s)})"
        if e1 is not None
        else "Algorithm 1 (diverged)"
    )
    if e1 is None:
        return f"Algorithm 1 diverged at {combo_label(md.sense_keys, s)}: no comparison with Algorithm 2 is stated."
    if upto is None:
        return f"Algorithm 2 is above {a1} already at a comm delay of {fmt_value(dkey, delays[0])}{where}."
    j_at = md.comm.index(tuple(_reorder(md.comm_keys, {dkey: upto, **dict(zip(others, o, strict=True))})))
    e2 = md.e2[i][j_at].mean
    if upto == delays[-1]:
        return f"Algorithm 2 stays below {a1} at every comm delay up to {fmt_value(dkey, upto)}{where}."
    nxt = delays[delays.index(upto) + 1]
    j_n = md.comm.index(tuple(_reorder(md.comm_keys, {dkey: nxt, **dict(zip(others, o, strict=True))})))
    return (
        f"Algorithm 2 stays below {a1} up to a comm delay of {fmt_value(dkey, upto)}{where} "
        f"(error {fmt(e2)}); at {fmt_value(dkey, nxt)} its error is {fmt(md.e2[i][j_n].mean)}."
    )


def map_sections(sw: Sweep, out: Path, name: str) -> tuple[list[Section], str | None, list[str]]:
    """One trade-off map per adaptation law (the first drawn as ``out / name``, each other as ``name_<law>``).

    Returns the sections (none, and why not, when the sweep has no map) and each map's headline
    finding, which names its law.
    """
    sections, facts = [], []
    laws = map_laws(sw)
    for n, law in enumerate(laws):
        md = map_data(sw, law)
        if md is None:
            return [], "the trade-off map needs both algorithms, a sensing key and a comm key in one sweep", []
        named = name if n == 0 else str(Path(name).with_stem(f"{Path(name).stem}_{law}"))
        sec, fact = map_section(sw, md, out, named, law if law is not None else _run_law(sw))
        sections.append(sec)
        facts += fact
    return sections, None, facts


def _run_law(sw: Sweep) -> Any:
    """The adaptation law of a sweep that does not sweep it (the scenario's, or gradient by default)."""
    from sim.study.grid import MISSING

    v = sw.scenario_value(LAW_KEY)
    return "gradient" if v is MISSING else v


def map_section(sw: Sweep, md: MapData, out: Path, name: str, law: Any) -> tuple[Section, list[str]]:
    """The trade-off map section of ``md`` (at adaptation law ``law``), drawn as ``out / name``; its headline, marked.

    Its findings are marked by the check of the map's runs (every pair's); the crossover table's
    sentences are each marked by their own row's runs.
    """
    map_figure(sw, md, out, name, law)
    S, C = len(md.sense), len(md.comm)
    # a pair merged folders did not run is no pair: counted apart from those where both diverged
    total = sum(md.e1[i][j].n > 0 and md.e2[i][j].n > 0 for i in range(S) for j in range(C))
    w2 = sum(md.winner(i, j) == 2 for i in range(S) for j in range(C))
    w1 = sum(md.winner(i, j) == 1 for i in range(S) for j in range(C))
    div1 = [s for i, s in enumerate(md.sense) if any(md.e1[i][j].diverged for j in range(C))]
    ratios = [(md.log_ratio(i, j), i, j) for i in range(S) for j in range(C) if np.isfinite(md.log_ratio(i, j))]
    table, sentences = _crossover(sw, md)
    # what broke first, in the finding's own sentence: a diverged algorithm loses its pairs by default
    n1 = sum(md.e1[i][0].mean is None for i in range(S) if md.e1[i][0].n)
    n2 = sum(md.e2[0][j].mean is None for j in range(C) if md.e2[0][j].n)
    broke = "; ".join(
        [f"Algorithm 1 diverged at {n1} of its {S} sensing qualities"] * bool(n1)
        + [f"Algorithm 2 diverged at {n2} of its {C} comm qualities"] * bool(n2)
    )
    both = f" ({total - w1 - w2} where both diverged)" if total - w1 - w2 else ""
    over = (f"Over the {total} (sensing, comm) pairs, Algorithm 2 has the lower tail tracking error in {w2} "
            f"and Algorithm 1 in {w1}{both}")  # fmt: skip
    facts = [f"{broke}, and a diverged run loses its pairs by default, not on its error: {over[0].lower()}{over[1:]}."
             if broke else over + "."]  # fmt: skip
    if div1:
        facts.append(
            f"Algorithm 1 diverges (some seed of some cell) at {len(div1)} of the {S} sensing qualities: "
            + "; ".join(combo_label(md.sense_keys, s) for s in div1)
            + "."
        )
    if w1:
        wins1 = [(i, j) for i in range(S) for j in range(C) if md.winner(i, j) == 1]
        sense_w = sorted({i for i, _ in wins1})
        dkey = next((k for k in md.comm_keys if k in DELAY_KEYS), None)
        where = ""
        if dkey is not None:
            d_at = md.comm_keys.index(dkey)
            first_d = min(md.comm[j][d_at] for _, j in wins1)
            where = f", and only against comm delays of {fmt_value(dkey, first_d)} or more"
        facts.append(
            f"Algorithm 1 wins at {len(sense_w)} of the {S} sensing qualities ("
            + "; ".join(combo_label(md.sense_keys, md.sense[i]) for i in sense_w)
            + f"){where}."
        )
    if ratios:
        best2, bi, bj = max(ratios)
        best1, ci, cj = min(ratios)
        if best2 > 0:
            facts.append(
                "Algorithm 2's largest advantage (both finite): error ratio A1 / A2 "
                f"{figures.fmt_ratio(10**best2)}, at "
                f"{combo_label(md.sense_keys, md.sense[bi])} / {combo_label(md.comm_keys, md.comm[bj])}."
            )
        if best1 < 0:
            facts.append(
                f"Algorithm 1's largest advantage: error ratio A1 / A2 {figures.fmt_ratio(10**best1)}, at "
                f"{combo_label(md.sense_keys, md.sense[ci])} / {combo_label(md.comm_keys, md.comm[cj])}."
            )
    facts = [f"Trade-off map, adaptation law {law}: {facts[0]}", *facts[1:]]
    facts = mark_convergence(rows_at(sw, md.held), facts)
    text = (
        f"![trade-off map, adaptation law {law}]({name})\n\n"
        f"This map shows the **{law}** adaptation law"
        + (" (one map per law swept)" if len(map_laws(sw)) > 1 else "")
        + ". "
        "Each square compares Algorithm 1 at its row's sensing quality with Algorithm 2 at its column's "
        "communication quality: the ratio of their tail tracking errors (mean over seeds; Algorithm 1 over "
        "Algorithm 2, so blue > 1 means Algorithm 2 is lower). The black line is the boundary between the "
        f"regions each algorithm wins. Held: {held_text(md.held)}.\n\n"
        + "\n".join(f"- {f}" for f in facts)
        + (
            "\n\nWhere Algorithm 2 stays below Algorithm 1, by sensing quality and comm loss:\n\n" + table
            if table
            else ""
        )
    )
    return Section(f"The trade-off map ({law} adaptation)", text, [name]), facts[:1]
