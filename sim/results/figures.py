"""A run's figure, ``trajectories.png`` (matplotlib, imported only when a figure is drawn)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.engine.batch import Result
from sim.results.colours import AVERAGE, KIND_COLOURS
from sim.scenario.model import Scenario


def plot_trajectories(res: Result, scn: Scenario, path: str | Path) -> None:
    """Each coordinate of every agent over time, coloured by kind, with the average (the paper's Fig. 2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = res.x.shape[-1]
    n_axes = min(p, 2)
    fig, axes = plt.subplots(n_axes, 1, figsize=(9, 3.2 * n_axes), sharex=True, squeeze=False)
    r_lo, r_hi = np.nanmin(res.r_avg), np.nanmax(res.r_avg)
    pad = 0.5 * (r_hi - r_lo) + 1.0
    for c in range(n_axes):
        ax = axes[c, 0]
        seen: set[str] = set()
        for i, kind in enumerate(res.kinds):
            label = kind if kind not in seen else None
            seen.add(kind)
            ax.plot(res.t, res.x[:, i, c], color=KIND_COLOURS[kind], lw=1.0, alpha=0.8, label=label)
        ax.plot(res.t, res.r_avg[:, c], color=AVERAGE.matplotlib, lw=1.6, ls="--", label="average of references")
        ax.set_ylabel(f"x[{c}]")
        finite = res.x[..., c][np.isfinite(res.x[..., c])]
        if finite.size and (finite.min() < r_lo - 3 * pad or finite.max() > r_hi + 3 * pad):
            ax.set_ylim(r_lo - 3 * pad, r_hi + 3 * pad)  # a diverging agent would flatten the rest
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(_title(res, scn), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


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
