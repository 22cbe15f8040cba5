"""``hetdat sweep``: a grid of experiments, batched, spread over processes or a Dask cluster, resumable.

A sweep is a scenario and a grid: every combination of the grid's values (a *cell*),
each run with ``repeat`` seeds (``run.seed`` + 0 .. repeat - 1). Grid keys are the
keys ``--set`` accepts, on the command line (``--grid network.comm.delay.value=0,0.005``)
or in the scenario file's ``[sweep]`` table::

    [sweep]
    repeat = 3
    grid = { "network.comm.delay.value" = [0, 0.005], "algorithm.id" = [1, 2] }

(``[sweep.grid]`` with dotted keys works too: nested tables are read down to the
first list.) A ``--grid`` key replaces the file's key of the same name, ``--repeat``
the file's ``repeat``. Every cell is loaded and validated before anything runs; a
bad key or value is one line, exit 2.

How it runs, in process: cells whose scenarios may share one call of
:func:`sim.engine.batch.simulate_batch` (same agents' ids, kinds, plant models, graph,
algorithm, options, dt, T, sampling: what the engine's ``_check_compatible``
compares) are batched, at most ``batch_size`` runs per batch; cells whose resolved
scenarios are identical (Algorithm 1 does not read the comm channel, Algorithm 2
does not read sensing, so a cell differing only in a channel the algorithm ignores
is the same run) are simulated once and reported in every cell they stand for.
The batches go to ``jobs`` processes, or to a Dask scheduler (``--cluster``).
``--networked`` runs each cell instead as a lockstep run of one OS process per agent
(:func:`sim.launch.launch`), one at a time, and checks it against its in-process twin.

The folder holds ``sweep.json`` (what was asked: scenario digest, grid, repeat,
``--set`` items; a different sweep in the same folder is refused unless
``--force``), ``results.json`` and ``results.csv`` (one row per cell and seed,
:data:`COLUMNS`), and ``cells.json`` and ``cells.csv`` (one row per cell: each
metric's mean and 95 % Student-t interval over its seeds). They are rewritten
atomically each time a batch finishes, so an interrupted sweep (Ctrl-C, SIGTERM)
loses only the batches in flight, and the same command resumes it.
"""

from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import io
import itertools
import json
import math
import multiprocessing
import os
import queue
import re
import shutil
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache, lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from agents.atomic import write_atomic
from agents.channel import CHANNELS
from sim.scenario.model import Scenario, ScenarioError, apply_override, from_dict, sweep_table

SCHEMA = 1
MANIFEST = "sweep.json"
RESULTS_JSON, RESULTS_CSV = "results.json", "results.csv"
CELLS_JSON, CELLS_CSV = "cells.json", "cells.csv"
DEFAULT_BATCH = 64
TWIN_TOL = 1e-9
CLUSTER_TIMEOUT_S = 20.0  # to reach a Dask scheduler
METRICS = (
    "tracking_error_max_tail",
    "tracking_error_rms_tail",
    "mean_error_max_tail",
    "consensus_error_max_tail",
    "settling_time",
    "diverged",
)
# The numeric metrics that cells.* aggregate (diverged is counted instead).
AGGREGATED = METRICS[:-1]
_COUNTS = ("links", "offered", "delivered", "lost", "duplicated", "discarded_old", "stale_intervals", "stale_s")
_DELAYS = ("mean", "p50", "p99", "max")
# Columns that depend on the machine, not on the model: left out when two sweeps are compared.
TIMING_COLUMNS = ("wall_time_s", "batch_wall_time_s", "batch_runs", "worker")


def _column_docs() -> dict[str, str]:
    docs = {
        "cell": "cell number: its place in the grid's product, keys in grid order, the last key fastest",
        "rep": "repeat index 0 .. repeat - 1",
        "<grid key>": "the cell's value of that grid key, as given (one column per key, named as the key)",
        "seed": "run.seed of this run: the cell's run.seed + rep",
        "engine": "in-process or networked",
        "algorithm": "1 (sensed positions) or 2 (communicated filter)",
        "mode": "paper, robust or custom",
        "eps": "boundary-layer width used (None for sgn)",
    }
    docs.update({m: f"summary.json metrics.{m}" for m in METRICS})
    docs.update(
        {
            "diverged_at": "time of the first diverged sample, s (None if it did not diverge)",
            "complete": "whether the run reached T",
            "steps_done": "Euler steps run",
        }
    )
    for ch in CHANNELS:
        for c in _COUNTS:
            docs[f"impairments.{ch}.{c}"] = f"summary.json impairments.{ch}.{c}, over all directed links"
        for d in _DELAYS:
            docs[f"impairments.{ch}.delay_s.{d}"] = f"summary.json impairments.{ch}.delay_s.{d} (s)"
    docs.update(
        {
            "sensing_msgs_per_agent_s": "measurements offered per agent per second: impairments.sensing.offered / (N T)"
            " (one per neighbour every `every` steps)",
            "sensing_bytes_per_agent_s": "0: sensing puts nothing on a wire",
            "comm_msgs_per_agent_s": "filter messages offered per agent per second: impairments.comm.offered / (N T)"
            " (one per neighbour per control update)",
            "comm_bytes_per_agent_s": "comm_msgs_per_agent_s times the mean msgpack payload of a filter message"
            " (agents.messages.encode_filter; transport framing not counted)",
            "net_msgs_per_agent_s": "networked runs: messages the agents sent per agent per second, as counted",
            "net_bytes_per_agent_s": "networked runs: payload bytes the agents sent per agent per second, as counted",
            "twin_max_abs_diff": "networked runs: largest |x| difference from the in-process twin",
            "wall_time_s": "this run's share of its batch's wall time (batch wall time / runs in the batch), s",
            "batch_wall_time_s": "wall time of the engine batch (or networked run) that produced the row, s",
            "batch_runs": "distinct runs simulated in that batch",
            "worker": "process (host:pid) that ran the batch",
        }
    )
    return docs


COLUMNS = _column_docs()


class SweepError(ScenarioError):
    """A sweep that cannot run; one line, exit 2 (the CLI treats it as bad input)."""


# --------------------------------------------------------------------------- grid
def split_values(text: str) -> list[str]:
    """Split ``v1,v2,...`` on the commas outside brackets, braces and quotes (a value may be a TOML array)."""
    out, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return [v.strip() for v in out]


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML, and a bare word as a string (as :func:`sim.scenario.model.apply_override` reads it)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def toml_value(v: Any) -> str:
    """``v`` as a TOML value, so that ``parse_value(toml_value(v)) == v``."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise SweepError(f"grid: cannot write {v!r} ({type(v).__name__}) as a scenario value")


def parse_grid_args(items: Sequence[str]) -> dict[str, list[Any]]:
    """``--grid KEY=V1,V2,...`` items to ``{key: [values]}``, in the order given."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise SweepError(f"--grid {item!r}: expected KEY=V1,V2,..., e.g. --grid network.comm.loss.p=0,0.1,0.3")
        if key in grid:
            raise SweepError(f"--grid {key}: given twice; give all its values in one --grid")
        parts = split_values(text)
        if any(p == "" for p in parts):
            raise SweepError(f"--grid {item!r}: an empty value; give values separated by commas")
        grid[key] = [parse_value(p) for p in parts]
    return grid


def read_scenario(path: str | Path) -> tuple[dict[str, Any], dict[str, list[Any]], int | None, bool]:
    """The scenario file without its ``[sweep]`` table; the table's grid, repeat (None if not given), presence."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as exc:
        raise SweepError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    had = "sweep" in raw
    grid, repeat = sweep_table(raw.pop("sweep", {}))
    return raw, grid, repeat, had


# --------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class Cell:
    """One run of a sweep: a cell of the grid and one of its seeds.

    Attributes
    ----------
    cell : int
        Place in the grid's product.
    rep : int
        Repeat index.
    values : tuple
        The cell's value of each grid key.
    seed : int
    overrides : tuple of str
        ``--set`` items that make this run from the scenario file: the sweep's
        ``--set`` items, then the grid values, then ``run.seed``.
    """

    cell: int
    rep: int
    values: tuple[Any, ...]
    seed: int
    overrides: tuple[str, ...]

    @property
    def key(self) -> tuple[int, int]:
        """``(cell, rep)``: what identifies the run in the results."""
        return self.cell, self.rep


@dataclass
class Plan:
    """A validated sweep: every run's cell and resolved scenario, and the sweep's identity."""

    scenario: Path
    name: str
    keys: tuple[str, ...]
    grid: dict[str, list[Any]]
    repeat: int
    sets: tuple[str, ...]
    networked: bool
    cells: list[Cell]
    scenarios: list[Scenario]
    raw: dict[str, Any]
    had_sweep_table: bool
    identity: dict[str, Any] = field(default_factory=dict)

    def describe(self, cell: Cell) -> str:
        """``key=value ...  seed N``, for progress lines and errors."""
        parts = [f"{k}={_short(v)}" for k, v in zip(self.keys, cell.values, strict=True)]
        return " ".join(parts + [f"seed={cell.seed}"])


def _short(v: Any) -> str:
    s = toml_value(v) if not isinstance(v, str) else v
    return s if len(s) <= 40 else s[:37] + "..."


def _load_raw(raw: Mapping[str, Any], items: Iterable[str], name: str, base_dir: Path) -> Scenario:
    r = copy.deepcopy(dict(raw))
    for item in items:
        apply_override(r, item)
    return from_dict(r, default_name=name, base_dir=base_dir)


def make_plan(
    scenario: str | Path,
    sets: Sequence[str] = (),
    grid: Mapping[str, list[Any]] | None = None,
    repeat: int | None = None,
    networked: bool = False,
) -> Plan:
    """Read the scenario and its ``[sweep]`` table, merge the command line's grid, load and validate every run.

    Parameters
    ----------
    scenario : str or Path
    sets : sequence of str
        ``--set`` items applied to every run, before the grid's values.
    grid : mapping, optional
        ``{key: [values]}`` from ``--grid``; a key replaces the file's key of that name.
    repeat : int, optional
        Seeds per cell (default: the file's ``repeat``, else 1).
    networked : bool
        Whether the runs will be networked (part of the sweep's identity).

    Raises
    ------
    SweepError
        One line naming the key, the value and what is wrong.
    """
    path = Path(scenario)
    raw, file_grid, file_repeat, had_table = read_scenario(path)
    merged = dict(file_grid)
    merged.update(grid or {})
    reps = repeat if repeat is not None else (file_repeat if file_repeat is not None else 1)
    if reps < 1:
        raise SweepError(f"--repeat: must be >= 1 seed per cell, got {reps}")
    base_dir = path.parent
    name = raw.get("name", path.stem) if isinstance(raw.get("name", path.stem), str) else path.stem
    keys = tuple(merged)
    # Each value alone first, so the error names the one that is wrong.
    base_sets = tuple(sets)
    try:
        _load_raw(raw, base_sets, path.stem, base_dir)
    except ScenarioError as exc:
        raise SweepError(f"{path}: {exc}") from None
    texts = {k: [toml_value(v) for v in vs] for k, vs in merged.items()}
    for k in keys:
        for text in texts[k]:
            try:
                _load_raw(raw, (*base_sets, f"{k}={text}"), path.stem, base_dir)
            except ScenarioError as exc:
                raise SweepError(f"--grid {k}={text}: {exc}") from None
    cells: list[Cell] = []
    scns: list[Scenario] = []
    for n, combo in enumerate(itertools.product(*(range(len(merged[k])) for k in keys))):
        items = (*base_sets, *(f"{k}={texts[k][i]}" for k, i in zip(keys, combo, strict=True)))
        values = tuple(merged[k][i] for k, i in zip(keys, combo, strict=True))
        try:
            first = _load_raw(raw, items, path.stem, base_dir)
        except ScenarioError as exc:
            raise SweepError(f"grid cell {n} ({' '.join(items[len(base_sets) :])}): {exc}") from None
        for rep in range(reps):
            seed = first.run.seed + rep
            run_items = (*items, f"run.seed={seed}")
            # rep 0's explicit seed is the one the cell already has: the same scenario
            scn = first if rep == 0 else _load_raw(raw, run_items, path.stem, base_dir)
            cells.append(Cell(n, rep, values, seed, run_items))
            scns.append(scn)
    identity = {
        "schema": SCHEMA,
        "scenario_sha256": hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest(),
        "sets": list(base_sets),
        "grid": {k: list(v) for k, v in merged.items()},
        "repeat": reps,
        "networked": networked,
    }
    return Plan(path, name, keys, {k: list(v) for k, v in merged.items()}, reps, base_sets, networked, cells, scns,
                raw, had_table, _jsonable(identity))  # fmt: skip


def _jsonable(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples become lists), so identities compare equal after a round trip."""
    return json.loads(json.dumps(obj))


# --------------------------------------------------------------------------- batches
def batch_key(s: Scenario) -> tuple[Any, ...]:
    """What :func:`sim.engine.batch.simulate_batch` needs equal across a batch (its ``_check_compatible``)."""
    return (
        s.ids,
        tuple(a.kind for a in s.agents),
        tuple(type(a.plant).__name__ for a in s.agents),
        s.edges,
        s.algorithm,
        s.options.sign,
        s.options.coupling,
        s.options.eps,
        s.run.dt,
        s.run.n_steps,
        s.run.sample_every,
        s.dim,
    )


def run_key(s: Scenario) -> tuple[Any, ...]:
    """Everything the engine reads of a scenario: two scenarios with the same key are the same run.

    The ``network`` table is not in it, only the links each agent resolved from it, on
    the one channel its algorithm reads.
    """
    return (s.agents, s.edges, s.run, s.algorithm, s.options)


@dataclass
class Task:
    """One engine batch: distinct variants, and for each run of the sweep the variant that stands for it."""

    variants: list[Scenario]
    runs: list[tuple[int, Cell, Scenario]]


def make_tasks(
    cells: Sequence[Cell], scns: Sequence[Scenario], batch_size: int = DEFAULT_BATCH, jobs: int = 1, dedup: bool = True
) -> list[Task]:
    """Group runs into engine batches of at most ``batch_size`` distinct variants, the largest first.

    A group is split further while there are fewer batches than ``jobs``, so every
    process has work; identical runs are simulated once (unless ``dedup`` is False).
    """
    groups: dict[tuple[Any, ...], dict[Any, list[tuple[Cell, Scenario]]]] = {}
    for n, (c, s) in enumerate(zip(cells, scns, strict=True)):
        variants = groups.setdefault(batch_key(s), {})
        variants.setdefault(run_key(s) if dedup else n, []).append((c, s))
    chunks: list[list[list[tuple[Cell, Scenario]]]] = []
    for variants in groups.values():
        vs = list(variants.values())
        chunks += [vs[i : i + batch_size] for i in range(0, len(vs), batch_size)]
    while chunks and len(chunks) < jobs:
        chunks.sort(key=len)
        big = chunks[-1]
        if len(big) < 2:
            break
        chunks[-1:] = [big[: len(big) // 2], big[len(big) // 2 :]]
    chunks.sort(key=len, reverse=True)
    tasks = []
    for chunk in chunks:
        variants_l = [members[0][1] for members in chunk]
        runs = [(b, c, s) for b, members in enumerate(chunk) for c, s in members]
        tasks.append(Task(variants_l, runs))
    return tasks


def run_task(task: Task, stop: threading.Event | None = None) -> list[dict[str, Any]] | None:
    """Simulate one batch; the rows of every run it stands for (None if ``stop`` ended it early)."""
    from sim.engine.batch import simulate_batch
    from sim.results.outputs import summary

    res = simulate_batch(task.variants, stop=stop)
    if not res.complete:
        return None
    worker = f"{os.uname().nodename}:{os.getpid()}"
    share = res.wall_time_s / len(task.variants)
    rows = []
    for b, cell, scn in task.runs:
        summ = summary(scn, res.variant(b), {"engine": "in-process"})
        row = summary_row(cell, scn, summ)
        row.update(wall_time_s=share, batch_wall_time_s=res.wall_time_s, batch_runs=len(task.variants), worker=worker)
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- rows
@lru_cache(maxsize=64)
def _filter_bytes(ids: tuple[int, ...], dim: int, n_steps: int) -> float:
    from agents.messages import encode_filter

    zeros = [0.0] * dim
    # msgpack writes a non-negative integer in 1, 2, 3, 5 or 9 bytes by magnitude, so the
    # step field's size changes only at these bounds; floats are always 9 bytes.
    bounds = (0, 128, 256, 1 << 16, 1 << 32, 1 << 64)
    total = 0.0
    for lo, hi in itertools.pairwise(bounds):
        count = max(0, min(hi, n_steps) - lo)
        total += count * len(encode_filter(0, lo, 0.0, zeros, zeros, 0.0))
    step_mean = total / max(1, n_steps)
    base = len(encode_filter(0, 0, 0.0, zeros, zeros, 0.0))
    id_extra = sum(len(encode_filter(i, 0, 0.0, zeros, zeros, 0.0)) - base for i in ids) / len(ids)
    return step_mean + id_extra


def filter_message_bytes(scn: Scenario) -> float:
    """Mean msgpack payload of one Algorithm 2 filter message of this scenario, bytes (over senders and steps)."""
    return _filter_bytes(scn.ids, scn.dim, scn.run.n_steps)


def columns(keys: Sequence[str]) -> list[str]:
    """The results' columns, in order, for grid keys ``keys``."""
    head = ["cell", "rep", *keys, "seed"]
    return head + [c for c in COLUMNS if c not in ("cell", "rep", "<grid key>", "seed")]


def summary_row(cell: Cell, scn: Scenario, summ: Mapping[str, Any]) -> dict[str, Any]:
    """The results row of one run from its ``summary.json`` dictionary (grid columns filled by the caller)."""
    row: dict[str, Any] = {"cell": cell.cell, "rep": cell.rep, "seed": cell.seed}
    row["_values"] = list(cell.values)
    row["engine"] = summ.get("engine", "in-process")
    row["algorithm"] = summ["algorithm"]
    row["mode"] = summ["mode"]
    row["eps"] = summ["options"]["eps"]
    for m in METRICS:
        row[m] = summ["metrics"][m]
    row["diverged_at"] = summ["diverged_at"]
    row["complete"] = summ["complete"]
    row["steps_done"] = summ["steps_done"]
    imp = summ["impairments"]
    for ch in CHANNELS:
        for c in _COUNTS:
            row[f"impairments.{ch}.{c}"] = imp[ch][c]
        for d in _DELAYS:
            row[f"impairments.{ch}.delay_s.{d}"] = imp[ch]["delay_s"][d]
    n, t_run = len(scn.agents), summ["steps_done"] * scn.run.dt
    per = (lambda v: v / (n * t_run)) if t_run > 0 else (lambda v: None)
    row["sensing_msgs_per_agent_s"] = per(imp["sensing"]["offered"])
    row["sensing_bytes_per_agent_s"] = 0.0
    comm = per(imp["comm"]["offered"])
    row["comm_msgs_per_agent_s"] = comm
    row["comm_bytes_per_agent_s"] = None if comm is None else comm * filter_message_bytes(scn)
    net = summ.get("network")
    if net is not None and t_run > 0:
        row["net_msgs_per_agent_s"] = net.get("messages_sent", 0) / (n * t_run)
        row["net_bytes_per_agent_s"] = net.get("bytes_sent", 0) / (n * t_run)
    else:
        row["net_msgs_per_agent_s"] = row["net_bytes_per_agent_s"] = None
    row["twin_max_abs_diff"] = None
    return row


def _finish_row(row: dict[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    """Put the grid values under their keys and the columns in order."""
    values = row.pop("_values")
    full = {**row, **dict(zip(keys, values, strict=True))}
    return {c: full.get(c) for c in columns(keys)}


# --------------------------------------------------------------------------- statistics
@cache
def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom.

    Bisection on the CDF, the density integrated by Simpson's rule on 4,001 points;
    accurate to about 1e-9, which is far below any interval it sets.
    """
    if df < 1:
        raise ValueError(f"df: must be >= 1, got {df}")
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)

    def cdf_above_half(x: float) -> float:
        t = np.linspace(0.0, x, 4001)
        f = c * (1 + t * t / df) ** (-(df + 1) / 2)
        h = x / 4000
        return float(h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum()))

    lo, hi = 0.0, 1.0
    while cdf_above_half(hi) < 0.475:
        hi *= 2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf_above_half(mid) < 0.475 else (lo, mid)
    return 0.5 * (lo + hi)


def mean_ci(values: Sequence[float | None]) -> tuple[float | None, float | None]:
    """Mean and 95 % Student-t half-width of ``values``; (None, None) if any is None, half-width None if n < 2."""
    if not values or any(v is None for v in values):
        return None, None
    a = np.array(values, dtype=float)
    mean = float(a.mean())
    if len(a) < 2:
        return mean, None
    return mean, float(t_quantile_975(len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))


def aggregate(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> list[dict[str, Any]]:
    """One row per cell: its grid values, ``n`` seeds, each metric's mean and 95 % half-width, diverged runs."""
    by_cell: dict[int, list[Mapping[str, Any]]] = {}
    for r in rows:
        by_cell.setdefault(r["cell"], []).append(r)
    out = []
    for cell in sorted(by_cell):
        rs = sorted(by_cell[cell], key=lambda r: r["rep"])
        agg: dict[str, Any] = {"cell": cell, **{k: rs[0][k] for k in keys}, "algorithm": rs[0]["algorithm"]}
        agg["n"] = len(rs)
        agg["diverged_runs"] = sum(bool(r["diverged"]) for r in rs)
        for m in (*AGGREGATED, "sensing_msgs_per_agent_s", "comm_msgs_per_agent_s", "comm_bytes_per_agent_s"):
            agg[f"{m}.mean"], agg[f"{m}.ci95"] = mean_ci([r[m] for r in rs])
        out.append(agg)
    return out


# --------------------------------------------------------------------------- files
def _csv_cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, list | dict):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v)
    return v


def _write_atomic(path: Path, text: str) -> None:
    # results are for anyone who may read the folder
    write_atomic(path, text, share=True)


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]], cols: Sequence[str]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        w.writerow([_csv_cell(r.get(c)) for c in cols])
    _write_atomic(path, buf.getvalue())


def _write_json(path: Path, obj: Any, compact: bool = False) -> None:
    # results are compact (a third of the size); the manifest is for reading
    text = json.dumps(obj, separators=(",", ":")) if compact else json.dumps(obj, indent=1)
    _write_atomic(path, text + "\n")


class Store:
    """The results of a sweep folder: rows by ``(cell, rep)``, each kept once, rewritten atomically on every add.

    ``results.json`` is written first and is what a resumed sweep reads, so a stop
    between the two replacements leaves at worst a ``results.csv`` one batch behind,
    which the next write brings level.
    """

    def __init__(self, out: Path, keys: Sequence[str]) -> None:
        self.out = out
        self.keys = tuple(keys)
        self.rows: dict[tuple[int, int], dict[str, Any]] = {}
        path = out / RESULTS_JSON
        if path.exists():
            try:
                for r in read_results(out):
                    self.rows[(int(r["cell"]), int(r["rep"]))] = r
            except (ValueError, KeyError, TypeError) as exc:
                raise SweepError(f"{path}: unreadable results ({exc}); use --force to start the sweep over") from None

    def add(self, rows: Iterable[dict[str, Any]]) -> int:
        """Add finished runs' rows (those already present are ignored); write; return how many were new."""
        new = 0
        for r in rows:
            row = _finish_row(r, self.keys) if "_values" in r else r
            k = (int(row["cell"]), int(row["rep"]))
            if k not in self.rows:
                self.rows[k] = row
                new += 1
        if new:
            self.write()
        return new

    def sorted_rows(self) -> list[dict[str, Any]]:
        """Rows in (cell, rep) order."""
        return [self.rows[k] for k in sorted(self.rows)]

    def write(self) -> None:
        """Rewrite results.json, results.csv, cells.json and cells.csv atomically."""
        rows = self.sorted_rows()
        cols = columns(self.keys)
        data = [[r.get(c) for c in cols] for r in rows]
        _write_json(self.out / RESULTS_JSON, {"schema": SCHEMA, "columns": cols, "data": data}, compact=True)
        _write_csv(self.out / RESULTS_CSV, rows, cols)
        cells = aggregate(rows, self.keys)
        _write_json(self.out / CELLS_JSON, {"schema": SCHEMA, "cells": cells}, compact=True)
        _write_csv(self.out / CELLS_CSV, cells, list(cells[0]) if cells else ["cell"])


def read_results(out: str | Path) -> list[dict[str, Any]]:
    """The rows of ``out/results.json`` as dictionaries.

    The file is ``{"schema", "columns", "data"}``, one list of values per row in the
    order of ``columns`` (pandas reads it with ``pd.read_json(path, orient="split")``):
    a third of the size of one dictionary per row.
    """
    obj = json.loads((Path(out) / RESULTS_JSON).read_text())
    cols = obj["columns"]
    return [dict(zip(cols, vals, strict=True)) for vals in obj["data"]]


def prepare_folder(out: Path, plan: Plan, force: bool) -> None:
    """Create ``out`` with its manifest, or check that it holds this very sweep; ``force`` starts it over."""
    manifest = out / MANIFEST
    if manifest.exists() and not force:
        try:
            old = json.loads(manifest.read_text())
        except ValueError:
            raise SweepError(f"{manifest}: unreadable; use --force to start the sweep over") from None
        old_id = old.get("identity", {})
        if old_id != plan.identity:
            what = [k for k in plan.identity if old_id.get(k) != plan.identity[k]]
            names = {"scenario_sha256": "scenario", "sets": "--set items", "networked": "--networked"}
            diff = ", ".join(names.get(k, k) for k in what) or "format"
            raise SweepError(
                f"{out}: holds another sweep (its {diff} differs); use --force to start it over, or another --out"
            )
        _write_json(manifest, _manifest(plan))  # the same sweep: only the descriptive fields may be refreshed
        return
    if not manifest.exists() and (out / RESULTS_JSON).exists() and not force:
        raise SweepError(f"{out}: has results but no {MANIFEST}; use --force to start over, or another --out")
    if force:
        for name in (RESULTS_JSON, RESULTS_CSV, CELLS_JSON, CELLS_CSV, MANIFEST):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "cells", ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    _write_json(manifest, _manifest(plan))


def _manifest(plan: Plan) -> dict[str, Any]:
    """``sweep.json``: the identity that must match to resume, and what describes the sweep to a reader."""
    s = plan.scenarios[0]
    varied = {k: sorted({getattr(x.run, k) for x in plan.scenarios}) for k in ("T", "dt", "tail_from")}
    return {
        "identity": plan.identity,
        "scenario": str(plan.scenario),
        "name": plan.name,
        "keys": list(plan.keys),
        "runs": len(plan.cells),
        "cells": len(plan.cells) // plan.repeat,
        "repeat": plan.repeat,
        "n_agents": len(s.agents),
        "kinds": [a.kind for a in s.agents],
        "edges": [list(e) for e in s.edges],
        # run.T, dt and tail_from of the runs: one value each unless a grid key changes them
        "run": {k: v[0] if len(v) == 1 else v for k, v in varied.items()},
        "columns": COLUMNS,
    }


# --------------------------------------------------------------------------- progress
class Progress:
    """A tqdm bar on a terminal; plain lines (tqdm's own meter text) when stderr is not one."""

    def __init__(self, total: int, initial: int, label: str, stream: Any = None) -> None:
        from tqdm import tqdm

        self.stream = stream or sys.stderr
        self.total, self.n, self.initial = total, initial, initial
        self.start = time.perf_counter()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._tqdm = tqdm
        self.bar = (
            tqdm(total=total, initial=initial, desc=label, unit="run", file=self.stream, dynamic_ncols=True)
            if self.tty
            else None
        )
        if not self.tty:
            print(f"{label}: {initial}/{total} runs done, {total - initial} to go", file=self.stream, flush=True)

    def update(self, n: int, current: str) -> None:
        """``n`` more runs done; ``current`` names the latest."""
        self.n += n
        if self.bar is not None:
            self.bar.set_postfix_str("last: " + current[:60], refresh=False)
            self.bar.update(n)
            return
        elapsed = time.perf_counter() - self.start
        rate = (self.n - self.initial) / elapsed if elapsed > 0 else None
        meter = self._tqdm.format_meter(self.n, self.total, elapsed, rate=rate, unit="run")
        print(f"{meter} last: {current}", file=self.stream, flush=True)

    def close(self) -> None:
        """End the bar."""
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- executors
def _worker_init() -> None:  # pragma: no cover - runs in the pool's processes
    # The parent decides what a Ctrl-C means (write what finished, stop the pool);
    # a worker must not die of the terminal's SIGINT on its own, nor outlive the parent.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class _Interrupted(Exception):
    pass


def _drain(
    n_tasks: int,
    q: queue.Queue,
    stop: threading.Event,
    on_rows: Callable[[list[dict[str, Any]]], None],
    resolve: Callable[[Any], Any] | None = None,
) -> None:
    """Take finished batches off ``q`` until all ``n_tasks`` are in, or ``stop`` is set."""
    done = 0
    while done < n_tasks:
        if stop.is_set():
            raise _Interrupted
        try:
            _, payload = q.get(timeout=0.1)
        except queue.Empty:
            continue
        if resolve is not None:
            payload = resolve(payload)  # raises the task's exception, if it had one
        if isinstance(payload, BaseException):
            raise payload
        done += 1
        on_rows(payload)


def _run_local(
    tasks: list[Task], jobs: int, stop: threading.Event, on_rows: Callable[[list[dict[str, Any]]], None]
) -> None:
    if jobs <= 1 or len(tasks) <= 1:
        for task in tasks:
            rows = run_task(task, stop)
            if rows is None or stop.is_set():
                raise _Interrupted
            on_rows(rows)
        return
    # spawn, not fork: the parent may have threads (tqdm's monitor, a Dask client), and
    # a forked copy of a threaded process can deadlock.
    ctx = multiprocessing.get_context("spawn")
    q: queue.Queue = queue.Queue()
    pool = ctx.Pool(min(jobs, len(tasks)), initializer=_worker_init)
    try:
        for i, task in enumerate(tasks):
            pool.apply_async(
                run_task, (task,), callback=lambda r, i=i: q.put((i, r)), error_callback=lambda e, i=i: q.put((i, e))
            )
        pool.close()
        _drain(len(tasks), q, stop, on_rows)
    finally:
        pool.terminate()  # the batches in flight, if any, are lost: they were never written
        pool.join()


def _run_cluster(
    tasks: list[Task], address: str, stop: threading.Event, on_rows: Callable[[list[dict[str, Any]]], None]
) -> None:
    try:
        from distributed import Client
    except ImportError:
        raise SweepError(
            "--cluster: needs Dask's distributed scheduler client; pip install 'hetdat[cluster]'"
        ) from None
    try:
        client = Client(address, timeout=CLUSTER_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"--cluster {address}: cannot reach the Dask scheduler ({exc})") from None
    q: queue.Queue = queue.Queue()
    try:
        futures = [client.submit(run_task, t, pure=False) for t in tasks]
        for i, fut in enumerate(futures):
            # Dask runs done-callbacks in a thread of its own: hand the future to the main
            # thread, which fetches the rows (or the task's exception) with the client.
            fut.add_done_callback(lambda f, i=i: q.put((i, f)))
        try:
            _drain(len(tasks), q, stop, on_rows, resolve=lambda f: f.result())
        finally:
            if stop.is_set():
                client.cancel(futures)
    finally:
        client.close()


def _run_networked(
    plan: Plan,
    todo: list[int],
    out: Path,
    stop: threading.Event,
    on_rows: Callable[[list[dict[str, Any]]], None],
) -> None:
    from sim.engine.batch import simulate
    from sim.net.launch import launch

    scenario_file = _plain_scenario_file(plan, out)
    for n in todo:
        cell, scn = plan.cells[n], plan.scenarios[n]
        if scn.run.mode != "lockstep":
            raise SweepError(
                f"--networked: cell {cell.cell} has run.mode = {scn.run.mode!r}; only lockstep runs have an exact "
                "in-process twin (--set run.mode=lockstep)"
            )
        cdir = out / "cells" / f"{cell.cell:05d}-{cell.rep}"
        t0 = time.perf_counter()
        summ = launch(
            scenario_file,
            list(cell.overrides),
            out=cdir,
            topology="router",
            record=False,
            figure=False,
            stop=stop,
            log=lambda msg: None,
        )
        wall = time.perf_counter() - t0
        if stop.is_set() or not summ.get("complete", False):
            raise _Interrupted
        twin = simulate(scn)
        with np.load(cdir / "trajectory.npz") as z:
            xn = z["x"]
        diff = _max_abs_diff(xn, twin.x)
        row = summary_row(cell, scn, {**summ, "engine": "networked"})
        row.update(
            twin_max_abs_diff=diff, wall_time_s=wall, batch_wall_time_s=wall, batch_runs=1,
            worker=f"{os.uname().nodename}:{os.getpid()}",
        )  # fmt: skip
        on_rows([row])


def _max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b|, NaN where exactly one is NaN counting as infinite; inf if the shapes differ."""
    if a.shape != b.shape:
        return math.inf
    both = np.isnan(a) & np.isnan(b)
    d = np.where(both, 0.0, np.abs(a - b))
    return float(np.nan_to_num(d, nan=math.inf).max()) if d.size else 0.0


_SWEEP_HEADER = re.compile(r"^\s*\[\s*sweep\s*(\.|\])")
_HEADER = re.compile(r"^\s*\[")


def _plain_scenario_file(plan: Plan, out: Path) -> Path:
    """A scenario file the agents can load: the original, or (if it has a [sweep] table) a copy without it.

    The copy drops the lines of the ``[sweep]`` tables and is checked to parse to the
    same scenario; relative file names in it would then point into ``out``, so a
    scenario that names files must keep its grid on the command line instead.
    """
    if not plan.had_sweep_table:
        return plan.scenario
    keep, skipping = [], False
    for line in plan.scenario.read_text().splitlines():
        if _HEADER.match(line):
            skipping = bool(_SWEEP_HEADER.match(line))
        if not skipping:
            keep.append(line)
    text = "\n".join(keep) + "\n"
    try:
        same = tomllib.loads(text) == plan.raw
    except tomllib.TOMLDecodeError:
        same = False
    if not same:
        raise SweepError(
            f"--networked: cannot separate the [sweep] table of {plan.scenario} from the scenario (is it an inline "
            "table before the others?); give the grid with --grid instead"
        )
    if '"file"' in json.dumps(plan.raw) or "'file'" in repr(plan.raw):
        raise SweepError(
            f"--networked: {plan.scenario} names a file relative to its folder and has a [sweep] table; "
            "give the grid with --grid instead"
        )
    path = out / "scenario.toml"
    _write_atomic(path, text)
    return path


# --------------------------------------------------------------------------- the sweep
@dataclass
class Outcome:
    """What a sweep did: rows now in the folder, runs added by this call, whether it was interrupted."""

    out: Path
    total: int
    done_before: int
    added: int
    interrupted: bool
    wall_s: float
    tasks: int
    distinct_runs: int
    rows: list[dict[str, Any]]


def run_sweep(
    plan: Plan,
    out: str | Path,
    jobs: int | None = None,
    cluster: str | None = None,
    batch_size: int = DEFAULT_BATCH,
    force: bool = False,
    stop: threading.Event | None = None,
    progress: bool = True,
    stream: Any = None,
    dedup: bool = True,
) -> Outcome:
    """Run the runs of ``plan`` not yet in ``out``; write the results as batches finish.

    Parameters
    ----------
    plan : Plan
    out : str or Path
    jobs : int, optional
        Processes for the in-process batches (default: all cores).
    cluster : str, optional
        Address of a Dask scheduler (``tcp://host:8786``) to send the batches to instead.
    batch_size : int
        Distinct runs per engine batch, at most.
    force : bool
        Start a folder holding another sweep over.
    stop : threading.Event, optional
        Set to end the sweep: the batches in flight are dropped, the rest is kept.
    progress : bool
        Show progress on ``stream`` (stderr).
    dedup : bool
        Simulate identical runs once (the benchmark turns it off to time every cell).
    """
    start = time.perf_counter()
    out = Path(out)
    stop = stop or threading.Event()
    if batch_size < 1:
        raise SweepError(f"--batch-size: must be >= 1, got {batch_size}")
    n_jobs = (os.cpu_count() or 1) if jobs is None else jobs
    if n_jobs < 1:
        raise SweepError(f"--jobs: must be >= 1, got {jobs}")
    prepare_folder(out, plan, force)
    store = Store(out, plan.keys)
    wanted = {c.key for c in plan.cells}
    stray = set(store.rows) - wanted
    if stray:
        raise SweepError(f"{out}: {len(stray)} rows are not runs of this sweep; use --force to start it over")
    todo = [n for n, c in enumerate(plan.cells) if c.key not in store.rows]
    done_before = len(plan.cells) - len(todo)
    bar = Progress(len(plan.cells), done_before, f"sweep {plan.name}", stream) if progress and todo else None
    added = 0
    by_key = {c.key: c for c in plan.cells}

    def on_rows(rows: list[dict[str, Any]]) -> None:
        nonlocal added
        n = store.add(rows)
        added += n
        if bar is not None:
            last = rows[-1]
            bar.update(n, plan.describe(by_key[(last["cell"], last["rep"])]))

    interrupted = False
    tasks: list[Task] = []
    distinct = 0
    try:
        if plan.networked:
            distinct = len(todo)
            _run_networked(plan, todo, out, stop, on_rows)
        else:
            tasks = make_tasks([plan.cells[n] for n in todo], [plan.scenarios[n] for n in todo], batch_size,
                               1 if cluster else n_jobs, dedup)  # fmt: skip
            distinct = sum(len(t.variants) for t in tasks)
            if cluster:
                _run_cluster(tasks, cluster, stop, on_rows)
            else:
                _run_local(tasks, n_jobs, stop, on_rows)
    except (_Interrupted, KeyboardInterrupt):
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    if not (out / RESULTS_JSON).exists():
        store.write()  # an empty sweep folder still has its (empty) result files
    return Outcome(out, len(plan.cells), done_before, added, interrupted, time.perf_counter() - start,
                   len(tasks), distinct, store.sorted_rows())  # fmt: skip


def sweep_command(args: argparse.Namespace) -> int:
    """``hetdat sweep``: run (or resume) a grid of experiments; exit 130/143 when stopped by SIGINT/SIGTERM."""
    grid = parse_grid_args(args.grid)
    plan = make_plan(args.scenario, args.overrides, grid, args.repeat, args.networked)
    out = Path(args.out) if args.out else Path("out") / f"{plan.name}-sweep"
    if args.networked and args.cluster:
        raise SweepError("--networked and --cluster: choose one (networked runs are started from this machine)")
    stop = threading.Event()
    got: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        got.append(signum)
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        res = run_sweep(plan, out, args.jobs, args.cluster, args.batch_size, args.force, stop)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    have = len(res.rows)
    if res.interrupted:
        print(
            f"hetdat sweep: stopped; {have} of {res.total} runs are in {out}/results.csv. "
            "Run the same command again to finish the rest.",
            file=sys.stderr,
        )
        return 128 + (got[0] if got else signal.SIGINT)
    print(
        f"hetdat sweep: {have} of {res.total} runs in {out}/results.csv, results.json, cells.csv "
        f"({res.added} run now, {res.done_before} before; {res.distinct_runs} simulated in {res.tasks} batches; "
        f"{res.wall_s:.1f} s)",
        file=sys.stderr,
    )
    if plan.networked:
        bad = [r for r in res.rows if r["twin_max_abs_diff"] is None or not r["twin_max_abs_diff"] <= TWIN_TOL]
        if bad:
            worst = max((r["twin_max_abs_diff"] or math.inf) for r in bad)
            print(
                f"hetdat sweep: {len(bad)} networked runs differ from their in-process twins by more than "
                f"{TWIN_TOL:g} (largest {worst:.3g}); see twin_max_abs_diff in results.csv",
                file=sys.stderr,
            )
            return 1
    return 0


__all__ = [
    "COLUMNS",
    "Cell",
    "Plan",
    "Store",
    "SweepError",
    "Task",
    "aggregate",
    "batch_key",
    "columns",
    "filter_message_bytes",
    "make_plan",
    "make_tasks",
    "mean_ci",
    "parse_grid_args",
    "read_results",
    "read_scenario",
    "run_key",
    "run_sweep",
    "run_task",
    "summary_row",
    "sweep_command",
    "t_quantile_975",
    "toml_value",
]
