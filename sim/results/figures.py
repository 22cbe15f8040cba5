"""A run's figure, ``trajectories.png`` and ``trajectories.pdf`` (matplotlib, imported only when a figure is drawn).

The figure is the paper's Fig. 2 made readable for a paper of one's own: one
panel per plotted coordinate (the first two), every agent in a colour of its
own (a shade of its kind's colour: red single, blue double, green
Euler-Lagrange) and named in the legend by id and kind, the average of the
references dashed; and below them the tracking error ``max_i |x_i - r_avg|``
and the mean error ``|mean_i x_i - r_avg|`` against time, on a log scale, with
the start of the tail window marked. A team with Euler-Lagrange agents gets a
third panel: each such agent's parameter estimate ``theta_hat`` against time
(symmetric log scale), its true parameters dotted, so an adaptation that drifts
far from them is seen.

The scenario file has no unit of length, so the position axes say
"scenario units" (whatever the references and initial states are in); time is
in seconds. A team larger than :data:`MAX_DRAWN` agents is drawn as an evenly
spaced sample of that many (the legend says how many of how many); the error
panel always covers every agent.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from sim.engine.batch import Result
from sim.results.colours import AVERAGE, KIND_COLOURS
from sim.scenario.model import Scenario

if TYPE_CHECKING:
    from matplotlib.figure import Figure

MAX_DRAWN = 60
"""Agents drawn in the position panels at most; larger teams are sampled evenly."""

LEGEND_ROWS = 20
"""Legend entries per column, outside the axes on the right."""

UNITS_LABEL = "scenario units"
"""What the position axes say of their unit: the scenario file has none, positions are in the file's own."""

# matplotlib colour maps of the kinds (the same hues as KIND_COLOURS), for a shade per agent.
_KIND_MAPS = {"single": "Reds", "double": "Blues", "euler-lagrange": "Greens"}
# The part of each map used: light enough to tell from the next, dark enough to see on white.
_SHADES = (0.95, 0.45)
# Errors below this are drawn at it on the log axis (an exact zero would vanish).
_ERROR_FLOOR = 1e-12
# Agents' errors computed this many at a time, so a huge team never needs an (S, N, p) temporary.
_ERROR_CHUNK = 4096


def plot_trajectories(res: Result, scn: Scenario, *paths: str | Path) -> None:
    """Draw the run's figure and save it to each of ``paths``: PNG, then PDF (``paths[0]``, ``paths[1]``).

    Parameters
    ----------
    res : Result
        A single-run result.
    scn : Scenario
    *paths : str or Path
        The first is written as PNG, the second (if given) as PDF; the format is
        given explicitly, so temporary names without a suffix are fine.
    """
    import matplotlib.pyplot as plt

    fig = trajectory_figure(res, scn)
    try:
        for path, fmt in zip(paths, ("png", "pdf"), strict=False):
            # No creation date in the PDF: the same run gives the same file.
            meta: dict[str, Any] = {"CreationDate": None} if fmt == "pdf" else {}
            fig.savefig(path, dpi=110, format=fmt, metadata=meta, bbox_inches="tight")
    finally:
        plt.close(fig)


def trajectory_figure(res: Result, scn: Scenario) -> Figure:
    """The figure of :func:`plot_trajectories`, not yet saved (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    p = res.x.shape[-1]
    n_axes = min(p, 2)
    el = [i for i, a in enumerate(scn.agents) if a.kind == "euler-lagrange" and a.plant is not None]
    extra = [0.9] * (2 if el else 1)
    fig, axes = plt.subplots(
        n_axes + len(extra),
        1,
        figsize=(10, 2.9 * (n_axes + len(extra))),
        sharex=True,
        squeeze=False,
        height_ratios=[1] * n_axes + extra,
    )
    drawn = drawn_agents(len(res.ids))
    colours = agent_colours(res.kinds)
    r_lo, r_hi = np.nanmin(res.r_avg), np.nanmax(res.r_avg)
    pad = 0.5 * (r_hi - r_lo) + 1.0
    units = units_of(scn)
    for c in range(n_axes):
        ax = axes[c, 0]
        for i in drawn:
            label = f"{res.ids[i]} ({res.kinds[i]})" if c == 0 else None
            ax.plot(res.t, res.x[:, i, c], color=colours[i], lw=1.0, alpha=0.9, label=label)
        ax.plot(res.t, res.r_avg[:, c], color=AVERAGE.matplotlib, lw=1.6, ls="--", label="average of references")
        ax.set_ylabel(f"x[{c}] ({units})")
        finite = res.x[..., c][np.isfinite(res.x[..., c])]
        if finite.size and (finite.min() < r_lo - 3 * pad or finite.max() > r_hi + 3 * pad):
            ax.set_ylim(r_lo - 3 * pad, r_hi + 3 * pad)  # a diverging agent would flatten the rest
        ax.grid(alpha=0.3)
    _error_panel(axes[n_axes, 0], res, scn)
    if el:
        _adaptation_panel(axes[n_axes + 1, 0], res, scn, el, colours)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if len(drawn) < len(res.ids):
        handles.append(Line2D([], [], color="none"))
        labels.append(f"({len(drawn)} of {len(res.ids)} agents drawn)")
    axes[0, 0].legend(
        handles,
        labels,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=8,
        ncol=max(1, -(-len(labels) // LEGEND_ROWS)),
        title="agent (kind)",
        title_fontsize=8,
    )
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(_title(res, scn), fontsize=10)
    fig.tight_layout()
    return fig


def units_of(scn: Scenario) -> str:
    """The unit of length the axes name: a ``units`` field of ``[run]`` once the file format has one, else none said."""
    return getattr(scn.run, "units", None) or UNITS_LABEL


def drawn_agents(n: int, most: int = MAX_DRAWN) -> list[int]:
    """The indices of the agents drawn: all of them, or ``most`` evenly spaced ones (first and last included)."""
    if n <= most:
        return list(range(n))
    return sorted({int(round(k)) for k in np.linspace(0, n - 1, most)})


def agent_colours(kinds: tuple[str, ...] | list[str]) -> list[Any]:
    """One colour per agent: its kind's hue, a different shade for each agent of that kind (grey if unknown)."""
    import matplotlib

    total = Counter(kinds)
    rank: Counter[str] = Counter()
    out: list[Any] = []
    for kind in kinds:
        k, n = rank[kind], total[kind]
        rank[kind] += 1
        if kind not in _KIND_MAPS:
            out.append("tab:gray")
        elif n == 1:
            out.append(KIND_COLOURS[kind])
        else:
            frac = _SHADES[0] + (_SHADES[1] - _SHADES[0]) * k / (n - 1)
            out.append(matplotlib.colormaps[_KIND_MAPS[kind]](frac))
    return out


def error_series(x: NDArray, r_avg: NDArray) -> tuple[NDArray, NDArray]:
    """``max_i |x_i - r_avg|`` and ``|mean_i x_i - r_avg|`` per sample, agents taken a chunk at a time.

    NaN where an agent's state is NaN, as :func:`sim.results.metrics.tracking_error`.
    """
    S, N, _ = x.shape
    track = np.full(S, -np.inf)
    total = np.zeros(r_avg.shape)
    for lo in range(0, N, _ERROR_CHUNK):
        part = x[:, lo : lo + _ERROR_CHUNK]
        track = np.maximum(track, np.linalg.norm(part - r_avg[:, None, :], axis=-1).max(axis=1))
        total += part.sum(axis=1)
    return track, np.linalg.norm(total / N - r_avg, axis=-1)


def _error_panel(ax: Any, res: Result, scn: Scenario) -> None:
    """The tracking and mean errors against time (log scale), the tail window shaded."""
    track, mean = error_series(res.x, res.r_avg)
    for values, colour, label in (
        (track, "tab:purple", "tracking error  max_i |x_i - r_avg|"),
        (mean, "tab:orange", "mean error  |mean_i x_i - r_avg|"),
    ):
        ax.semilogy(res.t, np.maximum(values, _ERROR_FLOOR), color=colour, lw=1.2, label=label)
    ax.axvspan(scn.run.tail_from, float(res.t[-1]) if len(res.t) else scn.run.tail_from, color="0.9", zorder=0)
    ax.set_ylabel(f"error ({units_of(scn)})")
    ax.legend(
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=8,
        title=f"tail: t >= {scn.run.tail_from:g} s (shaded)",
        title_fontsize=8,
    )
    ax.grid(alpha=0.3, which="both")


def _adaptation_panel(ax: Any, res: Result, scn: Scenario, el: list[int], colours: list[Any]) -> None:
    """Each Euler-Lagrange agent's ``theta_hat`` against time, its true parameters dotted (symlog scale)."""
    styles = ("-", "--", "-.", ":", (0, (5, 1)))
    for i in el[:MAX_DRAWN]:
        a = scn.agents[i]
        true = np.ravel(a.plant.theta)  # type: ignore[union-attr]
        for j in range(len(true)):
            label = f"{a.id}: theta_hat[{j}]"
            ax.plot(res.t, res.theta_hat[:, i, j], color=colours[i], lw=1.0, ls=styles[j % len(styles)], label=label)
            ax.axhline(true[j], color=colours[i], lw=0.8, ls=":", alpha=0.8)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_ylabel("theta_hat")
    ax.legend(
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=8,
        ncol=max(1, -(-2 * len(el) // LEGEND_ROWS)),
        title="estimate (true: dotted)",
        title_fontsize=8,
    )
    ax.grid(alpha=0.3, which="both")


def _title(res: Result, scn: Scenario) -> str:
    """The figure's title: the scenario, its algorithm and options, and where it diverged."""
    opts = scn.options
    eps = f", eps = {opts.eps:.3g}" if opts.sign == "sat" else ""
    coupling = f", coupling {opts.coupling}" if scn.algorithm == 2 else ""
    # The name is a label the user wrote: a "$" in it must not start matplotlib's mathtext.
    name = scn.name.replace("$", r"\$")
    title = f"{name}: Algorithm {scn.algorithm}, mode {scn.mode} (sign {opts.sign}{eps}{coupling})"
    if res.diverged:
        title += f"; DIVERGED at t = {res.diverged_at:.3g} s"
    return title
