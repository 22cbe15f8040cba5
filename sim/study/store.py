"""The results folder of a sweep: its manifest, the rows by run and by cell, written atomically, read back.

The folder holds ``sweep.json`` (what was asked: scenario digest, grid, repeat,
``--set`` items; a different sweep in the same folder is refused unless
``--force``), ``results.json`` and ``results.csv`` (one row per cell and seed,
:data:`sim.study.columns.COLUMNS`), and ``cells.json`` and ``cells.csv`` (one row
per cell: each metric's mean and 95 % Student-t interval over its seeds). They are
rewritten atomically each time a batch finishes, so an interrupted sweep loses
only the batches in flight, and the same command resumes it.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.atomic import write_atomic
from sim.study.columns import AGGREGATED, COLUMNS, columns
from sim.study.grid import SweepError
from sim.study.plan import SCHEMA, Plan
from sim.study.stats import mean_ci

MANIFEST = "sweep.json"
RESULTS_JSON, RESULTS_CSV = "results.json", "results.csv"
CELLS_JSON, CELLS_CSV = "cells.json", "cells.csv"


def _finish_row(row: dict[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    """Put the grid values under their keys and the columns in order."""
    values = row.pop("_values")
    full = {**row, **dict(zip(keys, values, strict=True))}
    return {c: full.get(c) for c in columns(keys)}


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


def write_shared(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` atomically, readable by all: results are for anyone who may read the folder."""
    write_atomic(path, text, share=True)


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]], cols: Sequence[str]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        w.writerow([_csv_cell(r.get(c)) for c in cols])
    write_shared(path, buf.getvalue())


def _write_json(path: Path, obj: Any, compact: bool = False) -> None:
    # results are compact (a third of the size); the manifest is for reading
    text = json.dumps(obj, separators=(",", ":")) if compact else json.dumps(obj, indent=1)
    write_shared(path, text + "\n")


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
