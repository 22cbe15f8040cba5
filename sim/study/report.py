"""``hetdat report DIR [DIR ...]``: the sensing-versus-communication report of one or more sweep folders.

It reads each folder's ``sweep.json`` and ``results.json`` (:mod:`sim.study.store`) and
writes ``report.md`` and PNG figures (matplotlib) into the first folder, or
``--out``. Every number in the text is computed here from those results; a
figure whose grid keys no folder has is skipped, and the report says so. The
grid keys it looks for:

- comm quality: ``network.comm.delay.value`` (or ``.mean``) and ``network.comm.loss.p``;
- sensing quality: ``network.sensing.noise.std`` and ``network.sensing.every``;
- ``network.links`` whose values are lists of comm overrides with a loss (one
  direction of an edge lossier than the other);
- the algorithm from the ``algorithm`` column.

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

from sim.study.grid import SweepError, toml_value
from sim.study.stats import mean_ci
from sim.study.store import MANIFEST, read_results

TRACK, MEAN = "tracking_error_max_tail", "mean_error_max_tail"
METRIC_NAMES = {TRACK: "tail tracking error (max)", MEAN: "tail mean error (max)"}
DELAY_KEYS = ("network.comm.delay.value", "network.comm.delay.mean")
LOSS_KEY = "network.comm.loss.p"
NOISE_KEY = "network.sensing.noise.std"
EVERY_KEY = "network.sensing.every"
LINKS_KEY = "network.links"
ALG_COLOURS = {1: "tab:orange", 2: "tab:blue"}


# --------------------------------------------------------------------------- data
@dataclass
class Sweep:
    """One sweep folder: its manifest, grid and rows."""

    path: Path
    manifest: dict[str, Any]
    grid: dict[str, list[Any]]
    rows: list[dict[str, Any]]

    @property
    def keys(self) -> list[str]:
        """Grid keys in order."""
        return list(self.grid)

    def key(self, *candidates: str) -> str | None:
        """The first of ``candidates`` that is a grid key of this sweep."""
        return next((k for k in candidates if k in self.grid), None)

    @property
    def algorithms(self) -> list[int]:
        """Algorithms present in the rows."""
        return sorted({int(r["algorithm"]) for r in self.rows})

    def first(self, key: str) -> Any:
        """The first grid value of ``key``: where a figure holds a key it does not plot."""
        return self.grid[key][0]

    def select(self, alg: int | None = None, **fixed: Any) -> list[dict[str, Any]]:
        """Rows of algorithm ``alg`` (all if None) whose grid values equal ``fixed`` (dotted keys as ``__``)."""
        want = {k.replace("__", "."): v for k, v in fixed.items()}
        return [
            r
            for r in self.rows
            if (alg is None or r["algorithm"] == alg) and all(_same(r.get(k), v) for k, v in want.items())
        ]

    def held(self, free: Sequence[str]) -> dict[str, Any]:
        """Every grid key but ``free`` and ``algorithm.id``, at its first value."""
        return {k: self.first(k) for k in self.keys if k not in free and k != "algorithm.id"}


def _same(a: Any, b: Any) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def read_sweep(path: str | Path) -> Sweep:
    """Read a sweep folder; SweepError (one line) if it is not one."""
    p = Path(path)
    try:
        manifest = json.loads((p / MANIFEST).read_text())
        rows = read_results(p)
    except FileNotFoundError as exc:
        raise SweepError(f"{p}: not a sweep folder (no {Path(exc.filename).name}); run hetdat sweep first") from None
    except (ValueError, KeyError) as exc:
        raise SweepError(f"{p}: unreadable sweep results ({exc})") from None
    grid = manifest["identity"]["grid"]
    return Sweep(p, manifest, grid, rows)


@dataclass(frozen=True)
class Stat:
    """A cell's metric over its seeds."""

    mean: float | None
    half: float | None
    n: int
    diverged: int


def stat(rows: Sequence[dict[str, Any]], metric: str) -> Stat:
    """Mean and 95 % half-width of ``metric`` over ``rows`` (a cell's seeds)."""
    m, h = mean_ci([r[metric] for r in rows]) if rows else (None, None)
    return Stat(m, h, len(rows), sum(bool(r["diverged"]) for r in rows))


def fmt(x: float | None, digits: int = 3) -> str:
    """A result as the report writes it: ``digits`` significant digits."""
    if x is None:
        return "n/a"
    if abs(x) >= 10**digits:
        return f"{x:,.0f}"  # 139,400 rather than 1.394e+05
    return f"{x:.{digits}g}"


def fmt_value(key: str, v: Any) -> str:
    """A grid value as the report writes it (delays in ms, link overrides by their loss)."""
    if key in DELAY_KEYS:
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
        LINKS_KEY: "link overrides",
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


# --------------------------------------------------------------------------- figures
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@dataclass
class Section:
    """One part of the report: its Markdown and the figures it names."""

    title: str
    text: str
    figures: list[str]


def _line_figure(sw: Sweep, xkey: str, out: Path, name: str) -> Section:
    """Tail tracking and tail mean error against ``xkey``, a line per algorithm, the seeds' interval as a band."""
    plt = _plt()
    held = sw.held([xkey])
    xs = sw.grid[xkey]
    scale = 1e3 if xkey in DELAY_KEYS else 1.0
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    notes, gaps = [], 0
    for ax, metric in zip(axes, (TRACK, MEAN), strict=True):
        for alg in sw.algorithms:
            pts = []
            for x in xs:
                st = stat(sw.select(alg, **{k.replace(".", "__"): v for k, v in {**held, xkey: x}.items()}), metric)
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
        ax.set_xlabel(_short_key(xkey) + (" [ms]" if scale != 1.0 else ""))
        ax.set_ylabel(METRIC_NAMES[metric])
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(
        f"{sw.manifest.get('name', sw.path.name)}: against {_short_key(xkey)} ({_held_text(held)})", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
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


def _seeds(sw: Sweep) -> int:
    return int(sw.manifest.get("repeat", sw.manifest["identity"]["repeat"]))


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
        if a.mean is None and b.mean is None:
            return None
        if a.mean is None:
            return 2
        if b.mean is None:
            return 1
        return 2 if b.mean < a.mean else 1

    def log_ratio(self, i: int, j: int) -> float:
        """log10(e1 / e2): > 0 where Algorithm 2 is lower; +-inf where one diverged; NaN where both did."""
        a, b = self.e1[i][j].mean, self.e2[i][j].mean
        if a is None and b is None:
            return math.nan
        if a is None:
            return math.inf
        if b is None:
            return -math.inf
        return math.log10(a / b)


def map_data(sw: Sweep) -> MapData | None:
    """The map's data, or None if the sweep lacks both algorithms, a sensing key or a comm key."""
    sense_keys = [k for k in (NOISE_KEY, EVERY_KEY) if k in sw.grid]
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
    plt = _plt()
    from matplotlib.colors import TwoSlopeNorm

    S, C = len(md.sense), len(md.comm)
    z = np.array([[md.log_ratio(i, j) for j in range(C)] for i in range(S)])
    finite = np.abs(z[np.isfinite(z)])
    lim = max(float(finite.max()) if finite.size else 1.0, 0.1)
    shown = np.where(np.isinf(z), np.sign(z) * lim, z)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * C, 1.6 + 0.55 * S))
    im = ax.imshow(shown, cmap="RdBu", norm=TwoSlopeNorm(0.0, -lim, lim), aspect="auto")
    for i in range(S):
        for j in range(C):
            a, b = md.e1[i][j].mean, md.e2[i][j].mean
            if np.isnan(z[i, j]):
                txt = "both\ndiv."
            elif a is None:
                txt = "A1\ndiv."
            elif b is None:
                txt = "A2\ndiv."
            else:
                txt = f"{a / b:.2g}x" if a >= b else f"1/{b / a:.2g}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=6.5)
    # The boundary: every cell edge between two cells whose winners differ.
    for i in range(S):
        for j in range(C):
            w = md.winner(i, j)
            if j + 1 < C and md.winner(i, j + 1) != w:
                ax.plot([j + 0.5, j + 0.5], [i - 0.5, i + 0.5], color="black", lw=2.2)
            if i + 1 < S and md.winner(i + 1, j) != w:
                ax.plot([j - 0.5, j + 0.5], [i + 0.5, i + 0.5], color="black", lw=2.2)
    ax.set_xticks(range(C), [_label(md.comm_keys, c) for c in md.comm], rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(S), [_label(md.sense_keys, s) for s in md.sense], fontsize=7)
    ax.set_xlabel("communication quality (Algorithm 2 reads it)")
    ax.set_ylabel("sensing quality (Algorithm 1 reads it)")
    cb = fig.colorbar(im, ax=ax, fraction=0.04)
    cb.set_label("log10(error of Alg. 1 / error of Alg. 2)\nblue: Algorithm 2 lower", fontsize=7)
    ax.set_title("Which algorithm tracks better: ratio of tail tracking errors (A1 / A2)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)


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
    total = S * C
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
                f"Algorithm 2's largest advantage (both finite): {fmt(10**best2, 2)} times lower, at "
                f"{_label(md.sense_keys, md.sense[bi])} / {_label(md.comm_keys, md.comm[bj])}."
            )
        if best1 < 0:
            facts.append(
                f"Algorithm 1's largest advantage: {fmt(10 ** (-best1), 2)} times lower, at "
                f"{_label(md.sense_keys, md.sense[ci])} / {_label(md.comm_keys, md.comm[cj])}."
            )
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


def _asym_section(sweeps: Sequence[Sweep], out: Path, name: str) -> tuple[Section | None, str | None, list[str]]:
    sw = next((s for s in sweeps if LINKS_KEY in s.grid and any(_one_way_loss(v) for v in s.grid[LINKS_KEY])), None)
    if sw is None:
        return None, "the asymmetric-loss figure needs a network.links grid key of comm loss overrides", []
    plt = _plt()
    sym = sw.grid.get(LOSS_KEY, [None])
    held = sw.held([LINKS_KEY, LOSS_KEY])
    algs = [a for a in sw.algorithms if a == 2] or sw.algorithms
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    facts = []
    for ax, metric in zip(axes, (MEAN, TRACK), strict=True):
        for alg in algs:
            for n, p_sym in enumerate(sym):
                pts = []
                for v in sw.grid[LINKS_KEY]:
                    one = _one_way_loss(v)
                    if v == [] and p_sym is not None:
                        x, marker = float(p_sym), "symmetric"
                    elif one is not None:
                        x, marker = one[0], "one-way"
                    else:
                        continue
                    fixed = {**held, LINKS_KEY: v} | ({LOSS_KEY: p_sym} if p_sym is not None else {})
                    st = stat(sw.select(alg, **{k.replace(".", "__"): val for k, val in fixed.items()}), metric)
                    pts.append((x, st, marker))
                pts.sort(key=lambda p: p[0])
                x_arr = np.array([p[0] for p in pts])
                m = np.array([np.nan if p[1].mean is None else p[1].mean for p in pts])
                h = np.array([0.0 if p[1].half is None else p[1].half for p in pts])
                colour = f"C{n}"
                lab = f"Alg. {alg}, every link's loss {p_sym:g}" if p_sym is not None else f"Alg. {alg}"
                ax.plot(x_arr, m, "-", color=colour, label=lab)
                ax.fill_between(x_arr, np.maximum(m - h, 0), m + h, color=colour, alpha=0.2, lw=0)
                for x, st, marker in pts:
                    ax.plot([x], [np.nan if st.mean is None else st.mean], "o" if marker == "symmetric" else "s",
                            color=colour, mfc="white" if marker == "symmetric" else colour)  # fmt: skip
                if metric == MEAN:
                    sym_pt = next((p for p in pts if p[2] == "symmetric"), None)
                    worst = max((p for p in pts if p[2] == "one-way"), key=lambda p: p[0], default=None)
                    if sym_pt and worst:
                        facts.append(
                            f"Algorithm {alg}, loss {p_sym:g} on every link: the tail mean error is "
                            f"{fmt(sym_pt[1].mean)} with both directions alike and {fmt(worst[1].mean)} "
                            f"when one direction loses {worst[0]:g} instead."
                        )
        ax.set_xlabel("loss probability of the overridden direction")
        ax.set_ylabel(METRIC_NAMES[metric])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    links = next(_one_way_loss(v)[1] for v in sw.grid[LINKS_KEY] if _one_way_loss(v))  # type: ignore[index]
    fig.suptitle(f"One direction of {links} lossier than the other ({_held_text(held)})", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    text = (
        f"![drift of the mean under asymmetric loss]({name})\n\n"
        f"Link {links} (one direction only) loses the fraction on the x axis, its reverse and every other link "
        "the loss of the line (hollow circle: no override, the symmetric case). With the edge-wise filter "
        "coupling, each end of an edge computes the edge's term from what it last received of the other end; "
        "a lost message leaves the two ends with different values, the terms no longer cancel in the sum, and "
        f"the mean of the filters drifts from the mean of the references. Held: {_held_text(held)}; "
        f"{_seeds(sw)} seeds; sweep {sw.path}.\n\n" + "\n".join(f"- {f}" for f in facts)
    )
    return Section("Drift of the mean under asymmetric loss", text, [name]), None, facts


def _cost_section(sw: Sweep, out: Path, name: str) -> tuple[Section, list[str]]:
    plt = _plt()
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
    fig, axes = plt.subplots(1, 2, figsize=(10, 0.6 + 0.45 * max(2, len(entries))))
    y = np.arange(len(entries))
    for ax, kind in zip(axes, ("msgs", "bytes"), strict=True):
        unit = 1.0 if kind == "msgs" else 1e3  # kB: byte counts in the 1e5 crowd the axis
        vals = [(e[2][f"sensing_{kind}_per_agent_s"] + e[2][f"comm_{kind}_per_agent_s"]) / unit for e in entries]
        ax.barh(y, vals, color=[ALG_COLOURS.get(e[1], "grey") for e in entries])
        ax.set_yticks(y, [e[0] for e in entries], fontsize=7)
        ax.set_xlabel("messages per agent per second" if kind == "msgs" else "kB per agent per second (payload)")
        ax.grid(alpha=0.3, axis="x")
    axes[1].set_yticks(y, [""] * len(entries))
    fig.suptitle("Cost: what each agent takes in (sensing) or sends (comm)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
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


def _sweeps_table(sweeps: Sequence[Sweep]) -> str:
    lines = ["| folder | scenario | runs (cells x seeds) | grid | T, dt, tail |", "|---|---|---|---|---|"]
    for sw in sweeps:
        grid = "; ".join(f"`{k}` = " + ", ".join(fmt_value(k, v) for v in vs) for k, vs in sw.grid.items())
        run = sw.manifest.get("run", {})
        rt = f"T = {run.get('T')} s, dt = {run.get('dt')} s, tail t >= {run.get('tail_from')} s" if run else "-"
        n_cells = len({r["cell"] for r in sw.rows})
        lines.append(
            f"| `{sw.path}` | `{sw.manifest.get('scenario')}` | {len(sw.rows)} ({n_cells} x {_seeds(sw)}) | {grid} "
            f"| {rt} |"
        )
    return "\n".join(lines)


def write_report(dirs: Sequence[str | Path], out: str | Path | None = None) -> Path:
    """Write ``report.md`` and its figures for the sweep folders ``dirs``; return the report's path."""
    sweeps = [read_sweep(d) for d in dirs]
    dest = Path(out) if out is not None else sweeps[0].path
    dest.mkdir(parents=True, exist_ok=True)
    main = next((s for s in sweeps if s.key(*DELAY_KEYS) or LOSS_KEY in s.grid), sweeps[0])
    sections: list[Section] = []
    skipped: list[str] = []
    headline: list[str] = []
    dkey = main.key(*DELAY_KEYS)
    for key, fig in ((dkey, "error_vs_delay.png"), (LOSS_KEY if LOSS_KEY in main.grid else None, "error_vs_loss.png")):
        if key is None:
            skipped.append(f"{fig}: no comm delay or loss grid key")
            continue
        sections.append(_line_figure(main, key, dest, fig))
    sec, why, sentences = _map_section(main, dest, "tradeoff_map.png")
    if sec is None:
        skipped.append(f"tradeoff_map.png: {why}")
    else:
        sections.append(sec)
        headline += sentences
        headline += [ln[2:] for ln in sec.text.splitlines() if ln.startswith("- Over the")]
    sec, why, facts = _asym_section(sweeps, dest, "asymmetric_loss.png")
    if sec is None:
        skipped.append(f"asymmetric_loss.png: {why}")
    else:
        sections.append(sec)
        headline += facts[:1]
    sec, cost_facts = _cost_section(main, dest, "cost.png")
    sections.append(sec)
    headline += [f + "." for f in cost_facts]
    parts = [
        f"# Sensing versus communication: {main.manifest.get('name', main.path.name)}",
        "",
        "Written by `hetdat report " + " ".join(str(s.path) for s in sweeps) + f" --out {dest}`. Every number in "
        "this report is computed from the folders' `results.json`; nothing is typed in.",
        "",
        "## The sweeps",
        "",
        _sweeps_table(sweeps),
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
    path.write_text("\n".join(parts) + "\n")
    return path


def figures_named(report: str) -> list[str]:
    """The image files a report's Markdown names."""
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)


def report_command(args: argparse.Namespace) -> int:
    """``hetdat report DIR [DIR ...] [--out OUT]``."""
    path = write_report(args.dirs, args.out)
    names = figures_named(path.read_text())
    print(f"hetdat report: wrote {path} and {len(names)} figures: {', '.join(names)}")
    return 0


__all__: list[str] = ["figures_named", "map_data", "read_sweep", "report_command", "write_report"]
