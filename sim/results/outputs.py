"""Writing a run's files: ``trajectory.npz``, ``trajectories.png`` and ``.pdf``, ``links.csv`` and ``summary.json``.

The same writer serves the in-process engine and the networked launcher, so
both produce the same files. Every file is written atomically (temporary file,
then ``os.replace``), so an interrupted run never leaves a half-written output,
with the mode the user's umask gives (0644 under 022: colleagues can read the
results; only the run's secrets are private, and they are not written here).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from agents.wire.atomic import atomic_path
from sim.engine.batch import Result
from sim.results.figures import plot_trajectories
from sim.results.impairments import write_links_csv
from sim.results.paths import write_error
from sim.scenario.model import Scenario


def write_outputs(out_dir: str | Path, scn: Scenario, res: Result, summ: dict[str, Any], figure: bool = True) -> None:
    """Write ``trajectory.npz``, ``links.csv``, ``summary.json``, then (optionally) ``trajectories.png`` and ``.pdf``.

    Raises
    ------
    sim.results.paths.OutputError
        On any OSError (disk full, permission): one line naming the file and the
        errno; each file is replaced atomically, so those written before it are whole.
    """
    out = Path(out_dir)
    target = out
    try:
        out.mkdir(parents=True, exist_ok=True)
        for targets, write in _output_writers(out, scn, res, summ, figure):
            target = targets[0]  # a failure is named after the first file of the group
            with ExitStack() as stack:
                write(*[stack.enter_context(atomic_path(t, share=True)) for t in targets])
    except OSError as exc:
        raise write_error(target, exc) from None


def _output_writers(
    out: Path, scn: Scenario, res: Result, summ: dict[str, Any], figure: bool
) -> Iterator[tuple[tuple[Path, ...], Callable[..., None]]]:
    """Each group of output files and the function that writes them to temporary paths, the figure last.

    The data and ``summary.json`` come before the figure, so a run whose figure cannot be
    drawn (a disk full, a team too large, a kill while drawing) still says what it found;
    the previous run's figure is removed first, so no figure of another run sits beside them.

    A group (the figure's PNG and PDF, drawn once) is moved into place only when all of it is written.
    """
    arrays: dict[str, Any] = {
        "t": res.t,
        "x": res.x,
        "v": res.v,
        "r": res.r,
        "r_avg": res.r_avg,
        "theta_hat": res.theta_hat,
        "ids": np.array(res.ids),
        "kinds": np.array(res.kinds),
    }
    if res.p is not None:
        arrays["p"], arrays["q"] = res.p, res.q

    def npz(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    figures = (out / "trajectories.png", out / "trajectories.pdf")
    for f in figures:
        f.unlink(missing_ok=True)
    yield (out / "trajectory.npz",), npz
    if res.link_counts is not None and res.links:
        counts = res.link_counts
        yield (out / "links.csv",), lambda tmp: write_links_csv(tmp, res.links, counts, scn.run.dt)
    yield (out / "summary.json",), lambda tmp: Path(tmp).write_text(json.dumps(summ, indent=2) + "\n")
    if figure:
        yield figures, lambda *tmps: plot_trajectories(res, scn, *tmps)
