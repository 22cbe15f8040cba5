"""The comm maps: for every pair of comm keys swept, the winner and the error ratio over the pair's grid."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from typing import Any

from sim.study import figures
from sim.study.crossover import crossover_keys
from sim.study.dataset import Sweep, stat
from sim.study.report.draw import pair_figure
from sim.study.report.marks import short_mark
from sim.study.report.runs import LAW_KEY, MapData, map_laws, rows_at
from sim.study.report.text import TRACK, Section, fmt_value, held_text, short_key


def _slug(key: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", key.removeprefix("network.").lower()).strip("_")


def comm_maps(sw: Sweep, dest: Path) -> tuple[list[Section], list[dict[str, Any]]]:
    """For every pair of comm keys: the winner and the ratio of the tail tracking errors, as a 2-D map."""
    if sw.algorithms != [1, 2]:
        return [], []
    keys = [k for k in crossover_keys(sw) if k.startswith("network.comm.")]
    sections, out = [], []
    laws = map_laws(sw)
    for (xk, yk), (n, law) in itertools.product(itertools.combinations(keys, 2), enumerate(laws)):
        held = {**sw.held([xk, yk]), **({LAW_KEY: law} if law is not None and LAW_KEY in sw.grid else {})}
        xs, ys = sorted(sw.grid[xk]), sorted(sw.grid[yk])
        e1 = [[stat(sw.where(1, {**held, xk: x, yk: y}), TRACK) for x in xs] for y in ys]
        e2 = [[stat(sw.where(2, {**held, xk: x, yk: y}), TRACK) for x in xs] for y in ys]
        md = MapData([yk], [xk], [(y,) for y in ys], [(x,) for x in xs], e1, e2, held)
        name = f"map_{_slug(xk)}_x_{_slug(yk)}{f'_{law}' if n else ''}.png"  # one map per adaptation law
        pair_figure(md, xk, yk, xs, ys, dest, name)
        winners = [[md.winner(i, j) for j in range(len(xs))] for i in range(len(ys))]
        ratio = [[None if not math.isfinite(md.log_ratio(i, j)) else 10 ** md.log_ratio(i, j) for j in range(len(xs))]
                 for i in range(len(ys))]  # fmt: skip
        head = f"| {short_key(yk)} \\ {short_key(xk)} | " + " | ".join(fmt_value(xk, x) for x in xs) + " |"
        table = [head, "|---" * (len(xs) + 1) + "|"]
        for i, y in enumerate(ys):
            cells = []
            for j in range(len(xs)):
                w = winners[i][j]
                r = ratio[i][j]
                cells.append(
                    "not run"
                    if e1[i][j].n == 0 or e2[i][j].n == 0
                    else f"A{w} ({figures.fmt_ratio(r)})"
                    if w is not None and r is not None
                    else f"A{w}"
                    if w
                    else "-"
                )
            table.append(f"| {fmt_value(yk, y)} | " + " | ".join(cells) + " |")
        w2 = sum(w == 2 for row in winners for w in row)
        w1 = sum(w == 1 for row in winners for w in row)
        text = (
            f"![winner and ratio over {short_key(xk)} and {short_key(yk)}]({name})\n\n"
            f"The algorithm with the lower tail tracking error (mean over the seeds) at each pair, and in brackets "
            f"the ratio of Algorithm 1's error to Algorithm 2's (> 1: Algorithm 2 lower). Algorithm 2 is lower at "
            f"{w2} and Algorithm 1 at {w1} of the {len(xs) * len(ys)} pairs. Held: {held_text(held)}. "
            f"Convergence in dt of these runs: {short_mark(rows_at(sw, held))}.\n\n" + "\n".join(table)
        )
        of_law = f" ({law} adaptation)" if len(laws) > 1 else ""
        sections.append(Section(f"Winner over {short_key(xk)} and {short_key(yk)}{of_law}", text, [name]))
        out.append({"x_key": xk, "y_key": yk, "x": xs, "y": ys, "held": held, "winner": winners,
                    "ratio_e1_over_e2": ratio, "figure": name, "adaptation": law})  # fmt: skip
    return sections, out
