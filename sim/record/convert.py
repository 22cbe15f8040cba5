"""``hetdat record DIR``: turn a finished run's ``DIR/trajectory.npz`` into ``DIR/recording.rrd``, offline."""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from agents.wire.atomic import atomic_path
from sim.record import EXIT_BAD_INPUT
from sim.record.draw import (
    RRD_NAME,
    Trail,
    close_recording,
    log_agent,
    log_agent_style,
    log_average,
    log_average_style,
    open_recording,
)

TRAJECTORY_NAME = "trajectory.npz"
MAX_TRAIL_ROWS = 2000


def record_arrays(
    path: str | Path,
    t: ArrayLike,
    x: ArrayLike,
    r_avg: ArrayLike,
    ids: Sequence[int],
    kinds: Sequence[str],
    theta_hat: ArrayLike | None = None,
) -> None:
    """Write a recording of a finished run.

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` file to write.
    t : array_like, shape (S,)
    x : array_like, shape (S, N, p)
    r_avg : array_like, shape (S, p)
    ids : sequence of int, length N
    kinds : sequence of str, length N
    theta_hat : array_like, shape (S, N, n), optional
        NaN-padded; the columns that are NaN throughout are not logged.
    """
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    r_avg = np.asarray(r_avg, dtype=np.float64)
    th_all = None if theta_hat is None else np.asarray(theta_hat, dtype=np.float64)
    every = max(1, math.ceil(len(t) / MAX_TRAIL_ROWS))
    err = np.linalg.norm(x - r_avg[:, None, :], axis=-1)
    rec = open_recording(path)
    try:
        log_average_style(rec)
        log_average(rec, t, r_avg, Trail(), every)
        rank: dict[str, int] = defaultdict(int)
        for i, (agent_id, kind) in enumerate(zip(ids, kinds, strict=True)):
            th = None
            if th_all is not None and th_all.ndim == 3:
                cols = ~np.all(np.isnan(th_all[:, i, :]), axis=0)
                th = th_all[:, i, cols]
            log_agent_style(rec, int(agent_id), str(kind), rank[str(kind)], 0 if th is None else th.shape[1])
            rank[str(kind)] += 1
            log_agent(rec, int(agent_id), t, x[:, i, :], err[:, i], th, Trail(), every)
    finally:
        close_recording(rec)


def record_command(args: argparse.Namespace) -> int:
    """``hetdat record DIR``: write ``DIR/recording.rrd`` from ``DIR/trajectory.npz``."""
    run_dir = Path(args.dir)
    src = run_dir / TRAJECTORY_NAME
    if not src.is_file():
        print(f"hetdat record: {src} not found; make one with `hetdat sim SCENARIO --out {run_dir}`", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        with np.load(src, allow_pickle=False) as data:
            arrays = {k: data[k] for k in ("t", "x", "r_avg", "ids", "kinds")}
            theta_hat = data["theta_hat"] if "theta_hat" in data.files else None
    except (OSError, ValueError, KeyError) as exc:
        print(f"hetdat record: {src}: not a trajectory file ({exc})", file=sys.stderr)
        return EXIT_BAD_INPUT
    x = arrays["x"]
    if x.ndim != 3 or arrays["t"].shape != x.shape[:1] or arrays["r_avg"].shape != (x.shape[0], x.shape[2]):
        print(f"hetdat record: {src}: t, x, r_avg have inconsistent shapes", file=sys.stderr)
        return EXIT_BAD_INPUT
    start = time.perf_counter()
    out = run_dir / RRD_NAME
    with atomic_path(out, share=True) as tmp:  # a result like the others: the umask says who may read it
        record_arrays(
            tmp, arrays["t"], x, arrays["r_avg"], arrays["ids"].tolist(), [str(k) for k in arrays["kinds"]], theta_hat
        )
    n_samples, n_agents = x.shape[:2]
    print(
        f"wrote {out} ({n_agents} agents, {n_samples} samples, {out.stat().st_size / 1e6:.1f} MB, "
        f"{time.perf_counter() - start:.1f} s); open it with `hetdat view {run_dir}`"
    )
    return 0
