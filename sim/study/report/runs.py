"""The runs and statistics a finding is drawn from: the runs at held values, seeds per cell, the map's data."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sim.study.dataset import Stat, Sweep, stat
from sim.study.grid import canon
from sim.study.report.text import DELAY_KEYS, EVERY_KEY, EVERY_S_KEY, LINKS_KEY, LOSS_KEY, NOISE_KEY, TRACK


def seeds_per_cell(sw: Sweep) -> str:
    """Seeds per cell: the folder's repeat, or the range of seeds over the cells of merged folders."""
    per_cell: dict[tuple[Any, ...], int] = {}
    for r in sw.rows:
        key = tuple(canon(r.get(k)) for k in sw.keys)
        per_cell[key] = per_cell.get(key, 0) + 1
    counts = sorted(set(per_cell.values()))
    if not counts:
        return str(sw.manifest.get("repeat", sw.manifest["identity"]["repeat"]))
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"


def combos(sw: Sweep, keys: Sequence[str]) -> list[tuple[Any, ...]]:
    """Every combination of the grid values of ``keys``, in grid order."""
    return list(itertools.product(*(sw.grid[k] for k in keys)))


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


LAW_KEY = "algorithm.adaptation"


def map_laws(sw: Sweep) -> list[Any]:
    """The adaptation laws the trade-off map is drawn for, one map each: every law swept, else the one run."""
    return list(sw.grid.get(LAW_KEY, [None])) or [None]


def map_data(sw: Sweep, law: Any = None) -> MapData | None:
    """The map's data at adaptation law ``law`` (the first swept if None).

    None if the sweep lacks both algorithms, a sensing key or a comm key.
    """
    sense_keys = [k for k in (NOISE_KEY, EVERY_KEY, EVERY_S_KEY) if k in sw.grid]
    comm_keys = [k for k in (sw.key(*DELAY_KEYS), LOSS_KEY) if k is not None and k in sw.grid]
    if sw.algorithms != [1, 2] or not sense_keys or not comm_keys:
        return None
    held = {**sw.held(sense_keys + comm_keys), **({LAW_KEY: law} if law is not None and LAW_KEY in sw.grid else {})}
    sense, comm = combos(sw, sense_keys), combos(sw, comm_keys)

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


def same_value(a: Any, b: Any) -> bool:
    """Whether two grid values are the same value (compared in canonical form, :func:`sim.study.grid.canon`)."""
    return canon(a) == canon(b)


def unread(key: str, algorithm: Any, value: Any = None) -> bool:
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


def rows_at(sw: Sweep, *helds: dict[str, Any]) -> list[dict[str, Any]]:
    """The runs at the values of any of ``helds``, each algorithm matched only on the keys it reads, each run once.

    An Algorithm 1 run stands for a row at every comm value (and an Algorithm 2 run for every
    sensing value): such rows are one run, counted once, and checked if any of its rows is.
    """
    out: list[dict[str, Any]] = []
    seen: dict[tuple[Any, ...], int] = {}
    for r in sw.rows:
        alg = r.get("algorithm")
        if not any(
            all(unread(k, alg, r.get(k)) or same_value(r.get(k), v) for k, v in h.items()) for h in helds or ({},)
        ):
            continue
        run = (alg, r.get("seed"), tuple(canon(r.get(k)) for k in sw.grid if not unread(k, alg, r.get(k))))
        if run not in seen:
            seen[run] = len(out)
            out.append(r)
        elif out[seen[run]].get("converged") is None and r.get("converged") is not None:
            out[seen[run]] = r  # the same run, checked in another row
    return out
