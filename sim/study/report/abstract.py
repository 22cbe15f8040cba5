"""The abstract: the study's question answered in at most ten lines, each number with its interval and its own mark.

When does Algorithm 1 (local sensing) beat Algorithm 2 (communicated filter states)? From the
data set: what diverged (first), both algorithms' errors at the first values swept (the ideal
channels where those are zero), the crossover along the comm delay at the default tuning and at
each algorithm's best tuning (the envelope), what comm loss does (at each comm interval in
seconds swept), what sensing noise and hold do, and what the data cannot state. Every number
carries its interval (or "one seed: no interval") and its mark from its own runs' check
(:mod:`sim.study.check`): converged in dt, NOT converged or not checked, with its values at dt,
dt/2 (dt/4) and the direction where checked. A sweep without a key or an algorithm gets the
lines it supports and says what it cannot state.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sim.results.convergence import step_trend
from sim.study.check import read_check
from sim.study.crossover import Found
from sim.study.dataset import Sweep, stat
from sim.study.envelope import EnvelopeCrossing, default_tuning, tuning_keys
from sim.study.grid import canon
from sim.study.report.checked import crossover_check, diverged_cells, folder_checks
from sim.study.report.crossings import crossing_text
from sim.study.report.envelope import crossings_of, tuning_text
from sim.study.report.runs import rows_at
from sim.study.report.text import (
    DELAY_KEYS,
    EVERY_KEY,
    EVERY_S_KEY,
    LOSS_KEY,
    NOISE_KEY,
    TRACK,
    fmt,
    fmt_value,
    fmt_x,
    held_text,
    short_key,
)

QUESTION = "when does Algorithm 1 (local sensing) beat Algorithm 2 (communicated filter states)?"
MAX_LINES = 10
LAW_KEY = "algorithm.adaptation"
COMM_EVERY_S = "network.comm.every_s"
STEPS = ("dt", "dt/2", "dt/4")


class Marks:
    """Each run's levels in its folder's ``check.json``, by folder, cell and seed."""

    def __init__(self, sw: Sweep) -> None:
        """Read the ``check.json`` of every folder of ``sw``."""
        self.sw = sw
        self.by: dict[str, dict[tuple[int, int], dict[str, Any]]] = {}
        for p in sw.folders or [sw.path]:
            c = read_check(p) or {}
            self.by[str(p)] = {(e["cell"], e["rep"]): e for e in c.get("runs", {}).values()}

    def levels(self, row: dict[str, Any]) -> dict[str, Any] | None:
        """The check's entry of ``row``'s run (its tail metrics at dt, dt/2, dt/4), or None."""
        folder = str(row.get("_folder", self.sw.folders[0] if self.sw.folders else self.sw.path))
        got = self.by.get(folder) or self.by.get(str(Path(folder)))
        return None if got is None else got.get((row["cell"], row["rep"]))

    def cell(self, rows: Sequence[dict[str, Any]], steps_shown: bool = True) -> str:
        """A cell's mark from its own runs: converged in dt / NOT converged / not checked, with its values per step."""
        checked = [r for r in rows if r.get("converged") is not None]
        if not checked:
            return "not checked"
        bad = [r for r in checked if not r["converged"]]
        shown = bad[0] if bad else checked[0]
        lv = self.levels(shown)
        steps = ""
        if steps_shown and lv is not None and TRACK in lv.get("metrics", {}):
            vals = lv["metrics"][TRACK]
            t = step_trend(lv["dt"], vals).get("direction")
            steps = ": " + ", ".join(f"{fmt(v)} at {STEPS[i]}" for i, v in enumerate(vals)) + (f", {t}" if t else "")
        if bad:
            return f"NOT converged in dt ({len(bad)} of {len(checked)} checked runs){steps}"
        if len(checked) < len(rows):
            return f"not checked ({len(rows) - len(checked)} of {len(rows)} runs){steps}"
        return f"converged in dt{steps}"


def _value(sw: Sweep, alg: int, cell: dict[str, Any], marks: Marks) -> tuple[str, dict[str, Any]]:
    """``0.349 +- 0.002 [converged in dt: ...]`` for ``alg`` at ``cell``, and the same as JSON."""
    rows = sw.where(alg, cell)
    s = stat(rows, TRACK)
    mark = marks.cell(rows)
    if s.n == 0:
        return "not run", {"algorithm": alg, "n": 0}
    if s.diverged or s.mean is None:
        return f"**diverged** ({s.diverged} of {s.n} seeds)", {"algorithm": alg, "diverged": s.diverged, "n": s.n}
    ci = f" +- {fmt(s.half)}" if s.half is not None else " (one seed: no interval)"
    return f"{fmt(s.mean)}{ci} [{mark}]", {"algorithm": alg, "value": s.mean, "ci95": s.half, "n": s.n, "mark": mark}


def crossing_mark(key: str, c: dict[str, Any] | None) -> str:
    """A crossover's mark from its own check, compact: converged or not, its value per step and which way."""
    if c is None:
        return "not checked"
    vals = ", ".join(f"{fmt_x(key, v)} at {STEPS[i]}" for i, v in enumerate(c.get("values", [])))
    d = (c.get("trend") or {}).get("direction")
    tail = f": {vals}" + (f", {d}" if d else "")
    return ("converged in dt" if c.get("converged") is True else "NOT converged in dt") + tail


def _base(sw: Sweep, key: str | None, law: Any) -> dict[str, Any]:
    """Every key but ``key`` and the algorithm at its first value; the tuning keys at the default; ``law`` given."""
    tkeys = sorted(set(tuning_keys(sw, 1)) | set(tuning_keys(sw, 2)), key=sw.keys.index)
    d = default_tuning(sw, tkeys) or {}
    out = {k: d.get(k, sw.first(k)) for k in sw.keys if k not in (key, "algorithm.id")}
    return {**out, **({LAW_KEY: law} if law is not None else {})}


def _find(found: Sequence[Found], key: str, held: dict[str, Any]) -> Found | None:
    h = canon(held)
    return next((f for f in found if f.key == key and canon(f.held) == h), None)


def _envelope(crossings: Sequence[EnvelopeCrossing], key: str, held: dict[str, Any]) -> EnvelopeCrossing | None:
    keys = {k for c in crossings for k in c.held}
    h = canon({k: v for k, v in held.items() if k in keys})
    return next((c for c in crossings if c.key == key and canon(c.held) == h), None)


def _cross_text(sw: Sweep, f: Found | None, checks: list[dict[str, Any]], marks: Marks,
                kind: str = "crossovers") -> str:  # fmt: skip
    """``Algorithm 2 is lower below 1.05 ms (...) [converged in dt: ...]``, or the order throughout, marked."""
    if f is None:
        return "not in the data"
    r = f.result
    every = [a for a, n in diverged_cells(f).items() if f.points and n == len(f.points)]
    if every:  # what broke, not a winner
        return (f"**Algorithm {' and '.join(map(str, every))} diverged in every cell** along it: no crossover and "
                "no winner can be stated")  # fmt: skip
    if not r.crosses:
        who = f"Algorithm {r.lower_first} is lower" if r.lower_first else "neither is lower"
        rng = f"{fmt_x(f.key, f.range[0])} to {fmt_x(f.key, f.range[1])}"
        return f"{who} throughout ({rng}) [{marks.cell(rows_at(sw, f.held), steps_shown=False)}]"
    side = "below" if r.lower_first == 2 else "above"
    text = crossing_text(f).removeprefix("crosses at ")
    return f"Algorithm 2 is lower {side} {text} [{crossing_mark(f.key, crossover_check(checks, f, kind))}]"


def _laws(sw: Sweep) -> list[Any]:
    return list(sw.grid[LAW_KEY]) if len(sw.grid.get(LAW_KEY, [])) > 1 else [None]


def _per_law(laws: Sequence[Any], parts: Sequence[str]) -> str:
    if laws == [None]:
        return parts[0]
    return "; ".join(f"{law}: {p}" for law, p in zip(laws, parts, strict=True))


def _where(sw: Sweep, rows: Sequence[dict[str, Any]]) -> str:
    """`` (only at sensing hold 5 ms)``: the swept values the diverged ``rows`` are confined to, if any."""
    if not rows:
        return ""
    parts = []
    for k in sw.keys:
        grid = sw.grid.get(k, [])
        if k == "algorithm.id" or len(grid) < 2:
            continue
        seen = {canon(r.get(k)) for r in rows}
        if len(seen) < len(grid):
            vals = [v for v in grid if canon(v) in seen]
            parts.append(f"{short_key(k)} {' or '.join(fmt_value(k, v) for v in vals)}")
    return f" (only at {', '.join(parts[:3])})" if parts else " (at every value swept)"


def _diverged_line(sw: Sweep) -> str:
    """How many cells each algorithm diverged in (a seed's run diverged), over the whole data set."""
    parts = []
    for alg in sw.algorithms:
        cells: dict[Any, bool] = {}
        bad_rows = []
        for r in sw.rows:
            if r.get("algorithm") == alg:
                k = tuple(canon(r.get(k)) for k in sw.keys)
                cells[k] = cells.get(k, False) or bool(r.get("diverged"))
                bad_rows += [r] if r.get("diverged") else []
        bad = sum(cells.values())
        b = "**" if bad else ""  # a divergence in bold: said first, seen first
        parts.append(f"{b}Algorithm {alg} diverged in {bad} of {len(cells)} cells{b}{_where(sw, bad_rows)}")
    return "What broke: " + "; ".join(parts) + "."


def _ideal(sw: Sweep, laws: Sequence[Any], marks: Marks, out: dict[str, Any]) -> str:
    keys = [k for k in sw.keys if k.startswith(("network.comm.", "network.sensing.")) and len(sw.grid[k]) > 1]
    first = {k: sw.first(k) for k in keys}
    ideal = all(v in (0, 0.0, [], None) for v in first.values())
    parts, vals = [], []
    for law in laws:
        cell = _base(sw, None, law)
        got = [_value(sw, a, cell, marks) for a in sw.algorithms]
        parts.append(", ".join(f"Algorithm {a} {t}" for a, (t, _) in zip(sw.algorithms, got, strict=True)))
        vals.append({"law": law, "held": cell, "errors": [j for _, j in got]})
    out["ideal"] = vals
    where = "Ideal channels" if ideal else "At the first values swept"
    tuned = "; default tuning" if tuning_keys(sw, 1) or tuning_keys(sw, 2) else ""
    return f"{where} ({held_text(first)}{tuned}), tail tracking error: {_per_law(laws, parts)}."


def _delay_lines(sw: Sweep, found: Sequence[Found], laws: Sequence[Any], checks: list[dict[str, Any]],
                 marks: Marks, out: dict[str, Any]) -> tuple[list[str], list[str]]:  # fmt: skip
    """The headline crossover along the delay at the default tuning, and at each algorithm's best; what is missing."""
    dkey = sw.key(*DELAY_KEYS)
    if dkey is None or len(sw.grid.get(dkey, [])) < 2:
        return [], ["no comm delay swept: no crossover along the delay"]
    lines, cannot = [], []
    fs = [_find(found, dkey, _base(sw, dkey, law)) for law in laws]
    out["delay"] = [None if f is None else {"law": law, **f.as_json()} for law, f in zip(laws, fs, strict=True)]
    tkeys = sorted(set(tuning_keys(sw, 1)) | set(tuning_keys(sw, 2)), key=sw.keys.index)
    d = default_tuning(sw, tkeys)
    tuning = f"the default tuning ({tuning_text(d)})" if d else "the scenario's tuning"
    lines.append(f"Along {short_key(dkey)} at {tuning}: "
                 + _per_law(laws, [_cross_text(sw, f, checks, marks) for f in fs]) + ".")  # fmt: skip
    if not tkeys:
        cannot.append("no tuning key swept: the algorithms are compared at one tuning, not at their best")
        return lines, cannot
    env = crossings_of(sw)
    parts, js = [], []
    for law in laws:
        c = _envelope(env, dkey, _base(sw, dkey, law))
        if c is None:
            parts.append("not in the data")
            js.append(None)
            continue
        f = Found(c.key, c.held, (c.xs[0], c.xs[-1]), c.envelope,
                  [{"x": p["x"], **{f"e{a}{s}": p[f"e{a}"]["best" + s] for a in (1, 2) for s in ("", "_ci95")}}
                   for p in c.points])  # fmt: skip
        parts.append(_cross_text(sw, f, checks, marks, "envelope_crossovers"))
        js.append({"law": law, **c.as_json()})
    out["envelope"] = js
    over = ", ".join(short_key(k) for k in tkeys)
    lines.append(f"At each algorithm's best tuning (the envelope over {over}): {_per_law(laws, parts)}.")
    return lines, cannot


def _along(sw: Sweep, found: Sequence[Found], key: str, law: Any, marks: Marks, checks: list[dict[str, Any]],
           held: dict[str, Any] | None = None) -> str:  # fmt: skip
    """Along ``key``: the reading algorithm's error at its first and last value, and the crossover or order."""
    base = {**_base(sw, key, law), **(held or {})}
    alg = 2 if key.startswith("network.comm.") else 1
    lo, hi = min(sw.grid[key]), max(sw.grid[key])
    a, _ = _value(sw, alg, {**base, key: lo}, marks)
    b, _ = _value(sw, alg, {**base, key: hi}, marks)
    vals = f"Algorithm {alg}'s error {a} at {fmt_value(key, lo)}, {b} at {fmt_value(key, hi)}"
    return f"{vals}; {_cross_text(sw, _find(found, key, base), checks, marks)}"


def abstract(sw: Sweep, found: Sequence[Found], lead: Sequence[str] = ()) -> tuple[list[str], dict[str, Any]]:
    """The abstract's lines (at most :data:`MAX_LINES`) and report.json's ``abstract`` block.

    ``lead`` are sentences said first (a skipped step check).
    """
    marks, checks, laws = Marks(sw), folder_checks(sw), _laws(sw)
    out: dict[str, Any] = {"question": QUESTION, "laws": laws if laws != [None] else None}
    lines = [*lead, _diverged_line(sw)]
    cannot = []
    if sw.algorithms != [1, 2]:
        cannot.append(f"only Algorithm {', '.join(map(str, sw.algorithms))} in the data: no comparison, no crossover")
    lines.append(_ideal(sw, laws, marks, out))
    if sw.algorithms == [1, 2]:
        got, miss = _delay_lines(sw, found, laws, checks, marks, out)
        lines += got
        cannot += miss
        if LOSS_KEY in sw.grid and len(sw.grid[LOSS_KEY]) > 1:
            every = sw.grid.get(COMM_EVERY_S, [None])
            parts = []
            for e in every:
                held = {COMM_EVERY_S: e} if e is not None else None
                text = _per_law(laws, [_along(sw, found, LOSS_KEY, law, marks, checks, held) for law in laws])
                parts.append((f"comm interval {fmt_value(COMM_EVERY_S, e)}: " if e is not None else "") + text)
            lines.append(f"Comm loss: {' | '.join(parts)}.")
        else:
            cannot.append("no comm loss swept: what loss does")
        sense = [k for k in (NOISE_KEY, EVERY_S_KEY, EVERY_KEY) if k in sw.grid and len(sw.grid[k]) > 1]
        if sense:
            lines.append("Sensing: " + " | ".join(
                f"{short_key(k)}: " + _per_law(laws, [_along(sw, found, k, law, marks, checks) for law in laws])
                for k in sense) + ".")  # fmt: skip
        else:
            cannot.append("no sensing noise or hold swept: what sensing quality does")
    if cannot:
        lines.append("Not stated (the data lack it): " + "; ".join(cannot) + ".")
    out["cannot"] = cannot
    out["lines"] = lines[:MAX_LINES]
    return lines[:MAX_LINES], out


__all__ = ["MAX_LINES", "QUESTION", "Marks", "abstract", "crossing_mark"]
