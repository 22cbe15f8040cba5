"""The report's line, trade-off map and comm-pair figures (drawn on :mod:`sim.study.figures`).

The figures of the lossy-link and cost sections are drawn with their text
(:mod:`sim.study.report.asymmetric`, :mod:`sim.study.report.cost`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sim.study import figures
from sim.study.crossover import crossing
from sim.study.dataset import Stat, Sweep, stat
from sim.study.envelope import default_tuning, tuning_keys
from sim.study.grid import canon
from sim.study.report.envelope import crossings_of
from sim.study.report.runs import MapData, seeds_per_cell
from sim.study.report.text import (
    MEAN,
    METRIC_NAMES,
    TRACK,
    Section,
    axis_label,
    combo_label,
    fmt,
    fmt_value,
    fmt_x,
    held_text,
    is_delay,
    short_key,
)

ALG_COLOURS = {1: "tab:orange", 2: "tab:blue"}


def figure_held(sw: Sweep, xkey: str) -> dict[str, Any]:
    """The values a line figure holds: every other key at its first value, a tuning key swept at its default."""
    held = sw.held([xkey])
    tkeys = [k for k in sw.keys if k in held and (k in tuning_keys(sw, 1) or k in tuning_keys(sw, 2))]
    return {**held, **(default_tuning(sw, tkeys) or {})}


def delay_axis(ax: Any, xs: list[float]) -> dict[str, Any]:
    """A delay axis (in ms) readable from 0 to the largest delay: linear, or symlog when the values span decades.

    Symlog is linear up to the largest value within 4x the smallest non-zero one (so 0, 0.5, 1, 1.5, 2 ms
    are evenly spaced) and logarithmic above it (so 20 ms is shown); ticks at the grid values, in ms.
    """
    from matplotlib.ticker import NullLocator

    pos = sorted(x for x in xs if x > 0)
    if len(pos) >= 2 and pos[-1] > 8 * pos[0]:
        thresh = max(x for x in pos if x <= 4 * pos[0])
        n_lin = sum(1 for x in xs if x <= thresh)
        ax.set_xscale("symlog", linthresh=thresh, linscale=max(1.0, 0.5 * n_lin))
        scale = {"scale": "symlog", "linthresh": thresh}
    else:
        scale = {"scale": "linear"}
    if len(xs) <= 10:  # ticks at the grid values: a single value gets no ticks off the grid (no "-0.04 ms")
        ax.set_xticks(xs, [f"{x:g}" for x in xs])
        ax.xaxis.set_minor_locator(NullLocator())
    lo, hi = min(xs), max(xs)
    if scale["scale"] == "symlog":
        ax.set_xlim(lo - 0.1 * scale["linthresh"], hi * 1.2)  # room for the end points' markers
    else:
        pad = 0.05 * ((hi - lo) or 1.0)
        ax.set_xlim(lo - pad, hi + pad)
    return scale


def _mark_crossing(ax: Any, key: str, value: float, scale: float, colour: str, label: str,
                   n: int = 0) -> dict[str, Any]:  # fmt: skip
    """A vertical line at a crossover with its value (the ``n``-th mark lower down); the record of what was drawn."""
    x = value * scale
    ax.axvline(x, color=colour, ls="--", lw=1.2, label=f"{label}: {fmt_x(key, value)}")
    ax.annotate(fmt_x(key, value), (x, 1.0 - 0.4 * n), xycoords=("data", "axes fraction"), xytext=(2, -10),
                textcoords="offset points", fontsize=7, color=colour, rotation=90, va="top")  # fmt: skip
    return {"what": label, "key": key, "value": value, "x": x}


def _crossings_on(sw: Sweep, xkey: str, held: dict[str, Any], pts: dict[int, list[tuple[float, Stat]]]) -> list[Any]:
    """The plotted lines' crossover and, where a tuning was swept, the envelopes' at the same held values."""
    out = []
    common = sorted(set(x for x, _ in pts.get(1, [])) & set(x for x, _ in pts.get(2, [])))
    if len(common) >= 2:
        s1 = {x: st for x, st in pts[1]}
        s2 = {x: st for x, st in pts[2]}
        c = crossing(common, [s1[x] for x in common], [s2[x] for x in common])
        if c.crosses and c.value is not None:
            out.append(("crossover", c.value, "black"))
    if tuning_keys(sw, 1) or tuning_keys(sw, 2):
        for e in crossings_of(sw):
            h = canon({k: held[k] for k in e.held if k in held})
            if e.key == xkey and e.tuned and canon(e.held) == h and e.envelope.crosses and e.envelope.value is not None:
                out.append(("envelope crossover (each at its best)", e.envelope.value, "tab:green"))
    return out


def line_figure(sw: Sweep, xkey: str, out: Path, name: str) -> Section:
    """Tail tracking and tail mean error against ``xkey``, a line per algorithm, the seeds' interval as a band.

    Each crossover of the tail tracking errors (and of the envelopes, where a tuning was swept)
    is marked by a vertical line with its value; :attr:`Section.marks` records them.
    """
    held = figure_held(sw, xkey)
    xs = sw.grid[xkey]
    scale = 1e3 if is_delay(xkey) else 1.0
    fig, axes = figures.new_figure(10, 3.8, ncols=2)
    notes, gaps = [], 0
    marks: list[dict[str, Any]] = []
    for ax, metric in zip(axes, (TRACK, MEAN), strict=True):
        by_alg: dict[int, list[tuple[float, Stat]]] = {}
        for alg in sw.algorithms:
            pts = []
            for x in xs:
                st = stat(sw.select(alg, **{k.replace(".", "__"): v for k, v in {**held, xkey: x}.items()}), metric)
                if st.n == 0:
                    continue  # not run (merged folders need not cover every combination)
                pts.append((x * scale, st))
                gaps += st.mean is None and metric == TRACK
            by_alg[alg] = [(x / scale, st) for x, st in pts]
            x_arr = np.array([p[0] for p in pts], dtype=float)
            m = np.array([np.nan if p[1].mean is None else p[1].mean for p in pts])
            h = np.array([0.0 if p[1].half is None else p[1].half for p in pts])
            ax.plot(x_arr, m, "o-", color=ALG_COLOURS.get(alg), label=f"Algorithm {alg}")
            ax.fill_between(x_arr, np.maximum(m - h, 1e-12), m + h, color=ALG_COLOURS.get(alg), alpha=0.25, lw=0)
            if metric == TRACK:
                notes.append((alg, pts))
        ax.set_yscale("log")
        if is_delay(xkey):
            axis = delay_axis(ax, [float(x) * scale for x in xs])
        else:
            axis = {"scale": "linear"}
            if len(xs) <= 10:
                ax.set_xticks([x * scale for x in xs], [f"{x * scale:g}" for x in xs])
        if metric == TRACK:
            for n, (label, value, colour) in enumerate(_crossings_on(sw, xkey, held, by_alg)):
                marks.append({**_mark_crossing(ax, xkey, value, scale, colour, label, n), "axis": axis})
        ax.set_xlabel(axis_label(xkey))
        ax.set_ylabel(METRIC_NAMES[metric])
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    title = f"{sw.manifest.get('name', sw.path.name)}: against {short_key(xkey)} ({held_text(held)})"
    fig.suptitle(figures.wrapped(title, 10, 9), fontsize=9)
    figures.save(fig, out, name)
    lines = []
    for alg, pts in notes:
        vals = ", ".join(f"{fmt_value(xkey, x / scale)}: {fmt(st.mean)}" for x, st in pts)
        lines.append(f"- Algorithm {alg}, tail tracking error: {vals}.")
    for mk in marks:
        lines.append(f"- Marked (dashed line): the {mk['what']} at {fmt_x(xkey, mk['value'])}.")
    if gaps:
        lines.append(f"- {gaps} point(s) are missing: a seed of the cell diverged.")
    text = (
        f"![{METRIC_NAMES[TRACK]} and {METRIC_NAMES[MEAN]} against {short_key(xkey)}]({name})\n\n"
        f"Mean over {seeds_per_cell(sw)} seeds, band: 95 % interval; held: {held_text(held)}.\n\n" + "\n".join(lines)
    )
    return Section(f"Tail errors against {short_key(xkey)}", text, [name], marks)


def map_figure(sw: Sweep, md: MapData, out: Path, name: str, law: Any = None) -> None:
    """The trade-off map as ``out / name``: the ratio A1 / A2 per (sensing, comm) pair, the boundary in black.

    ``law``, the adaptation law the map shows, is named in its title.
    """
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
    figures.cell_ticks(
        ax, [combo_label(md.comm_keys, c) for c in md.comm], [combo_label(md.sense_keys, s) for s in md.sense]
    )
    ax.set_xlabel("communication quality (Algorithm 2 reads it)", fontsize=8)
    ax.set_ylabel("sensing quality (Algorithm 1 reads it)", fontsize=8)
    cb = figures.colour_bar(fig, im, ax)
    cb.set_label("log10(A1 / A2 error)\nblue: A2 lower", fontsize=7)
    title = "Which algorithm tracks better: ratio of tail tracking errors, A1 / A2 (x > 1: Algorithm 2 lower)"
    if law is not None:
        title += f"; adaptation law: {law}"
    ax.set_title(figures.wrapped(title, fig.get_size_inches()[0] - 1.5, 9), fontsize=9)
    figures.save(fig, out, name, cells=[(ax, C, S)])


def pair_figure(md: MapData, xk: str, yk: str, xs: list[Any], ys: list[Any], dest: Path, name: str) -> None:
    """A comm map as ``dest / name``: the winner over ``xk`` x ``yk`` (left) and the ratio A1 / A2 (right)."""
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
    fig.suptitle(figures.wrapped(f"held: {held_text(md.held)}", fig.get_size_inches()[0], 8), fontsize=8)
    figures.save(fig, dest, name, cells=[(ax, X, Y) for ax in axes])


def _tick_value(key: str, v: Any) -> str:
    """A grid value as a tick names it: in the axis label's unit (ms for delays), without the unit."""
    if is_delay(key) and isinstance(v, int | float) and not isinstance(v, bool):
        return f"{v * 1e3:g}"
    return fmt_value(key, v)
