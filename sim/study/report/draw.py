"""The report's line, trade-off map and comm-pair figures (drawn on :mod:`sim.study.figures`).

The figures of the lossy-link and cost sections are drawn with their text
(:mod:`sim.study.report.asymmetric`, :mod:`sim.study.report.cost`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sim.study import figures
from sim.study.dataset import Sweep, stat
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
    held_text,
    is_delay,
    short_key,
)

ALG_COLOURS = {1: "tab:orange", 2: "tab:blue"}


def line_figure(sw: Sweep, xkey: str, out: Path, name: str) -> Section:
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
    title = f"{sw.manifest.get('name', sw.path.name)}: against {short_key(xkey)} ({held_text(held)})"
    fig.suptitle(figures.wrapped(title, 10, 9), fontsize=9)
    figures.save(fig, out, name)
    lines = []
    for alg, pts in notes:
        vals = ", ".join(f"{fmt_value(xkey, x / scale)}: {fmt(st.mean)}" for x, st in pts)
        lines.append(f"- Algorithm {alg}, tail tracking error: {vals}.")
    if gaps:
        lines.append(f"- {gaps} point(s) are missing: a seed of the cell diverged.")
    text = (
        f"![{METRIC_NAMES[TRACK]} and {METRIC_NAMES[MEAN]} against {short_key(xkey)}]({name})\n\n"
        f"Mean over {seeds_per_cell(sw)} seeds, band: 95 % interval; held: {held_text(held)}.\n\n" + "\n".join(lines)
    )
    return Section(f"Tail errors against {short_key(xkey)}", text, [name])


def map_figure(sw: Sweep, md: MapData, out: Path, name: str) -> None:
    """The trade-off map as ``out / name``: the ratio A1 / A2 per (sensing, comm) pair, the boundary in black."""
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
