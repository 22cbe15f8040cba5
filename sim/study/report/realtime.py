"""The realtime section: each realtime cell beside its in-process twin, and how far the processes are from the model.

A realtime sweep (``hetdat sweep --networked`` with ``run.mode = "realtime"``) keeps its twin, the
same runs in the engine, as an in-process sweep folder of its own (``OUT/twin``,
:func:`sim.study.plan.twin_plan`). A realtime run and its twin of the same seed draw the same
impairments, so each seed is a pair: the difference of each metric is the mean of the seeds'
differences, with its 95 % Student-t interval (:func:`sim.results.intervals.mean_ci` of the paired
differences; pairing takes out the seed's own draws, which the two sides share). Beside it are
what the processes measured: latency, data age, deadline misses and message counts. What broke
is said first: the runs refused before they started, the cells a run of which degraded or
diverged, the runs without a twin. A realtime run is measured, not step-checked
(:data:`sim.study.check.REALTIME_WHY`); a twin carries its own check's mark.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sim.results.intervals import mean_ci
from sim.study.check import REALTIME_WHY, read_check
from sim.study.dataset import Sweep, read_sweep
from sim.study.executors import read_errors
from sim.study.grid import SweepError, canon
from sim.study.report.abstract import Marks
from sim.study.report.text import MEAN, TRACK, Section, fmt, fmt_value, short_key
from sim.study.store import TWIN_DIR

COMPARED = ("tracking_error_max_tail", "tracking_error_rms_tail", "mean_error_max_tail", "consensus_error_max_tail")
"""The tail metrics compared (:mod:`sim.results.metrics`); the text shows the two the report compares."""
MEASURED = {
    "latency_p50": "net.latency_s.p50",
    "latency_p99": "net.latency_s.p99",
    "data_age_p50": "realtime.data_age_s.p50",
    "data_age_p99": "realtime.data_age_s.p99",
    "deadline_miss_fraction": "realtime.deadline_miss_fraction",
    "messages_sent": "net.messages_sent",
    "messages_received": "net.messages_received",
    "messages_dropped": "net.messages_dropped",
}
TITLE = "Realtime processes against the model"


def is_realtime(row: dict[str, Any]) -> bool:
    """Whether ``row`` is a realtime networked run."""
    return row.get("run_mode") == "realtime"


class Twins:
    """The in-process twin of each folder of a data set (``FOLDER/twin``), its rows by grid values and seed."""

    def __init__(self, sw: Sweep) -> None:
        """Read ``twin/`` of every folder of ``sw`` that has one."""
        self.sw = sw
        self.by: dict[str, tuple[Sweep, dict[tuple[Any, ...], dict[str, Any]]]] = {}
        for p in sw.folders or [sw.path]:
            try:
                tw = read_sweep(p / TWIN_DIR)
            except SweepError:
                continue  # no twin: the runs of that folder are said to lack one
            index = {(tuple(canon(r.get(k)) for k in tw.keys), r.get("seed")): r for r in tw.rows}
            self.by[str(p)] = (tw, index)

    def of(self, row: dict[str, Any]) -> dict[str, Any] | None:
        """The twin's row of the realtime run ``row`` (same grid values and seed), or None."""
        got = self.by.get(str(row.get("_folder", self.sw.path)))
        if got is None:
            return None
        tw, index = got
        return index.get((tuple(canon(row.get(k)) for k in tw.keys), row.get("seed")))

    def marks(self, row: dict[str, Any]) -> Marks | None:
        """The twin's check marks for ``row``'s folder (:class:`sim.study.report.abstract.Marks`)."""
        got = self.by.get(str(row.get("_folder", self.sw.path)))
        return None if got is None else Marks(got[0])

    def checks(self) -> list[str]:
        """A phrase per twin folder: how its step check went (skipped and why, or what it checked)."""
        out = []
        for tw, _ in self.by.values():
            c = read_check(tw.path) or {}
            how = c.get("how")
            if how == "skipped":
                out.append(f"`{tw.path}`: step check **skipped** ({c.get('why')}): its numbers are unchecked in dt")
            elif how:
                out.append(f"`{tw.path}`: step-checked as any in-process sweep (each twin's mark below is its own)")
            else:
                out.append(f"`{tw.path}`: no step check")
        return out


def _interval(values: Sequence[float | None]) -> dict[str, Any]:
    mean, half = mean_ci(list(values))
    return {"mean": mean, "ci95": half, "n": len(values)}


def _pm(d: dict[str, Any]) -> str:
    if d.get("mean") is None:
        return "n/a"
    half = d.get("ci95")
    return f"{fmt(d['mean'])}" + (f" +- {fmt(half)}" if half is not None else " (one seed: no interval)")


def _ms(d: dict[str, Any]) -> str:
    """A measured duration's mean over the seeds, in ms (its interval is in report.json: measured, it is noisy)."""
    return "n/a" if d.get("mean") is None else fmt(d["mean"] * 1e3)


def compare_cell(rows: Sequence[dict[str, Any]], twins: Twins) -> dict[str, Any]:
    """A realtime cell (its seeds' rows) against its twin: each metric's difference and interval; what it measured."""
    pairs = [(r, twins.of(r)) for r in sorted(rows, key=lambda r: r["seed"])]
    paired = [(r, t) for r, t in pairs if t is not None]
    out: dict[str, Any] = {"seeds": [r["seed"] for r in rows]}
    out["twin_missing"] = [r["seed"] for r, t in pairs if t is None]
    out["degraded"] = [{"seed": r["seed"], "why": "; ".join(r.get("degraded_why") or []) or "it did not complete"}
                       for r in rows if r.get("degraded") or not r.get("complete")]  # fmt: skip
    out["diverged"] = [r["seed"] for r in rows if r.get("diverged")]
    metrics = {}
    for m in COMPARED:
        rt, tw = [r.get(m) for r, _ in paired], [t.get(m) for _, t in paired]
        diffs = [None if a is None or b is None else a - b for a, b in zip(rt, tw, strict=True)]
        per_seed = [{"seed": r["seed"], "realtime": r.get(m), "twin": t.get(m)} for r, t in paired]
        metrics[m] = {"realtime": _interval(rt), "twin": _interval(tw), "difference": _interval(diffs),
                      "per_seed": per_seed}  # fmt: skip
    out["metrics"] = metrics
    out["how"] = "paired by seed: mean_ci of the seeds' differences (a seed's realtime run and twin share its draws)"
    out["measured"] = {name: _interval([r.get(col) for r in rows]) for name, col in MEASURED.items()}
    first = paired[0][1] if paired else None
    mk = twins.marks(rows[0])
    out["twin_mark"] = "no twin" if first is None or mk is None else mk.cell([t for _, t in paired])
    return out


def _label(sw: Sweep, row: dict[str, Any]) -> str:
    parts = []
    for k in sw.keys:
        v = row.get(k)
        parts.append(f"Algorithm {v}" if k == "algorithm.id" else f"{short_key(k)} {fmt_value(k, v)}")
    if "algorithm.id" not in sw.keys:
        parts.insert(0, f"Algorithm {row.get('algorithm')}")
    return ", ".join(parts)


def realtime_cells(sw: Sweep) -> list[tuple[str, list[dict[str, Any]]]]:
    """The realtime cells of ``sw``: a label and the rows of its seeds, in grid order."""
    cells: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in sw.rows:
        if is_realtime(r):
            cells.setdefault((r.get("algorithm"), *(canon(r.get(k)) for k in sw.keys)), []).append(r)
    return [(_label(sw, rs[0]), rs) for rs in cells.values()]


def _refused(sw: Sweep) -> list[dict[str, Any]]:
    return [{"folder": str(p), **e} for p in sw.folders or [sw.path] for e in read_errors(p).values()]


def _side(d: dict[str, Any]) -> str:
    """Where a difference's interval lies: above 0, below 0, or about 0 (it holds 0, or has no interval)."""
    mean, half = d.get("mean"), d.get("ci95")
    if mean is None or half is None or abs(mean) <= half:
        return "about"
    return "above" if mean > 0 else "below"


def _broke(sw: Sweep, cells: list[dict[str, Any]], refused: list[dict[str, Any]]) -> list[str]:
    """What broke, said first: refused runs, degraded or diverged cells, runs without a twin."""
    lines = []
    if refused:
        lines.append(f"**{len(refused)} realtime runs were refused before they started** (`errors.json`; the same "
                     "command runs them again): " + "; ".join(f"cell {e['cell']} seed {e['seed']}: {e['error']}"
                                                            for e in refused[:3]) + ".")  # fmt: skip
    bad = [c for c in cells if c["degraded"]]
    if bad:
        lines.append(f"**{len(bad)} of {len(cells)} realtime cells degraded** (a run of theirs): " + "; ".join(
            f"{c['label']} seed {c['degraded'][0]['seed']} ({len(c['degraded'])} of {len(c['seeds'])} seeds): "
            f"{c['degraded'][0]['why']}" for c in bad) + ".")  # fmt: skip
    div = [c for c in cells if c["diverged"]]
    if div:
        which = "; ".join(f"{c['label']} seeds {c['diverged']}" for c in div)
        lines.append(f"**{len(div)} realtime cells diverged** (a seed's run): {which}: no difference there.")
    miss = [c for c in cells if c["twin_missing"]]
    if miss:
        lines.append(f"**{len(miss)} realtime cells lack an in-process twin** for some seeds (no `twin/` row): "
                     + "; ".join(f"{c['label']} seeds {c['twin_missing']}" for c in miss) + ".")  # fmt: skip
    return lines


def _table(cells: list[dict[str, Any]]) -> list[str]:
    head = ["cell", "seeds", "degraded", "tail tracking error: realtime", "twin [its check]",
            "difference (95 %)", "tail mean error: difference (95 %)", "latency p50 / p99 [ms]",
            "data age p50 / p99 [ms]", "deadline misses", "messages sent / received / dropped"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in sorted(cells, key=lambda c: (not c["degraded"] and not c["diverged"],)):  # what broke first
        tr, mn, ms = c["metrics"][TRACK], c["metrics"][MEAN], c["measured"]
        deg = f"**yes** ({len(c['degraded'])} of {len(c['seeds'])})" if c["degraded"] else "no"
        lat = f"{_ms(ms['latency_p50'])} / {_ms(ms['latency_p99'])}"
        age = f"{_ms(ms['data_age_p50'])} / {_ms(ms['data_age_p99'])}"
        miss = ms["deadline_miss_fraction"]["mean"]
        counts = " / ".join(fmt(ms[k]["mean"]) for k in ("messages_sent", "messages_received", "messages_dropped"))
        lines.append(
            f"| {c['label']} | {len(c['seeds'])} | {deg} | {_pm(tr['realtime'])} [measured, not step-checked] "
            f"| {_pm(tr['twin'])} [{c['twin_mark']}] | {_pm(tr['difference'])} | {_pm(mn['difference'])} | {lat} "
            f"| {age} | {'n/a' if miss is None else f'{100 * miss:.3g} %'} | {counts} |"
        )
    return lines


def realtime_section(sw: Sweep) -> tuple[Section | None, list[str], dict[str, Any] | None]:
    """The section, the abstract's line (said first: [] when there are no realtime cells) and report.json's block."""
    groups = realtime_cells(sw)
    refused = _refused(sw)
    if not groups and not refused:
        return None, [], None
    twins = Twins(sw)
    cells = [{"label": label, **compare_cell(rows, twins)} for label, rows in groups]
    broke = _broke(sw, cells, refused)
    sides = [_side(c["metrics"][TRACK]["difference"]) for c in cells]
    diffs = [d for c in cells if (d := c["metrics"][TRACK]["difference"]["mean"]) is not None]
    spread = f"{fmt(min(diffs))} to {fmt(max(diffs))}" if diffs else "n/a (no pair)"
    how_far = (f"Across the {len(cells)} realtime cells the tail tracking error minus its in-process twin's is "
               f"{spread} (each seed's realtime run less the twin of its seed, averaged; 95 % interval over the "
               f"seeds): its interval lies above 0 in {sides.count('above')}, below 0 in {sides.count('below')} and "
               f"holds 0 (or has no interval) in {sides.count('about')}.")  # fmt: skip
    text = "\n".join([
        *(f"- {b}" for b in broke),
        f"- The realtime runs: {REALTIME_WHY}. Their repeats are independent samples; the seed sets their "
        "impairment draws, as it does their twin's.",
        *(f"- The twin {t}." for t in twins.checks()),
        f"- {how_far}",
        "",
        "Each realtime cell beside its twin (the same cell and seeds in the engine, `hetdat sim` of each run's "
        "scenario and `--set` items); the measured values are means over the cell's seeds (their intervals are in "
        "`report.json`).",
        "",
        *_table(cells),
    ])  # fmt: skip
    degraded = sum(1 for c in cells if c["degraded"])
    lat = [c["measured"]["latency_p50"]["mean"] for c in cells if c["measured"]["latency_p50"]["mean"] is not None]
    lat_text = f"; measured latency p50 {fmt(min(lat) * 1e3)} to {fmt(max(lat) * 1e3)} ms" if lat else ""
    first = (f"**{degraded} of {len(cells)} realtime cells degraded**; " if degraded else "") + (
        f"**{len(refused)} realtime runs refused before they started**; " if refused else "")  # fmt: skip
    line = (f"Realtime processes against the model ({len(cells)} cells; measured, not step-checked): {first}their "
            f"tail tracking error less the in-process twin's is {spread}, its interval excluding 0 in "
            f"{len(cells) - sides.count('about')} of {len(cells)} cells{lat_text} (section {TITLE}).")  # fmt: skip
    block = {"why_not_step_checked": REALTIME_WHY, "twin_checks": twins.checks(), "refused": refused,
             "degraded_cells": degraded, "cells": cells, "line": line}  # fmt: skip
    return Section(TITLE, text, []), [line], block


__all__ = ["COMPARED", "MEASURED", "TITLE", "Twins", "compare_cell", "is_realtime", "realtime_cells",
           "realtime_section"]  # fmt: skip
