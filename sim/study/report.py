"""``hetdat report DIR [DIR ...]``: the report of any sweep, for the team in its folders.

It reads each folder's ``sweep.json`` and ``results.json`` (:mod:`sim.study.store`),
merges the folders of one scenario into one data set (:mod:`sim.study.dataset`; the
report names the folders it merged and those it could not, and why), and writes
``report.md``, ``report.json`` (the same findings for other tools) and figures, each
as PNG and PDF (:mod:`sim.study.figures`), into the first folder, or ``--out``. Every number in the text is
computed here from those results; a part whose grid keys the folders lack is
skipped, and the report says so. What it finds:

- the crossover of the two algorithms' tail tracking errors along every comm and
  sensing key swept, at every held combination, interpolated between grid points and
  bounded by the seeds' 95 % intervals (:mod:`sim.study.crossover`);
- for every pair of comm keys, a 2-D map of the winner and the ratio;
- the trade-off map of sensing quality against comm quality (when both are swept);
- the drift of the mean when one link is lossier than its reverse, against the
  symmetric run (``network.links`` or ``network.links.N.loss.p`` swept);
- lines of the errors against the comm delay and loss, and the cost in messages and bytes.

Each point is the mean over a cell's seeds with a 95 % Student-t interval
(:func:`sim.study.stats.mean_ci`); keys a figure does not plot are held at their first
grid value, which the caption names. A cell any of whose seeds diverged has no
tail error: it is drawn as a gap (lines) or marked (map) and counted in the text.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.study import figures
from sim.study.crossover import Found, crossover_keys, crossovers
from sim.study.dataset import Merge, Stat, Sweep, merge_sweeps, read_sweep, stat
from sim.study.grid import MISSING, canon, toml_value
from sim.study.store import write_shared

TRACK, MEAN = "tracking_error_max_tail", "mean_error_max_tail"  # what the crossovers and maps compare
METRIC_NAMES = {TRACK: "tail tracking error (max)", MEAN: "tail mean error (max)"}
DELAY_KEYS = ("network.comm.delay.value", "network.comm.delay.mean")
LOSS_KEY = "network.comm.loss.p"
NOISE_KEY = "network.sensing.noise.std"
EVERY_KEY = "network.sensing.every"
EVERY_S_KEY = "network.sensing.every_s"
LINKS_KEY = "network.links"
ALG_COLOURS = {1: "tab:orange", 2: "tab:blue"}


# --------------------------------------------------------------------------- text
def fmt(x: float | None, digits: int = 3) -> str:
    """A result as the report writes it: ``digits`` significant digits."""
    if x is None:
        return "n/a"
    if abs(x) >= 10**digits:
        return f"{x:,.0f}"  # 139,400 rather than 1.394e+05
    return f"{x:.{digits}g}"


def is_delay(key: str) -> bool:
    """Whether ``key`` is a duration in seconds (written in ms): a delay's parameter or a sampling interval."""
    if key.startswith("network.") and key.endswith(".every_s"):
        return True
    return key in DELAY_KEYS or (key.startswith("network.") and ".delay." in key and not key.endswith((".kind", ".file",
                                 ".samples", ".shape")))  # fmt: skip


def fmt_x(key: str, x: float | None) -> str:
    """An interpolated value of ``key`` (three significant digits; delays in ms)."""
    if x is None:
        return "n/a"
    return f"{fmt(x * 1e3)} ms" if is_delay(key) else fmt(x)


def fmt_value(key: str, v: Any) -> str:
    """A grid value as the report writes it (delays in ms, link overrides by their loss)."""
    if key.endswith(".every_s") and v == 0 and not isinstance(v, bool):
        return "none"  # a measurement at every step
    if is_delay(key) and isinstance(v, int | float) and not isinstance(v, bool):
        return f"{v * 1e3:g} ms"
    if key == LINKS_KEY:
        return _links_label(v)
    return v if isinstance(v, str) else toml_value(v)


def _short_key(key: str) -> str:
    return {
        "network.comm.delay.value": "comm delay",
        "network.comm.delay.mean": "comm delay (mean)",
        LOSS_KEY: "comm loss p",
        NOISE_KEY: "sensing noise std",
        EVERY_KEY: "sensing every (steps)",
        EVERY_S_KEY: "sensing hold",
        LINKS_KEY: "link overrides",
        "network.sensing.delay.value": "sensing delay",
        "network.sensing.loss.p": "sensing loss p",
        "algorithm.adaptation": "adaptation",
        "run.control_period_s": "control period",
    }.get(key, key)


def _held_text(held: dict[str, Any]) -> str:
    return ", ".join(f"{_short_key(k)} {fmt_value(k, v)}" for k, v in held.items()) or "nothing else varied"


def _one_way_loss(v: Any) -> tuple[float, str] | None:
    """The loss probability of a ``network.links`` value whose entries all give one comm loss, and their links."""
    if not isinstance(v, list) or not v:
        return None
    ps, ends = set(), []
    for e in v:
        if not isinstance(e, dict) or e.get("channel") != "comm" or not isinstance(e.get("loss"), dict):
            return None
        loss = e["loss"]
        if loss.get("kind", "bernoulli") != "bernoulli" or "p" not in loss:
            return None
        ps.add(float(loss["p"]))
        ends.append(f"{e.get('from')}->{e.get('to')}")
    return (ps.pop(), ", ".join(ends)) if len(ps) == 1 else None


def _links_label(v: Any) -> str:
    if v == []:
        return "none"
    one = _one_way_loss(v)
    return f"{one[1]} loss {one[0]:g}" if one else json.dumps(v)


def axis_label(key: str) -> str:
    """A grid key as a figure's axis names it, with its unit: delays in ms, losses as a probability."""
    if is_delay(key):
        return f"{_short_key(key)} [ms]"
    if key.endswith(".loss.p"):
        return _short_key(key).removesuffix(" p") + " probability"
    return _short_key(key)


# --------------------------------------------------------------------------- figures
@dataclass
class Section:
    """One part of the report: its Markdown and the figures it names."""

    title: str
    text: str
    figures: list[str]


def _line_figure(sw: Sweep, xkey: str, out: Path, name: str) -> Section:
    """Tail tracking and tail mean error against ``xkey``, a line per algorithm, the seeds' interval as a band."""
    held = sw.held([xkey])
    xs = sw.grid[xkey]
    scale = 1e3 if is_delay(xkey) else 1.0
    fig, axes = figures.new_figure(10, 3.8, ncols=2)
    notes, gaps = [], 0
    for ax, metric in zip(axes, (TRACK, MEAN), strict=True):
        for alg in sw.algorithms:
            pts = []
            for x in xs:
                st = stat(sw.select(alg, **{k.replace(".", "__"): v for k, v in {**held, xkey: x}.items()}), metric)
                if st.n == 0:
                    continue  # not run (merged folders need not cover every combination)
                pts.append((x * scale, st))
                gaps += st.mean is None and metric == TRACK
            x_arr = np.array([p[0] for p in pts], dtype=float)
            m = np.array([np.nan if p[1].mean is None else p[1].mean for p in pts])
            h = np.array([0.0 if p[1].half is None else p[1].half for p in pts])
            ax.plot(x_arr, m, "o-", color=ALG_COLOURS.get(alg), label=f"Algorithm {alg}")
            ax.fill_between(x_arr, np.maximum(m - h, 1e-12), m + h, color=ALG_COLOURS.get(alg), alpha=0.25, lw=0)
            if metric == TRACK:
                notes.append((alg, pts))
        ax.set_yscale("log")
        if len(xs) <= 10:  # ticks at the grid values: a single value gets no ticks off the grid (no "-0.04 ms")
            ax.set_xticks([x * scale for x in xs], [f"{x * scale:g}" for x in xs])
        ax.set_xlabel(axis_label(xkey))
        ax.set_ylabel(METRIC_NAMES[metric])
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    title = f"{sw.manifest.get('name', sw.path.name)}: against {_short_key(xkey)} ({_held_text(held)})"
    fig.suptitle(figures.wrapped(title, 10, 9), fontsize=9)
    figures.save(fig, out, name)
    lines = []
    for alg, pts in notes:
        vals = ", ".join(f"{fmt_value(xkey, x / scale)}: {fmt(st.mean)}" for x, st in pts)
        lines.append(f"- Algorithm {alg}, tail tracking error: {vals}.")
    if gaps:
        lines.append(f"- {gaps} point(s) are missing: a seed of the cell diverged.")
    text = (
        f"![{METRIC_NAMES[TRACK]} and {METRIC_NAMES[MEAN]} against {_short_key(xkey)}]({name})\n\n"
        f"Mean over {_seeds(sw)} seeds, band: 95 % interval; held: {_held_text(held)}.\n\n" + "\n".join(lines)
    )
    return Section(f"Tail errors against {_short_key(xkey)}", text, [name])


def _seeds(sw: Sweep) -> str:
    """Seeds per cell: the folder's repeat, or the range of seeds over the cells of merged folders."""
    per_cell: dict[tuple[Any, ...], int] = {}
    for r in sw.rows:
        key = tuple(canon(r.get(k)) for k in sw.keys)
        per_cell[key] = per_cell.get(key, 0) + 1
    counts = sorted(set(per_cell.values()))
    if not counts:
        return str(sw.manifest.get("repeat", sw.manifest["identity"]["repeat"]))
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"


def _combos(sw: Sweep, keys: Sequence[str]) -> list[tuple[Any, ...]]:
    return list(itertools.product(*(sw.grid[k] for k in keys)))


def _label(keys: Sequence[str], combo: Sequence[Any]) -> str:
    return ", ".join(f"{_short_key(k).split()[-1] if k != EVERY_KEY else 'every'} {fmt_value(k, v)}"
                     for k, v in zip(keys, combo, strict=True))  # fmt: skip


@dataclass
class MapData:
    """The trade-off map: per (sensing, comm) pair, each algorithm's tail tracking error."""

    sense_keys: list[str]
    comm_keys: list[str]
    sense: list[tuple[Any, ...]]
    comm: list[tuple[Any, ...]]
    e1: list[list[Stat]]
    e2: list[list[Stat]]
    held: dict[str, Any]

    def winner(self, i: int, j: int) -> int | None:
        """1 or 2: the algorithm with the lower error (a diverged one loses); None if neither has one."""
        a, b = self.e1[i][j], self.e2[i][j]
        if a.n == 0 or b.n == 0 or (a.mean is None and b.mean is None):
            return None
        if a.mean is None:
            return 2
        if b.mean is None:
            return 1
        return 2 if b.mean < a.mean else 1

    def log_ratio(self, i: int, j: int) -> float:
        """log10(e1 / e2): > 0 where Algorithm 2 is lower; +-inf where one diverged; NaN where both did."""
        a, b = self.e1[i][j].mean, self.e2[i][j].mean
        if (a is None and b is None) or self.e1[i][j].n == 0 or self.e2[i][j].n == 0:
            return math.nan
        if a is None:
            return math.inf
        if b is None:
            return -math.inf
        return math.log10(a / b)


def map_data(sw: Sweep) -> MapData | None:
    """The map's data, or None if the sweep lacks both algorithms, a sensing key or a comm key."""
    sense_keys = [k for k in (NOISE_KEY, EVERY_KEY, EVERY_S_KEY) if k in sw.grid]
    comm_keys = [k for k in (sw.key(*DELAY_KEYS), LOSS_KEY) if k is not None and k in sw.grid]
    if sw.algorithms != [1, 2] or not sense_keys or not comm_keys:
        return None
    held = sw.held(sense_keys + comm_keys)
    sense, comm = _combos(sw, sense_keys), _combos(sw, comm_keys)

    def grid_of(alg: int) -> list[list[Stat]]:
        out = []
        for s in sense:
            row = []
            for c in comm:
                fixed = {**held, **dict(zip(sense_keys, s, strict=True)), **dict(zip(comm_keys, c, strict=True))}
                row.append(stat(sw.select(alg, **{k.replace(".", "__"): v for k, v in fixed.items()}), TRACK))
            out.append(row)
        return out

    return MapData(sense_keys, comm_keys, sense, comm, grid_of(1), grid_of(2), held)


def _map_figure(sw: Sweep, md: MapData, out: Path, name: str) -> None:
    from matplotlib.colors import TwoSlopeNorm

    S, C = len(md.sense), len(md.comm)
    z = np.array([[md.log_ratio(i, j) for j in range(C)] for i in range(S)])
    finite = np.abs(z[np.isfinite(z)])
    lim = max(float(finite.max()) if finite.size else 1.0, 0.1)
    shown = np.where(np.isinf(z), np.sign(z) * lim, z)
    fig, (ax,) = figures.new_figure(2.5 + figures.CELL_W * C, 2.0 + figures.CELL_H * S)
    im = ax.imshow(shown, cmap="RdBu", norm=TwoSlopeNorm(0.0, -lim, lim), aspect="auto")
    for i in range(S):
        for j in range(C):
            a, b = md.e1[i][j].mean, md.e2[i][j].mean
            if md.e1[i][j].n == 0 or md.e2[i][j].n == 0:
                txt = "not\nrun"
            elif np.isnan(z[i, j]):
                txt = "both\ndiv."
            elif a is None:
                txt = "A1\ndiv."
            elif b is None:
                txt = "A2\ndiv."
            else:
                txt = figures.fmt_ratio(a / b)
            ax.text(j, i, txt, ha="center", va="center", fontsize=6.5, color=figures.ink(shown[i, j], lim))
    # The boundary: every cell edge between two cells whose winners differ.
    for i in range(S):
        for j in range(C):
            w = md.winner(i, j)
            if j + 1 < C and md.winner(i, j + 1) != w:
                ax.plot([j + 0.5, j + 0.5], [i - 0.5, i + 0.5], color="black", lw=2.2)
            if i + 1 < S and md.winner(i + 1, j) != w:
                ax.plot([j - 0.5, j + 0.5], [i + 0.5, i + 0.5], color="black", lw=2.2)
    figures.cell_ticks(ax, [_label(md.comm_keys, c) for c in md.comm], [_label(md.sense_keys, s) for s in md.sense])
    ax.set_xlabel("communication quality (Algorithm 2 reads it)", fontsize=8)
    ax.set_ylabel("sensing quality (Algorithm 1 reads it)", fontsize=8)
    cb = figures.colour_bar(fig, im, ax)
    cb.set_label("log10(A1 / A2 error)\nblue: A2 lower", fontsize=7)
    title = "Which algorithm tracks better: ratio of tail tracking errors, A1 / A2 (x > 1: Algorithm 2 lower)"
    ax.set_title(figures.wrapped(title, fig.get_size_inches()[0] - 1.5, 9), fontsize=9)
    figures.save(fig, out, name, cells=[(ax, C, S)])


def _crossover(sw: Sweep, md: MapData) -> tuple[str, list[str]]:
    """The crossover table (per sensing quality and loss: largest delay at which Algorithm 2 is still lower)."""
    dkey = next((k for k in md.comm_keys if k in DELAY_KEYS), None)
    if dkey is None:
        return "", []
    others = [k for k in md.comm_keys if k != dkey]
    other_combos = _combos(sw, others)
    delays = sw.grid[dkey]
    head = "| sensing | " + " | ".join(_label(others, o) or "-" for o in other_combos) + " |"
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
        lines.append(f"| {_label(md.sense_keys, s)} | " + " | ".join(cells) + " |")
    return "\n".join(lines), sentences


def _reorder(keys: Sequence[str], values: dict[str, Any]) -> list[Any]:
    return [values[k] for k in keys]


def _sentence(
    md: MapData, i: int, s: tuple[Any, ...], o: tuple[Any, ...], others: list[str], dkey: str, upto: Any, delays: list
) -> str:
    e1 = md.e1[i][0].mean
    where = f" at {_label(others, o)}" if others else ""
    a1 = f"Algorithm 1's error ({fmt(e1)}, {_label(md.sense_keys, s)})" if e1 is not None else "Algorithm 1 (diverged)"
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


def _map_section(sw: Sweep, out: Path, name: str) -> tuple[Section | None, str | None, list[str]]:
    md = map_data(sw)
    if md is None:
        return None, "the trade-off map needs both algorithms, a sensing key and a comm key in one sweep", []
    _map_figure(sw, md, out, name)
    S, C = len(md.sense), len(md.comm)
    # a pair merged folders did not run is no pair: counted apart from those where both diverged
    total = sum(md.e1[i][j].n > 0 and md.e2[i][j].n > 0 for i in range(S) for j in range(C))
    w2 = sum(md.winner(i, j) == 2 for i in range(S) for j in range(C))
    w1 = sum(md.winner(i, j) == 1 for i in range(S) for j in range(C))
    div1 = [s for i, s in enumerate(md.sense) if any(md.e1[i][j].diverged for j in range(C))]
    ratios = [(md.log_ratio(i, j), i, j) for i in range(S) for j in range(C) if np.isfinite(md.log_ratio(i, j))]
    table, sentences = _crossover(sw, md)
    facts = [
        f"Over the {total} (sensing, comm) pairs, Algorithm 2 has the lower tail tracking error in {w2} "
        f"and Algorithm 1 in {w1}" + (f" ({total - w1 - w2} where both diverged)" if total - w1 - w2 else "") + "."
    ]
    if div1:
        facts.append(
            f"Algorithm 1 diverges (some seed of some cell) at {len(div1)} of the {S} sensing qualities: "
            + "; ".join(_label(md.sense_keys, s) for s in div1)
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
            + "; ".join(_label(md.sense_keys, md.sense[i]) for i in sense_w)
            + f"){where}."
        )
    if ratios:
        best2, bi, bj = max(ratios)
        best1, ci, cj = min(ratios)
        if best2 > 0:
            facts.append(
                "Algorithm 2's largest advantage (both finite): error ratio A1 / A2 "
                f"{figures.fmt_ratio(10**best2)}, at "
                f"{_label(md.sense_keys, md.sense[bi])} / {_label(md.comm_keys, md.comm[bj])}."
            )
        if best1 < 0:
            facts.append(
                f"Algorithm 1's largest advantage: error ratio A1 / A2 {figures.fmt_ratio(10**best1)}, at "
                f"{_label(md.sense_keys, md.sense[ci])} / {_label(md.comm_keys, md.comm[cj])}."
            )
    facts = mark_convergence(rows_at(sw, md.held), facts)
    text = (
        f"![trade-off map]({name})\n\n"
        "Each square compares Algorithm 1 at its row's sensing quality with Algorithm 2 at its column's "
        "communication quality: the ratio of their tail tracking errors (mean over seeds; Algorithm 1 over "
        "Algorithm 2, so blue > 1 means Algorithm 2 is lower). The black line is the boundary between the "
        f"regions each algorithm wins. Held: {_held_text(md.held)}.\n\n"
        + "\n".join(f"- {f}" for f in facts)
        + (
            "\n\nWhere Algorithm 2 stays below Algorithm 1, by sensing quality and comm loss:\n\n" + table
            if table
            else ""
        )
    )
    return Section("The trade-off map", text, [name]), None, sentences


def _link_key(sw: Sweep) -> str | None:
    """The key that makes a link lossy: ``network.links`` of one-way comm losses, or ``network.links.N.loss.p``."""
    if LINKS_KEY in sw.grid and any(_one_way_loss(v) for v in sw.grid[LINKS_KEY]):
        return LINKS_KEY
    return next((k for k in sw.keys if re.fullmatch(r"network\.links\.\d+\.loss\.p", k)), None)


def _link_points(sw: Sweep, lkey: str, p_sym: Any) -> list[tuple[float, Any, str]]:
    """(loss of the overridden direction, grid value, "symmetric" or "one-way") for each value of ``lkey``."""
    pts = []
    base = sw.scenario_value(LOSS_KEY)
    p_every = p_sym if p_sym is not None else (0.0 if base is MISSING and sw.manifest.get("scenario_raw") else base)
    for v in sw.grid[lkey]:
        if lkey == LINKS_KEY:
            one = _one_way_loss(v)
            if v == []:
                pts.append((float(p_every) if isinstance(p_every, int | float) else math.nan, v, "symmetric"))
            elif one is not None:
                pts.append((one[0], v, "one-way"))
        else:
            same = isinstance(p_every, int | float) and _same(v, p_every)
            pts.append((float(v), v, "symmetric" if same else "one-way"))
    return sorted(pts, key=lambda p: (math.isnan(p[0]), p[0]))


def _link_names(sw: Sweep, lkey: str) -> str:
    if lkey == LINKS_KEY:
        return next(_one_way_loss(v)[1] for v in sw.grid[LINKS_KEY] if _one_way_loss(v))  # type: ignore[index]
    n = int(lkey.split(".")[2])
    links = sw.scenario_value(LINKS_KEY)
    e = links[n] if isinstance(links, list) and n < len(links) and isinstance(links[n], dict) else {}
    return f"{e.get('from', '?')}->{e.get('to', '?')}"


def _asym_section(
    sweeps: Sequence[Sweep], out: Path, name: str
) -> tuple[Section | None, str | None, list[str], list[dict[str, Any]]]:
    sw = next((s for s in sweeps if _link_key(s)), None)
    if sw is None:
        return None, "the lossy-link figure needs a network.links grid key of comm loss overrides", [], []
    lkey = _link_key(sw)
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
                for x, v, marker in _link_points(sw, lkey, p_sym):
                    fixed = {**held, lkey: v} | ({LOSS_KEY: p_sym} if p_sym is not None else {})
                    st = stat(sw.where(alg, fixed), metric)
                    if st.n:
                        pts.append((x, st, marker, v))
                colour = f"C{n}"
                every = f"every link's loss {p_sym:g}" if p_sym is not None else "the scenario's loss on every link"
                drawn = [p for p in pts if not math.isnan(p[0])]
                x_arr = np.array([p[0] for p in drawn])
                m = np.array([np.nan if p[1].mean is None else p[1].mean for p in drawn])
                h = np.array([0.0 if p[1].half is None else p[1].half for p in drawn])
                ax.plot(x_arr, m, "-", color=colour, label=f"Alg. {alg}, {every}")
                ax.fill_between(x_arr, np.maximum(m - h, 0), m + h, color=colour, alpha=0.2, lw=0)
                for x, st, marker, _ in drawn:
                    ax.plot([x], [np.nan if st.mean is None else st.mean], "o" if marker == "symmetric" else "s",
                            color=colour, mfc="white" if marker == "symmetric" else colour)  # fmt: skip
                sym_pt = next((p for p in pts if p[2] == "symmetric"), None)
                if sym_pt is not None and sym_pt[1].mean is not None:
                    ax.axhline(sym_pt[1].mean, color=colour, ls=":", lw=1)  # the symmetric baseline
                if metric != MEAN:
                    continue
                if sym_pt is None:
                    missing_base = True
                for x, st, marker, v in pts:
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
                    facts.append(
                        f"Algorithm {alg}, {lead}: the tail mean error is {base_txt}"
                        f"{fmt(worst[1].mean)} when one direction loses {worst[0]:g} instead."
                    )
        ax.set_xlabel(figures.wrapped(f"loss probability of the overridden direction ({links})", 4.5, 10))
        ax.set_ylabel(METRIC_NAMES[metric])
        ax.grid(alpha=0.3)
    # one legend for both panels (the same lines), below them: many loss values would hide the data
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(3, max(1, len(labels))), fontsize=7)
    title = f"One direction of {links} lossier than the other ({_held_text(held)})"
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
        f"the mean of the filters drifts from the mean of the references. Held: {_held_text(held)}; "
        f"{_seeds(sw)} seeds; grid key `{lkey}`.\n\n"
        + "\n".join(f"- {f}" for f in facts)
        + (f"\n\nThe symmetric baseline is missing for some lines: {how}." if missing_base else "")
    )
    return Section("Drift of the mean under asymmetric loss", text, [name]), None, facts, drifts


def _cost_section(sw: Sweep, out: Path, name: str) -> tuple[Section, list[str]]:
    cols = ("sensing_msgs_per_agent_s", "comm_msgs_per_agent_s", "sensing_bytes_per_agent_s", "comm_bytes_per_agent_s")
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in sw.rows:
        if any(r.get(c) is None for c in cols):
            continue
        groups.setdefault((r["algorithm"], *(round(r[c], 6) for c in cols)), []).append(r)
    entries = []
    for key, rs in sorted(groups.items()):
        alg = key[0]
        alg_rows = [r for r in sw.rows if r["algorithm"] == alg]
        label_keys = [
            k
            for k in sw.keys
            if k != "algorithm.id"
            and len({json.dumps(r[k]) for r in rs}) == 1
            and len({json.dumps(r[k]) for r in alg_rows}) > 1
        ]
        label = f"Algorithm {alg}" + "".join(f", {_short_key(k)} {fmt_value(k, rs[0][k])}" for k in label_keys)
        entries.append((label, alg, rs[0]))
    fig, axes = figures.new_figure(10, 1.4 + 0.25 * len(entries), ncols=2, sharey=True)
    y = np.arange(len(entries))
    for ax, kind in zip(axes, ("msgs", "bytes"), strict=True):
        unit = 1.0 if kind == "msgs" else 1e3  # kB: byte counts in the 1e5 crowd the axis
        vals = [(e[2][f"sensing_{kind}_per_agent_s"] + e[2][f"comm_{kind}_per_agent_s"]) / unit for e in entries]
        ax.barh(y, vals, color=[ALG_COLOURS.get(e[1], "grey") for e in entries])
        ax.set_yticks(y, [e[0] for e in entries], fontsize=7)
        ax.set_xlabel("messages per agent per second" if kind == "msgs" else "kB per agent per second (payload)")
        ax.grid(alpha=0.3, axis="x")
    axes[1].tick_params(labelleft=False)  # the same rows as the left panel, named there
    fig.suptitle("Cost: what each agent takes in (sensing) or sends (comm)", fontsize=9)
    figures.save(fig, out, name)
    table = [
        "| run | sensing measurements /agent/s | comm messages /agent/s | comm bytes /agent/s |",
        "|---|---|---|---|",
    ]
    facts = []
    for label, _alg, r in entries:
        table.append(
            f"| {label} | {fmt(r['sensing_msgs_per_agent_s'], 4)} | {fmt(r['comm_msgs_per_agent_s'], 4)} | "
            f"{fmt(r['comm_bytes_per_agent_s'], 4)} |"
        )
        facts.append(
            f"{label}: {fmt(r['sensing_msgs_per_agent_s'], 4)} measurements and "
            f"{fmt(r['comm_msgs_per_agent_s'], 4)} messages ({fmt(r['comm_bytes_per_agent_s'], 4)} bytes) "
            "per agent per second"
        )
    text = (
        f"![cost]({name})\n\n"
        "Counted from the runs' offered messages: Algorithm 1 senses each neighbour once every `every` steps "
        "(nothing goes on a wire, so 0 bytes); Algorithm 2 sends one filter message to each neighbour at every "
        "control update, lost or not, of the mean msgpack payload of such a message (transport framing not "
        "counted).\n\n" + "\n".join(table)
    )
    return Section("Cost", text, [name]), facts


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


def _sweeps_table(sweeps: Sequence[Sweep]) -> str:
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
            f"| `{sw.path}` | `{sw.manifest.get('scenario')}` | {len(sw.rows)} ({n_cells} x {_seeds(sw)}) | {grid} "
            f"| {rt} | {time_model_text(sw.rows)} |"
        )
    return "\n".join(lines)


def _unread(key: str, algorithm: Any, value: Any = None) -> bool:
    """Whether ``algorithm`` ignores grid key ``key``: Algorithm 1 reads only the sensing channel, 2 only comm.

    A ``network.links`` value is ignored when every override in it (none, for ``[]``) is on the
    other channel.
    """
    other = {1: "comm", 2: "sensing"}.get(algorithm)
    if other is None:
        return False
    if key == LINKS_KEY:
        return isinstance(value, list) and all(isinstance(e, dict) and e.get("channel") == other for e in value)
    return key.startswith(f"network.{other}.")


def _convergence_section(sw: Sweep) -> Section | None:
    """The runs checked at dt / 2 and dt / 4: their cell, tail tracking error at dt and largest relative change.

    A run stands for every cell that differs from it only in a channel its algorithm does not
    read; it is listed once, with those values as ``-``.
    """
    n_checked = sum(1 for r in sw.rows if r.get("converged") is not None)
    runs = [r for r in rows_at(sw, {}) if r.get("converged") is not None]  # each checked run once
    if not runs:
        return None
    keys = list(sw.grid)
    cols = [*(_short_key(k) for k in keys), "seed", "tail tracking error at dt", "worst change", "converged"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * (len(keys) + 4)]
    for r in sorted(runs, key=lambda r: (r.get("_folder", ""), r["cell"], r["seed"])):
        alg = r.get("algorithm")
        vals = " | ".join("-" if _unread(k, alg, r.get(k)) else fmt_value(k, r.get(k)) for k in keys)
        worst = r.get("converge_worst_change")
        lines.append(
            f"| {vals} | {r['seed']} | {fmt(r.get(TRACK))} | {fmt(worst) if worst is not None else 'n/a'} "
            f"| {'yes' if r['converged'] else '**no**'} |"
        )
    bad = sum(1 for r in runs if not r["converged"])
    text = (
        f"{len(runs)} distinct runs (standing for {n_checked} of the data set's {len(sw.rows)} rows) were redone "
        f"at dt / 2 and dt / 4 with every duration kept in seconds (`hetdat sweep --converge`); {bad} moved by more "
        "than their tolerance or diverged. The worst change is the largest relative change of a tail metric "
        "(tracking max and RMS, mean, consensus) between consecutive steps. Algorithm 1 reads only the sensing "
        "channel and Algorithm 2 only the comm channel: a run is listed once, with the other channel's values as -."
        "\n\n" + "\n".join(lines)
    )
    return Section("Convergence in dt", text, [])


def _team_text(sw: Sweep) -> str:
    team = sw.team
    kinds = team["kinds"]
    counts = ", ".join(f"{kinds.count(k)} {k}" for k in dict.fromkeys(kinds))
    return f"{team['n_agents']} agents ({counts}), {len(team['edges'])} edges"


def _merge_text(mg: Merge) -> list[str]:
    lines = []
    if len(mg.merged) > 1:
        lines.append(
            "Merged into one data set (same scenario, `--set` items and mode; they differ only in grid values and "
            "seeds): "
            + ", ".join(f"`{m}`" for m in mg.merged)
            + (f"; {mg.duplicates} runs present in more than one were counted once" if mg.duplicates else "")
            + "."
        )
    for lo in mg.left_out:
        lines.append(f"Not merged, and not used below: `{lo['folder']}`: {lo['why']}.")
    return lines


def _tally(rows: Sequence[dict[str, Any]]) -> tuple[int, int, int]:
    """Of ``rows``: how many, how many were checked at dt / 2 and dt / 4, and how many of those did not converge."""
    checked = [r["converged"] for r in rows if r.get("converged") is not None]
    return len(rows), len(checked), sum(1 for v in checked if not v)


def short_mark(rows: Sequence[dict[str, Any]]) -> str:
    """The convergence of ``rows`` in a table cell: yes, where checked (k of n), **no** (b of k), not checked."""
    n, checked, bad = _tally(rows)
    if not checked:
        return "not checked"
    if bad:
        return f"**no** ({bad} of {checked} checked)"
    return "yes" if checked == n else f"where checked ({checked} of {n})"


def mark_convergence(rows: Sequence[dict[str, Any]], findings: list[str]) -> list[str]:
    """Each finding marked converged in dt or not, from the runs' ``converged`` column (``hetdat sweep --converge``).

    ``rows`` are the runs a finding is drawn from (:func:`rows_at`); it is marked converged
    only when every checked one is, and says how many were checked when only a sample was (a
    folder of the same sweep run with ``--converge`` on part of the grid), so no crossover or
    winner is stated from unconverged or unchecked runs without saying so.
    """
    n, checked, bad = _tally(rows)
    if not checked:
        note = ("[convergence in dt not checked: this belongs to forward Euler at the sweep's step until "
                "`hetdat sweep --converge` says otherwise]")  # fmt: skip
        return [f"{f} {note}" for f in findings]
    missing = n - checked
    if bad == 0 and missing == 0:
        return [f"{f} [converged in dt: every run within its tolerance at dt, dt/2, dt/4]" for f in findings]
    if bad == 0:
        note = (f"[converged in dt where checked: all {checked} checked runs (a sample of the {n}) within "
                "their tolerance at dt, dt/2, dt/4; the others not checked]")  # fmt: skip
        return [f"{f} {note}" for f in findings]
    note = (f"[NOT converged in dt: {bad} of {checked} checked runs move by more than their tolerance between "
            f"dt, dt/2 and dt/4{f'; {missing} runs not checked' if missing else ''}]")  # fmt: skip
    return [f"{f} {note}" for f in findings]


def write_report(dirs: Sequence[str | Path], out: str | Path | None = None) -> Path:
    """Write ``report.md``, ``report.json`` and the figures for the sweep folders ``dirs``; return the report's path.

    The folders that share the first one's scenario are merged (:func:`sim.study.dataset.merge_sweeps`);
    every finding is computed from that data set.
    """
    sweeps = [read_sweep(d) for d in dirs]
    dest = Path(out) if out is not None else sweeps[0].path
    dest.mkdir(parents=True, exist_ok=True)
    mg = merge_sweeps(sweeps)
    main = mg.data
    sections: list[Section] = []
    skipped: list[str] = []
    headline: list[str] = []
    dkey = main.key(*DELAY_KEYS)
    for key, fig in ((dkey, "error_vs_delay.png"), (LOSS_KEY if LOSS_KEY in main.grid else None, "error_vs_loss.png")):
        if key is None:
            skipped.append(f"{fig}: no comm delay or loss grid key")
            continue
        sections.append(_line_figure(main, key, dest, fig))
    found = crossovers(main)
    sec, why, facts = _crossover_section(main, found)
    if sec is None:
        skipped.append(f"crossovers: {why}")
    else:
        sections.append(sec)
        headline += facts
    maps, map_json = _comm_maps(main, dest)
    sections += maps
    if not maps:
        skipped.append("comm maps: they need two comm keys with two or more values each, and both algorithms")
    sec, why, sentences = _map_section(main, dest, "tradeoff_map.png")
    if sec is None:
        skipped.append(f"tradeoff_map.png: {why}")
    else:
        sections.append(sec)
        headline += [ln[2:] for ln in sec.text.splitlines() if ln.startswith("- Over the")]
    sec, why, facts, drifts = _asym_section([main], dest, "asymmetric_loss.png")
    if sec is None:
        skipped.append(f"asymmetric_loss.png: {why}")
    else:
        sections.append(sec)
        # its first fact: Algorithm 2 at the first value of every comm key but the link overrides
        held = {k: main.first(k) for k in main.grid if k.startswith("network.comm.") or k.startswith("algorithm.")}
        held.pop("algorithm.id", None)
        lossy = [r for r in rows_at(main, held) if r.get("algorithm") == 2]
        headline += mark_convergence(lossy, facts[:1])
    # each finding is marked converged or not by its own runs; the cost (counted, not integrated) is not
    conv = _convergence_section(main)
    if conv is not None:
        sections.append(conv)
    sec, cost_facts = _cost_section(main, dest, "cost.png")
    sections.append(sec)
    headline += [f + "." for f in cost_facts]
    parts = [
        f"# Sensing versus communication: {main.manifest.get('name', main.path.name)}",
        "",
        "Written by `hetdat report " + " ".join(str(s.path) for s in sweeps) + f" --out {dest}`. Every number in "
        "this report is computed from the folders' `results.json`; nothing is typed in. The numbers are also in "
        "`report.json`.",
        "",
        "## The sweeps",
        "",
        _sweeps_table(sweeps),
        "",
        f"The team: {_team_text(main)}.",
        *(["", *_merge_text(mg)] if _merge_text(mg) else []),
        "",
        "## Findings",
        "",
        *(f"- {h}" for h in headline),
    ]
    for s in sections:
        parts += ["", f"## {s.title}", "", s.text]
    if skipped:
        parts += ["", "## Not drawn", "", *(f"- {s}" for s in skipped)]
    path = dest / "report.md"
    write_shared(path, "\n".join(parts) + "\n")
    summary = {
        "schema": 1,
        "name": main.manifest.get("name"),
        "team": main.team,
        "folders": [str(s.path) for s in sweeps],
        "merged": mg.merged,
        "not_merged": mg.left_out,
        "duplicate_runs": mg.duplicates,
        "grid": main.grid,
        "metric": TRACK,
        "crossovers": [f.as_json() for f in found],
        "comm_maps": map_json,
        "lossy_links": drifts,
        "findings": headline,
        "not_drawn": skipped,
    }
    write_shared(dest / "report.json", json.dumps(summary, indent=1, default=str) + "\n")
    return path


# --------------------------------------------------------------------------- crossovers
def _held_short(sw: Sweep, held: dict[str, Any]) -> str:
    """The held values worth naming: keys with more than one value in the grid."""
    shown = {k: v for k, v in held.items() if len(sw.grid.get(k, [])) > 1}
    return _held_text(shown) if shown else "-"


def crossing_text(f: Found) -> str:
    """``crosses at 4.3 ms, between 4.1 and 4.6 ms`` or ``does not cross in the range swept (0 to 5 ms)``."""
    r, k = f.result, f.key
    if not r.crosses:
        return f"does not cross in the range swept ({fmt_x(k, f.range[0])} to {fmt_x(k, f.range[1])})"
    if r.value is None:
        return f"crosses between {fmt_x(k, r.low)} and {fmt_x(k, r.high)} ({r.note})"
    text = f"crosses at {fmt_x(k, r.value)}"
    if r.low is not None and r.high is not None and fmt_x(k, r.low) == fmt_x(k, r.high):
        text += " (the seeds agree: no spread to bound it)"
    elif r.low is not None and r.high is not None:
        lo = ("at or below " if r.low_open else "") + fmt_x(k, r.low)
        hi = ("at or above " if r.high_open else "") + fmt_x(k, r.high)
        text += f", between {lo} and {hi}"
    elif r.note:
        text += f" ({r.note})"
    if r.crossings > 1:
        text += f"; the order changes {r.crossings} times in the range, this is the first"
    return text


def _lower_text(f: Found) -> str:
    r = f.result
    if r.lower_first is None:
        return "-"
    if not r.crosses:
        return f"Algorithm {r.lower_first} is lower throughout"
    return f"Algorithm {r.lower_first} is lower below it"


def _crossover_section(sw: Sweep, found: list[Found]) -> tuple[Section | None, str | None, list[str]]:
    if sw.algorithms != [1, 2]:
        return None, "a crossover needs both algorithms in the folders (--grid algorithm.id=1,2)", []
    keys = crossover_keys(sw)
    if not keys:
        return None, "a crossover needs a comm or sensing grid key with two or more numbers", []
    blocks, facts = [], []
    for key in keys:
        fs = [f for f in found if f.key == key]
        if not fs:
            blocks.append(f"### Along {_short_key(key)}\n\nNo held combination has both algorithms at two values.")
            continue
        first = {k: sw.first(k) for k in fs[0].held}
        base = next((f for f in fs if all(_same(f.held[k], v) for k, v in first.items())), fs[0])
        n_cross = sum(f.result.crosses for f in fs)
        where = _held_short(sw, base.held)
        fact = (
            f"Along {_short_key(key)}" + (f" ({where})" if where != "-" else "") + ": Algorithm 2's tail tracking "
            f"error {crossing_text(base)}; {_lower_text(base)}."
        )
        every = f"It crosses in {n_cross} of the {len(fs)} held combinations the folders hold."
        # each part marked by the runs it is drawn from: the base combination's, and every combination's
        (fact,) = mark_convergence(rows_at(sw, base.held), [fact])
        (every,) = mark_convergence(rows_at(sw, *(f.held for f in fs)), [every])
        facts.append(f"{fact} {every}")
        rows = ["| held | crossover | lower | converged in dt |", "|---|---|---|---|"]
        rows += [
            f"| {_held_short(sw, f.held)} | {crossing_text(f)} | {_lower_text(f)} | {short_mark(rows_at(sw, f.held))} |"
            for f in fs
        ]
        blocks.append(f"### Along {_short_key(key)}\n\n" + "\n".join(rows))
    text = (
        "Where Algorithm 2's tail tracking error (mean over the seeds) crosses Algorithm 1's, along each comm and "
        "sensing key swept, at every combination of the other keys that the folders hold with both algorithms: "
        "interpolated linearly between grid points, and bounded by where the seeds' 95 % intervals of the two "
        "errors overlap around it. A diverged cell counts as an infinite error.\n\n" + "\n\n".join(blocks)
    )
    return Section("Crossovers", text, []), None, facts


def _same(a: Any, b: Any) -> bool:
    return canon(a) == canon(b)


def rows_at(sw: Sweep, *helds: dict[str, Any]) -> list[dict[str, Any]]:
    """The runs at the values of any of ``helds``, each algorithm matched only on the keys it reads, each run once.

    An Algorithm 1 run stands for a row at every comm value (and an Algorithm 2 run for every
    sensing value): such rows are one run, counted once, and checked if any of its rows is.
    """
    out: list[dict[str, Any]] = []
    seen: dict[tuple[Any, ...], int] = {}
    for r in sw.rows:
        alg = r.get("algorithm")
        if not any(all(_unread(k, alg, r.get(k)) or _same(r.get(k), v) for k, v in h.items()) for h in helds or ({},)):
            continue
        run = (alg, r.get("seed"), tuple(canon(r.get(k)) for k in sw.grid if not _unread(k, alg, r.get(k))))
        if run not in seen:
            seen[run] = len(out)
            out.append(r)
        elif out[seen[run]].get("converged") is None and r.get("converged") is not None:
            out[seen[run]] = r  # the same run, checked in another row
    return out


# --------------------------------------------------------------------------- comm maps
def _slug(key: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", key.removeprefix("network.").lower()).strip("_")


def _comm_maps(sw: Sweep, dest: Path) -> tuple[list[Section], list[dict[str, Any]]]:
    """For every pair of comm keys: the winner and the ratio of the tail tracking errors, as a 2-D map."""
    if sw.algorithms != [1, 2]:
        return [], []
    keys = [k for k in crossover_keys(sw) if k.startswith("network.comm.")]
    sections, out = [], []
    for xk, yk in itertools.combinations(keys, 2):
        held = sw.held([xk, yk])
        xs, ys = sorted(sw.grid[xk]), sorted(sw.grid[yk])
        e1 = [[stat(sw.where(1, {**held, xk: x, yk: y}), TRACK) for x in xs] for y in ys]
        e2 = [[stat(sw.where(2, {**held, xk: x, yk: y}), TRACK) for x in xs] for y in ys]
        md = MapData([yk], [xk], [(y,) for y in ys], [(x,) for x in xs], e1, e2, held)
        name = f"map_{_slug(xk)}_x_{_slug(yk)}.png"
        _pair_figure(md, xk, yk, xs, ys, dest, name)
        winners = [[md.winner(i, j) for j in range(len(xs))] for i in range(len(ys))]
        ratio = [[None if not math.isfinite(md.log_ratio(i, j)) else 10 ** md.log_ratio(i, j) for j in range(len(xs))]
                 for i in range(len(ys))]  # fmt: skip
        head = f"| {_short_key(yk)} \\ {_short_key(xk)} | " + " | ".join(fmt_value(xk, x) for x in xs) + " |"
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
            f"![winner and ratio over {_short_key(xk)} and {_short_key(yk)}]({name})\n\n"
            f"The algorithm with the lower tail tracking error (mean over the seeds) at each pair, and in brackets "
            f"the ratio of Algorithm 1's error to Algorithm 2's (> 1: Algorithm 2 lower). Algorithm 2 is lower at "
            f"{w2} and Algorithm 1 at {w1} of the {len(xs) * len(ys)} pairs. Held: {_held_text(held)}. "
            f"Convergence in dt of these runs: {short_mark(rows_at(sw, held))}.\n\n" + "\n".join(table)
        )
        sections.append(Section(f"Winner over {_short_key(xk)} and {_short_key(yk)}", text, [name]))
        out.append({"x_key": xk, "y_key": yk, "x": xs, "y": ys, "held": held, "winner": winners,
                    "ratio_e1_over_e2": ratio, "figure": name})  # fmt: skip
    return sections, out


def _pair_figure(md: MapData, xk: str, yk: str, xs: list[Any], ys: list[Any], dest: Path, name: str) -> None:
    from matplotlib.colors import ListedColormap, TwoSlopeNorm

    X, Y = len(xs), len(ys)
    win = np.array([[np.nan if md.winner(i, j) is None else md.winner(i, j) for j in range(X)] for i in range(Y)])
    z = np.array([[md.log_ratio(i, j) for j in range(X)] for i in range(Y)])
    finite = np.abs(z[np.isfinite(z)])
    lim = max(float(finite.max()) if finite.size else 1.0, 0.1)
    shown = np.where(np.isinf(z), np.sign(z) * lim, z)
    fig, axes = figures.new_figure(2 * (2.0 + figures.CELL_W * X), 2.2 + figures.CELL_H * Y, ncols=2)
    axes[0].imshow(win, cmap=ListedColormap([ALG_COLOURS[1], ALG_COLOURS[2]]), vmin=1, vmax=2, aspect="auto",
                   origin="lower")  # fmt: skip
    im = axes[1].imshow(shown, cmap="RdBu", norm=TwoSlopeNorm(0.0, -lim, lim), aspect="auto", origin="lower")
    for i in range(Y):
        for j in range(X):
            w = md.winner(i, j)
            axes[0].text(j, i, "-" if w is None else f"A{w}", ha="center", va="center", fontsize=8)
            a, b = md.e1[i][j].mean, md.e2[i][j].mean
            txt = "-" if a is None or b is None or not np.isfinite(z[i, j]) else figures.fmt_ratio(a / b)
            axes[1].text(j, i, txt, ha="center", va="center", fontsize=6.5, color=figures.ink(shown[i, j], lim))
    titles = ("lower tail tracking error", "error of Alg. 1 / error of Alg. 2")
    for ax, title in zip(axes, titles, strict=True):
        # ticks name the values without the unit: the axis label carries it
        figures.cell_ticks(ax, [_tick_value(xk, x) for x in xs], [_tick_value(yk, y) for y in ys])
        ax.set_xlabel(axis_label(xk), fontsize=8)
        ax.set_ylabel(axis_label(yk), fontsize=8)
        ax.set_title(title, fontsize=9)
    cb = figures.colour_bar(fig, im, axes[1])
    cb.set_label("log10(A1 / A2 error)\nblue: A2 lower", fontsize=7)
    fig.suptitle(figures.wrapped(f"held: {_held_text(md.held)}", fig.get_size_inches()[0], 8), fontsize=8)
    figures.save(fig, dest, name, cells=[(ax, X, Y) for ax in axes])


def _tick_value(key: str, v: Any) -> str:
    """A grid value as a tick names it: in the axis label's unit (ms for delays), without the unit."""
    if is_delay(key) and isinstance(v, int | float) and not isinstance(v, bool):
        return f"{v * 1e3:g}"
    return fmt_value(key, v)


def figures_named(report: str) -> list[str]:
    """The image files a report's Markdown names."""
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)


def report_command(args: argparse.Namespace) -> int:
    """``hetdat report DIR [DIR ...] [--out OUT]``."""
    path = write_report(args.dirs, args.out)
    names = figures_named(path.read_text())
    print(f"hetdat report: wrote {path} and {len(names)} figures: {', '.join(names)}")
    return 0


__all__: list[str] = ["crossing_text", "figures_named", "map_data", "read_sweep", "report_command", "write_report"]
