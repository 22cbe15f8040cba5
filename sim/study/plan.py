"""A sweep's plan: every run (cell and seed) loaded and validated, and its runs grouped into engine batches.

Cells whose scenarios may share one call of :func:`sim.engine.batch.simulate_batch`
(same agents' ids, kinds, plant models, graph, algorithm, options, dt, T, sampling:
what the engine's ``_check_compatible`` compares, :func:`batch_key`) are batched, at
most ``batch_size`` runs per batch; cells whose resolved scenarios are identical
(:func:`run_key`: Algorithm 1 does not read the comm channel, Algorithm 2 does not
read sensing, so a cell differing only in a channel the algorithm ignores is the
same run) are simulated once and reported in every cell they stand for.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.channel.streams import STREAM_VERSION
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario, from_dict
from sim.scenario.overrides import apply_override
from sim.study.grid import MISSING, SweepError, read_scenario, toml_value, union_values, value_or_default

SCHEMA = 1
# Runs per engine batch: the compiled engine runs a batch's variants one after the other, so a
# larger batch saves almost nothing (docs/decisions.md), while each batch is what progress,
# an interrupt and a resumed sweep count in.
DEFAULT_BATCH = 4
# What must match for a folder's runs to be runs of this sweep; the grid and repeat may grow.
CORE_IDENTITY = ("schema", "stream_version", "scenario_sha256", "sets", "networked")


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

    def raw_with_sets(self) -> dict[str, Any]:
        """The raw scenario with the sweep's ``--set`` items applied (no grid value)."""
        r = copy.deepcopy(dict(self.raw))
        for item in self.sets:
            apply_override(r, item)
        return r

    def base_value(self, key: str) -> Any:
        """The value of ``key`` in the scenario with the sweep's ``--set`` items: what a run not varying it has."""
        return value_or_default(self.raw_with_sets(), key)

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
        "stream_version": STREAM_VERSION,
        "scenario_sha256": hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest(),
        "sets": list(base_sets),
        "grid": {k: list(v) for k, v in merged.items()},
        "repeat": reps,
        "networked": networked,
    }
    return Plan(path, name, keys, {k: list(v) for k, v in merged.items()}, reps, base_sets, networked, cells, scns,
                raw, had_table, _jsonable(identity))  # fmt: skip


def widen(plan: Plan, old: Mapping[str, Any]) -> Plan:
    """``plan`` grown to hold the runs of ``old`` (an earlier identity of the same scenario and ``--set`` items).

    Each key's values are the old ones and the new ones (numbers sorted); a key the new sweep
    does not give keeps the folder's values; a new key adds the scenario's value, which the
    folder's runs have; repeat is the larger.

    Raises
    ------
    SweepError
        If a key one sweep varies is not set in the scenario, so the other's runs cannot be placed.
    """
    old_grid: dict[str, list[Any]] = dict(old.get("grid", {}))
    keys = [*old_grid, *(k for k in plan.grid if k not in old_grid)]
    grid: dict[str, list[Any]] = {}
    for k in keys:
        if k not in plan.grid:
            grid[k] = list(old_grid[k])  # a key not given again keeps the folder's values
            continue
        if k in old_grid:
            grid[k] = union_values(old_grid[k], plan.grid[k])
            continue
        base = plan.base_value(k)
        if base is MISSING:
            raise SweepError(
                f"--grid {k}: the runs already in the folder do not vary it and the scenario does not set it, so "
                f"they cannot be placed in the new grid; set {k} in the scenario (or --set it and --force), "
                "or use another --out"
            )
        grid[k] = union_values([base], plan.grid[k])
    repeat = max(int(old.get("repeat", 1)), plan.repeat)
    return make_plan(plan.scenario, plan.sets, grid, repeat, plan.networked)


def has_realtime(plan: Plan) -> bool:
    """Whether any run of ``plan`` is a realtime run (``run.mode = "realtime"``)."""
    return any(s.run.mode == "realtime" for s in plan.scenarios)


def twin_plan(plan: Plan) -> Plan:
    """The in-process sweep of ``plan``'s runs: the same scenario, ``--set`` items, grid and seeds, in the engine.

    The engine reads no ``run.mode``: each of its runs is ``hetdat sim`` of the networked run's cell.
    """
    return make_plan(plan.scenario, plan.sets, plan.grid, plan.repeat, networked=False)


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
        s.options.leak,
        s.run.dt,
        s.run.n_steps,
        s.run.sample_every,
        s.dim,
    )


def run_key(s: Scenario) -> tuple[Any, ...]:
    """Everything the engine reads of a scenario: two scenarios with the same key are the same run.

    The ``network`` table is not in it, only the links each agent resolved from it, on
    the one channel its algorithm reads (and, under ``run.converge``, which of its intervals
    were given in seconds).
    """
    if not s.run.converge:
        return (s.agents, s.edges, s.run, s.algorithm, s.options)
    # The reruns at dt / 2 and dt / 4 also read which intervals are durations: a one-step hold given
    # in seconds is the no-hold run at dt, and not at the finer steps.
    held = tuple(s.network.every_is_duration(lk.channel, lk.src, lk.dst) for lk in s.links())
    return (s.agents, s.edges, s.run, s.algorithm, s.options, s.period_in_s, held)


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
