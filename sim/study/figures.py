"""The report's figures made readable at any grid size, and saved as PNG and PDF.

Every figure of ``hetdat report`` is drawn on :func:`new_figure` (matplotlib's constrained
layout) and written by :func:`save`, which first fits it (:func:`fit`): the figure grows
until every label lies inside it and each map cell has room for its text, and tick
labels that overlap are turned upright or thinned. The PNG and a PDF beside it are
written atomically, readable by all, the PDF without a creation date so the same
results give the same file. :func:`fmt_ratio` is the one way a ratio of two errors is
written, in a figure or in the text.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agents.wire.atomic import atomic_path

DPI = 110
CELL_W, CELL_H = 0.55, 0.32  # inches a map cell needs for its text ("x0.42", "not\nrun") at 6.5 pt
MIN_W, MIN_H = 4.5, 2.6  # below this a title or colour bar label has no room
_PAD = 0.08  # inches added beyond an overflow, so the next layout pass settles
_TRIES = 8


def plt_module() -> Any:
    """matplotlib.pyplot on the Agg backend (imported only when a figure is drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fmt_ratio(r: float | None) -> str:
    """A ratio of two errors as the report writes it everywhere: ``x1.0``, ``x0.42``, ``x12``, ``x1,300``.

    Two significant digits, trailing zeros kept (so 1 is ``x1.0``, never ``1x`` or ``1/1``);
    ``n/a`` for None, NaN or an infinite ratio.
    """
    if r is None or not math.isfinite(r):
        return "n/a"
    if abs(r) >= 100:
        return f"x{r:,.0f}"
    return "x" + f"{r:#.2g}".rstrip(".")


def new_figure(width: float, height: float, ncols: int = 1, **kw: Any) -> tuple[Any, Any]:
    """A figure of ``ncols`` axes side by side, at least :data:`MIN_W` x :data:`MIN_H` inches, constrained layout.

    Returns
    -------
    (Figure, ndarray of Axes)
        The axes always as a 1-D array.
    """
    plt = plt_module()
    fig, axes = plt.subplots(
        1, ncols, figsize=(max(width, MIN_W), max(height, MIN_H)), dpi=DPI, layout="constrained", squeeze=False, **kw
    )
    return fig, axes[0]


def wrapped(text: str, width_in: float, fontsize: float) -> str:
    """``text`` broken into lines that fit ``width_in`` inches at ``fontsize`` points (about 0.55 em a character)."""
    chars = max(20, int(width_in * 72 / (0.55 * fontsize)))
    return textwrap.fill(text, chars)


def cell_ticks(ax: Any, xlabels: Sequence[str], ylabels: Sequence[str], fontsize: float = 7) -> None:
    """One tick per map column and row, labelled; :func:`fit` turns the column labels upright if they collide."""
    ax.set_xticks(range(len(xlabels)), list(xlabels), fontsize=fontsize)
    ax.set_yticks(range(len(ylabels)), list(ylabels), fontsize=fontsize)


def ink(value: float, lim: float) -> str:
    """Text colour on a cell of the diverging map: white on its darkest shades, black elsewhere."""
    return "white" if math.isfinite(value) and abs(value) > 0.6 * lim else "black"


def colour_bar(fig: Any, mappable: Any, ax: Any) -> Any:
    """A colour bar beside ``ax`` about a quarter inch wide, whatever the figure's width."""
    width = fig.get_size_inches()[0] * ax.get_position().width  # the axes' share of the figure, before layout
    cb = fig.colorbar(mappable, ax=ax, fraction=min(0.15, 0.25 / width), pad=0.02)
    cb.ax.tick_params(labelsize=7)
    return cb


def _overlaps(labels: Sequence[Any], renderer: Any) -> bool:
    boxes = [t.get_window_extent(renderer) for t in labels]
    return any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1 :])


def drawn_tick_labels(axis: Any) -> list[Any]:
    """The major tick labels ``axis`` (an XAxis or YAxis) draws: shown, not empty, inside the view interval."""
    lo, hi = sorted(axis.get_view_interval())
    tol = 1e-9 * max(abs(lo), abs(hi), 1e-300)
    locs = axis.get_majorticklocs()
    labels = [tick.label1 for tick in axis.get_major_ticks(len(locs))]
    return [t for x, t in zip(locs, labels, strict=True) if lo - tol <= x <= hi + tol and t.get_visible()
            and t.get_text()]  # fmt: skip


def _declutter(fig: Any, renderer: Any) -> bool:
    """Turn colliding x tick labels upright, then thin any axis's colliding labels; whether anything changed."""
    changed = False
    for ax in fig.axes:
        for axis, labels in (("x", ax.get_xticklabels()), ("y", ax.get_yticklabels())):
            shown = drawn_tick_labels(ax.xaxis if axis == "x" else ax.yaxis)
            if len(shown) < 2 or not _overlaps(shown, renderer):
                continue
            if axis == "x" and shown[0].get_rotation() != 90:
                for t in labels:
                    t.set_rotation(90)
                    t.set_horizontalalignment("center")
            else:
                # keep every k-th label: the fewest dropped that clears the overlap of neighbours
                for k in range(2, len(shown) + 1):
                    if not _overlaps(shown[::k], renderer):
                        break
                for n, t in enumerate(shown):
                    t.set_visible(n % k == 0)
            changed = True
    return changed


def fit(fig: Any, cells: Sequence[tuple[Any, int, int]] = ()) -> None:
    """Grow ``fig`` until everything drawn lies inside it and each map cell has its room; declutter tick labels.

    Parameters
    ----------
    fig : Figure
        A figure with constrained layout (:func:`new_figure`).
    cells : sequence of (Axes, columns, rows)
        Maps whose cells need at least :data:`CELL_W` x :data:`CELL_H` inches.
    """
    for _ in range(_TRIES):
        fig.draw_without_rendering()  # lays out and measures the text; nothing rasterised
        renderer = fig.canvas.get_renderer()
        w, h = fig.get_size_inches()
        bb = fig.get_tightbbox(renderer)  # inches
        grow_w = max(0.0, -bb.x0) + max(0.0, bb.x1 - w)
        grow_h = max(0.0, -bb.y0) + max(0.0, bb.y1 - h)
        for ax, ncols, nrows in cells:
            pos = ax.get_position()
            grow_w = max(grow_w, ncols * CELL_W - pos.width * w)
            grow_h = max(grow_h, nrows * CELL_H - pos.height * h)
        if grow_w > 0.01 or grow_h > 0.01:
            fig.set_size_inches(w + (grow_w + _PAD if grow_w > 0.01 else 0.0),
                                h + (grow_h + _PAD if grow_h > 0.01 else 0.0))  # fmt: skip
            continue
        if not _declutter(fig, renderer):
            break
    # keep the layout just measured: saving then draws exactly it, without laying it out again
    fig.draw_without_rendering()
    fig.set_layout_engine("none")


def save(fig: Any, dest: Path, name: str, cells: Sequence[tuple[Any, int, int]] = ()) -> list[str]:
    """Fit ``fig`` (:func:`fit`), write ``dest/name`` (PNG) and the PDF beside it, close it; return the two names."""
    plt = plt_module()
    names = [name, str(Path(name).with_suffix(".pdf"))]
    try:
        fit(fig, cells)
        for n, fmt in zip(names, ("png", "pdf"), strict=True):
            # No creation date in the PDF: the same results give the same file.
            meta: dict[str, Any] = {"CreationDate": None} if fmt == "pdf" else {}
            with atomic_path(dest / n, share=True) as tmp:
                fig.savefig(tmp, dpi=DPI, format=fmt, metadata=meta)
    finally:
        plt.close(fig)
    return names


__all__ = [
    "CELL_H", "CELL_W", "DPI", "cell_ticks", "colour_bar", "drawn_tick_labels", "fit", "fmt_ratio", "ink",
    "new_figure", "plt_module", "save", "wrapped",
]  # fmt: skip
