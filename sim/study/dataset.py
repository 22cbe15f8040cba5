"""What a report reads: sweep folders, merged into one data set when they are runs of one scenario.

Folders are merged when their scenario (its digest), ``--set`` items (bar
``--converge``'s, which only add a check) and ``--networked`` are the same: they then
differ only in grid values and seeds, and
their rows are points of one grid. A key one folder varies and another does not
takes, in the other, the value its scenario has (``sweep.json``'s
``scenario_raw``, or where the scenario does not set it the value a run then has:
:func:`sim.study.grid.value_or_default`; ``network.links`` not set is ``[]``). A folder that cannot be
merged is named with the reason, and left out. A run present in two folders (the
same grid values and seed) is kept once: from the first, unless a later folder checked
its convergence and the first did not.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.results.intervals import mean_ci
from sim.scenario.fields import IN_SECONDS_TWIN
from sim.study.grid import MISSING, SweepError, canon, union_values, value_or_default
from sim.study.store import MANIFEST, read_results

# What must be equal for two folders to hold points of one data set, and how the report names it.
MERGE_ON = {"scenario_sha256": "scenario", "sets": "--set items", "networked": "--networked"}
CHECK_ONLY = ("run.converge=", "run.converge_tolerance=", "run.check_seeds=")
"""``--set`` items that only add a check at finer steps (``--converge``) and leave every run at dt as it is."""


def _model_sets(ident: dict[str, Any]) -> Any:
    sets = ident.get("sets")
    if not isinstance(sets, list):
        return sets
    return [s for s in sets if not (isinstance(s, str) and s.replace(" ", "").startswith(CHECK_ONLY))]


@dataclass
class Sweep:
    """One sweep folder (or several merged): its manifest, grid and rows."""

    path: Path
    manifest: dict[str, Any]
    grid: dict[str, list[Any]]
    rows: list[dict[str, Any]]
    folders: list[Path] = field(default_factory=list)

    @property
    def keys(self) -> list[str]:
        """Grid keys in order."""
        return list(self.grid)

    def key(self, *candidates: str) -> str | None:
        """The first of ``candidates`` that is a grid key of this sweep."""
        return next((k for k in candidates if k in self.grid), None)

    @property
    def algorithms(self) -> list[int]:
        """Algorithms present in the rows."""
        return sorted({int(r["algorithm"]) for r in self.rows})

    def first(self, key: str) -> Any:
        """The first grid value of ``key``: where a figure holds a key it does not plot."""
        return self.grid[key][0]

    def select(self, alg: int | None = None, **fixed: Any) -> list[dict[str, Any]]:
        """Rows of algorithm ``alg`` (all if None) whose grid values equal ``fixed`` (dotted keys as ``__``)."""
        want = {k.replace("__", "."): canon(v) for k, v in fixed.items()}
        return [
            r
            for r in self.rows
            if (alg is None or r["algorithm"] == alg) and all(canon(r.get(k)) == v for k, v in want.items())
        ]

    def where(self, alg: int, fixed: dict[str, Any]) -> list[dict[str, Any]]:
        """Rows of algorithm ``alg`` whose grid values equal ``fixed`` (dotted keys as they are)."""
        want = {k: canon(v) for k, v in fixed.items()}
        free = [k for k in self.keys if k != "algorithm.id"]
        if set(want) == set(free):  # a whole cell: one look-up (a merged study has thousands of held combinations)
            return self._cells().get((alg, tuple(want[k] for k in free)), [])
        return [r for r in self.rows if r["algorithm"] == alg and all(canon(r.get(k)) == v for k, v in want.items())]

    def _cells(self) -> dict[tuple[Any, ...], list[dict[str, Any]]]:
        """The rows by (algorithm, every other grid key's value), in row order; rebuilt when the rows change."""
        free = [k for k in self.keys if k != "algorithm.id"]
        sig = (id(self.rows), len(self.rows), tuple(free))
        cached = getattr(self, "_cell_index", None)
        if cached is None or cached[0] != sig:
            index: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
            for r in self.rows:
                index.setdefault((r["algorithm"], tuple(canon(r.get(k)) for k in free)), []).append(r)
            cached = (sig, index)
            self._cell_index = cached
        return cached[1]

    def held(self, free: Sequence[str]) -> dict[str, Any]:
        """Every grid key but ``free`` and ``algorithm.id``, at its first value."""
        return {k: self.first(k) for k in self.keys if k not in free and k != "algorithm.id"}

    def scenario_value(self, key: str) -> Any:
        """The value of ``key`` in the scenario as run (:data:`MISSING` if not set, or not recorded)."""
        return _base_value(self, key)

    @property
    def team(self) -> dict[str, Any]:
        """The agents and graph of the runs, from the manifest."""
        m = self.manifest
        return {"n_agents": m.get("n_agents"), "kinds": m.get("kinds", []), "edges": m.get("edges", [])}


def read_sweep(path: str | Path) -> Sweep:
    """Read a sweep folder; SweepError (one line) if it is not one."""
    p = Path(path)
    try:
        manifest = json.loads((p / MANIFEST).read_text())
        rows = read_results(p)
    except FileNotFoundError as exc:
        raise SweepError(f"{p}: not a sweep folder (no {Path(exc.filename).name}); run hetdat sweep first") from None
    except (ValueError, KeyError) as exc:
        raise SweepError(f"{p}: unreadable sweep results ({exc})") from None
    grid = manifest["identity"]["grid"]
    return Sweep(p, manifest, grid, rows, [p])


@dataclass(frozen=True)
class Stat:
    """A cell's metric over its seeds."""

    mean: float | None
    half: float | None
    n: int
    diverged: int


def stat(rows: Sequence[dict[str, Any]], metric: str) -> Stat:
    """Mean and 95 % half-width of ``metric`` over ``rows`` (a cell's seeds)."""
    m, h = mean_ci([r[metric] for r in rows]) if rows else (None, None)
    return Stat(m, h, len(rows), sum(bool(r["diverged"]) for r in rows))


def _base_value(sw: Sweep, key: str) -> Any:
    head, _, last = key.rpartition(".")
    if last in ("every", "every_s") and f"{head}.{IN_SECONDS_TWIN[last]}" in sw.grid:
        return MISSING  # the folder varies the same interval in its other form: its rows' value here is not one
    raw = sw.manifest.get("scenario_raw")
    if raw is None:
        return [] if key == "network.links" else MISSING  # folders written before sweep.json recorded it
    return value_or_default(raw, key)


@dataclass
class Merge:
    """How the folders were combined: the data set, the folders in it, those left out and why."""

    data: Sweep
    merged: list[str]
    left_out: list[dict[str, str]]
    duplicates: int
    stream_versions: list[int] = field(default_factory=list)


def stream_versions(rows: Sequence[dict[str, Any]]) -> list[int]:
    """The random stream versions ``rows`` drew from, sorted (1 for a row older than the column)."""
    return sorted({int(r.get("stream_version") or 1) for r in rows})


def merge_sweeps(sweeps: Sequence[Sweep]) -> Merge:
    """One data set of the first folder and every later one of the same scenario, ``--set`` items and mode."""
    first = sweeps[0]
    ident = first.manifest["identity"]
    group, left_out = [first], []
    for sw in sweeps[1:]:
        other = sw.manifest["identity"]
        diff = [
            name
            for k, name in MERGE_ON.items()
            if (_model_sets(other) != _model_sets(ident) if k == "sets" else other.get(k) != ident.get(k))
        ]
        if diff:
            what = " and ".join([", ".join(diff[:-1]), diff[-1]] if len(diff) > 1 else diff)
            verb = "differ" if len(diff) > 1 else "differs"
            left_out.append({"folder": str(sw.path), "why": f"its {what} {verb} from {first.path}'s"})
            continue
        keys = [*dict.fromkeys([*(k for g in group for k in g.grid), *sw.grid])]
        missing = [(k, s.path) for s in (*group, sw) for k in keys if k not in s.grid and _base_value(s, k) is MISSING]
        if missing:
            k, where = missing[0]
            left_out.append({
                "folder": str(sw.path),
                "why": f"{where} does not vary {k} and its sweep.json does not record the scenario's value of it",
            })  # fmt: skip
            continue
        group.append(sw)
    if len(group) == 1:
        return Merge(first, [str(first.path)], left_out, 0, stream_versions(first.rows))
    keys = [*dict.fromkeys(k for g in group for k in g.grid)]
    grid: dict[str, list[Any]] = {}
    for k in keys:
        vals: list[Any] = []
        for g in group:
            vals = union_values(vals, g.grid[k] if k in g.grid else [_base_value(g, k)])
        grid[k] = vals
    rows: list[dict[str, Any]] = []
    seen: dict[tuple[Any, ...], int] = {}
    dup = 0
    for g in group:
        fill = {k: _base_value(g, k) for k in keys if k not in g.grid}
        for r in g.rows:
            row = {**r, **fill, "_folder": str(g.path)}
            ident_r = (tuple(canon(row.get(k)) for k in keys), row.get("seed"))
            if ident_r in seen:
                dup += 1
                at = seen[ident_r]
                if rows[at].get("converged") is None and row.get("converged") is not None:
                    rows[at] = row  # the same run at dt, with its check at dt/2 and dt/4
                continue
            seen[ident_r] = len(rows)
            rows.append(row)
    manifest = {**first.manifest, "identity": {**ident, "grid": grid}}
    data = Sweep(first.path, manifest, grid, rows, [g.path for g in group])
    every_row = [r for g in group for r in g.rows]  # duplicates too: a run counted once may come from either stream
    return Merge(data, [str(g.path) for g in group], left_out, dup, stream_versions(every_row))


__all__ = ["MERGE_ON", "Merge", "Stat", "Sweep", "merge_sweeps", "read_sweep", "stat", "stream_versions"]
