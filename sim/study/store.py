"""The results folder of a sweep: its manifest, the rows by run and by cell, written atomically, read back.

The folder holds ``sweep.json`` (what was asked: scenario digest, grid, repeat,
``--set`` items; a different sweep in the same folder is refused unless
``--force``), ``results.json`` and ``results.csv`` (one row per cell and seed,
:data:`sim.study.columns.COLUMNS`), and ``cells.json`` and ``cells.csv`` (one row
per cell: each metric's mean and 95 % Student-t interval over its seeds).

A realtime sweep's folder also holds ``twin/``, the in-process sweep of the same runs (a sweep
folder of its own: :func:`sim.study.plan.twin_plan`), and ``errors.json``, the runs refused before
they started.

Each finished run is appended at once to ``runs.jsonl`` (one JSON row a line); the
four result files are rewritten atomically from all rows at most every
:data:`FLUSH_S` seconds (the first run at once) and when the sweep ends, and
``runs.jsonl`` then goes. A
sweep that is stopped, even killed, loses only the runs in flight: the next one
reads ``results.json`` and ``runs.jsonl`` (a torn last line is ignored). Rows are
matched to the plan's runs by their grid values and seed, not by cell number, so a
folder whose sweep grew (new values or seeds, :func:`sim.study.plan.widen`) keeps
every run it holds.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.wire.atomic import write_atomic
from sim.results.intervals import mean_ci
from sim.study.columns import AGGREGATED, COLUMNS, columns
from sim.study.grid import MISSING, SweepError, canon
from sim.study.plan import CORE_IDENTITY, SCHEMA, Plan

MANIFEST = "sweep.json"
RESULTS_JSON, RESULTS_CSV = "results.json", "results.csv"
CELLS_JSON, CELLS_CSV = "cells.json", "cells.csv"
LOG = "runs.jsonl"
TWIN_DIR = "twin"  # a realtime sweep's in-process twin: a sweep folder of its own inside the realtime one
FLUSH_S = 2.0  # the result files are rebuilt from every row: at most this often, so a big sweep stays linear
RAW_LIMIT = 1_000_000  # characters: a scenario larger than this is not copied into sweep.json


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
    """The results of a sweep folder: rows by ``(cell, rep)`` of ``plan``, each kept once.

    Rows read back (``results.json``, then ``runs.jsonl``) are placed by their grid values
    and seed; a key a row lacks (a key the folder's earlier sweep did not vary) takes the
    scenario's value. ``results.json`` is written first and is what a resumed sweep reads,
    so a stop between the replacements leaves at worst the other files behind, which the
    next write brings level.
    """

    def __init__(self, out: Path, plan: Plan, flush_s: float = FLUSH_S) -> None:
        self.out = out
        self.keys = tuple(plan.keys)
        self.flush_s = flush_s
        self.rows: dict[tuple[int, int], dict[str, Any]] = {}
        self.stray = 0
        self._last_write = -math.inf  # the first finished run is written at once, then every flush_s
        self._dirty = False
        where = {(tuple(canon(v) for v in c.values), c.seed): c for c in plan.cells}
        base = {k: plan.base_value(k) for k in self.keys}
        for r in self._read_back():
            vals = []
            for k in self.keys:
                v = r[k] if k in r else base[k]
                vals.append(None if v is MISSING else canon(v))
            cell = where.get((tuple(vals), r.get("seed")))
            if cell is None:
                self.stray += 1
                continue
            full = {**r, "cell": cell.cell, "rep": cell.rep, **dict(zip(self.keys, cell.values, strict=True))}
            self.rows.setdefault(cell.key, {c: full.get(c) for c in columns(self.keys)})

    def _read_back(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        path = self.out / RESULTS_JSON
        if path.exists():
            try:
                out += read_results(self.out)
            except (ValueError, KeyError, TypeError) as exc:
                raise SweepError(f"{path}: unreadable results ({exc}); use --force to start the sweep over") from None
        log = self.out / LOG
        if log.exists():
            for line in log.read_text().splitlines():
                try:
                    row = json.loads(line)
                except ValueError:
                    continue  # the line a kill cut short: its run is run again
                if isinstance(row, dict) and "seed" in row:
                    out.append(row)
        return out

    def add(self, rows: Iterable[dict[str, Any]]) -> int:
        """Add finished runs' rows (those present are ignored) and log them; return how many were new."""
        new = []
        for r in rows:
            row = _finish_row(r, self.keys) if "_values" in r else r
            k = (int(row["cell"]), int(row["rep"]))
            if k not in self.rows:
                self.rows[k] = row
                new.append(row)
        if new:
            self._append(new)
            self._dirty = True
            if time.monotonic() - self._last_write >= self.flush_s:
                self.write()
        return len(new)

    def _append(self, rows: Sequence[dict[str, Any]]) -> None:
        text = "".join(json.dumps(r, separators=(",", ":")) + "\n" for r in rows)
        fd = os.open(self.out / LOG, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, text.encode())
        finally:
            os.close(fd)

    def flush(self) -> None:
        """Rewrite the result files if a row came since the last write (or they do not exist yet)."""
        if self._dirty or not (self.out / RESULTS_JSON).exists():
            self.write()

    def sorted_rows(self) -> list[dict[str, Any]]:
        """Rows in (cell, rep) order."""
        return [self.rows[k] for k in sorted(self.rows)]

    def write(self) -> None:
        """Rewrite results.json, results.csv, cells.json and cells.csv atomically; the log's rows are then in them."""
        rows = self.sorted_rows()
        cols = columns(self.keys)
        data = [[r.get(c) for c in cols] for r in rows]
        _write_json(self.out / RESULTS_JSON, {"schema": SCHEMA, "columns": cols, "data": data}, compact=True)
        (self.out / LOG).unlink(missing_ok=True)
        _write_csv(self.out / RESULTS_CSV, rows, cols)
        cells = aggregate(rows, self.keys)
        _write_json(self.out / CELLS_JSON, {"schema": SCHEMA, "cells": cells}, compact=True)
        _write_csv(self.out / CELLS_CSV, cells, list(cells[0]) if cells else ["cell"])
        self._last_write = time.monotonic()
        self._dirty = False


def read_results(out: str | Path) -> list[dict[str, Any]]:
    """The rows of ``out/results.json`` as dictionaries.

    The file is ``{"schema", "columns", "data"}``, one list of values per row in the
    order of ``columns`` (pandas reads it with ``pd.read_json(path, orient="split")``):
    a third of the size of one dictionary per row.
    """
    obj = json.loads((Path(out) / RESULTS_JSON).read_text())
    cols = obj["columns"]
    return [dict(zip(cols, vals, strict=True)) for vals in obj["data"]]


def read_manifest(out: Path) -> dict[str, Any] | None:
    """``out/sweep.json``, or None if there is none; SweepError if it cannot be read."""
    manifest = out / MANIFEST
    if not manifest.exists():
        return None
    try:
        return json.loads(manifest.read_text())
    except ValueError:
        raise SweepError(f"{manifest}: unreadable; use --force to start the sweep over") from None


def same_sweep_family(old: Mapping[str, Any], plan: Plan) -> list[str]:
    """What differs between a folder's identity and ``plan``'s that a grown grid cannot absorb (empty: nothing)."""
    names = {"scenario_sha256": "scenario", "sets": "--set items", "networked": "--networked", "schema": "format",
             "stream_version": "random stream (its version)"}  # fmt: skip
    old_id = old.get("identity", {})
    return [names[k] for k in CORE_IDENTITY if old_id.get(k) != plan.identity.get(k)]


def prepare_folder(out: Path, plan: Plan, force: bool) -> None:
    """Create ``out`` with its manifest, or check that it holds runs of this sweep; ``force`` starts it over.

    A folder of the same scenario and ``--set`` items whose grid or repeat was smaller is
    this sweep grown (the caller widened ``plan`` to it); anything else is refused.
    """
    manifest = out / MANIFEST
    old = None if force else read_manifest(out)
    if old is not None:
        what = same_sweep_family(old, plan)
        if what:
            raise SweepError(
                f"{out}: holds another sweep (its {', '.join(what)} differs); use --force to start it over, "
                "or another --out"
            )
        _write_json(manifest, _manifest(plan))  # the same sweep, perhaps grown: the manifest follows
        return
    if not manifest.exists() and (out / RESULTS_JSON).exists() and not force:
        raise SweepError(f"{out}: has results but no {MANIFEST}; use --force to start over, or another --out")
    if force:
        for name in (RESULTS_JSON, RESULTS_CSV, CELLS_JSON, CELLS_CSV, MANIFEST, LOG):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "cells", ignore_errors=True)
        shutil.rmtree(out / TWIN_DIR, ignore_errors=True)
        (out / "errors.json").unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    _write_json(manifest, _manifest(plan))


def _manifest(plan: Plan) -> dict[str, Any]:
    """``sweep.json``: the identity that must match to resume, and what describes the sweep to a reader."""
    s = plan.scenarios[0]
    raw_text = json.dumps(plan.raw_with_sets(), default=str)
    raw = json.loads(raw_text)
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
        # the scenario as run (with the --set items), so a report can tell the value of a key this sweep did
        # not vary when it merges this folder with one that did
        "scenario_raw": raw if len(raw_text) <= RAW_LIMIT else None,
    }
