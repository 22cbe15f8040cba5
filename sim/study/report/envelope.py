"""The envelope section: each algorithm at its best tuning per cell, and the envelopes' crossover beside the default's.

The numbers are :mod:`sim.study.envelope`'s; this module writes them: a table per
algorithm along the delay (or the first crossover key), the crossovers at the first
held values, and the findings, each marked by its runs' check in dt.
"""

from __future__ import annotations

from typing import Any

from sim.study.crossover import Found
from sim.study.dataset import Stat, Sweep
from sim.study.envelope import (
    Best,
    EnvelopeCrossing,
    best_at,
    cell_keys,
    default_tuning,
    envelope_crossings,
    tuning_keys,
)
from sim.study.report.checked import crossover_check, crossover_mark, folder_checks
from sim.study.report.crossings import crossing_text
from sim.study.report.marks import mark_convergence, short_mark
from sim.study.report.runs import rows_at, same_value
from sim.study.report.text import DELAY_KEYS, Section, fmt, fmt_value, held_text, short_key

_LAST: list[tuple[Sweep, list[EnvelopeCrossing]]] = []  # the last data set's crossings (the sections share them)


def crossings_of(sw: Sweep) -> list[EnvelopeCrossing]:
    """:func:`sim.study.envelope.envelope_crossings` of ``sw``, computed once per data set for the whole report."""
    if _LAST and _LAST[0][0] is sw:
        return _LAST[0][1]
    got = envelope_crossings(sw)
    _LAST[:] = [(sw, got)]
    return got


def tuning_text(tuning: dict[str, Any] | None) -> str:
    """A tuning as the table writes it: ``layer 1.25 ms, eta 3``; ``-`` when none."""
    if not tuning:
        return "-"
    parts = []
    for k, v in tuning.items():
        name = k.removeprefix("algorithm.")
        if k == "algorithm.layer_s" and isinstance(v, int | float):
            parts.append(f"layer {v * 1e3:g} ms")
        else:
            parts.append(f"{name} {fmt_value(k, v)}")
    return ", ".join(parts)


def _stat_text(s: Stat | None, diverged_first: bool = True) -> str:
    """A cell's error with its interval; a diverged cell said first."""
    if s is None or s.n == 0:
        return "not in the grid"
    if s.diverged or s.mean is None:
        return f"**diverged** ({s.diverged} of {s.n} seeds)"
    return fmt(s.mean) + (f" +- {fmt(s.half)}" if s.half is not None else " (one seed)")


def best_text(b: Best) -> str:
    """The envelope's value at a cell: diverged at every tuning said first, then how many tunings diverged."""
    if b.tuning is None:
        return f"**diverged at every tuning** ({b.diverged} of {b.tunings})"
    text = _stat_text(b.best)
    if b.diverged:
        text = f"{text} (**{b.diverged} of {b.tunings} tunings diverged**, left out)"
    return text


def _over_text(sw: Sweep, keys: list[str]) -> str:
    """The tuning keys an algorithm's envelope runs over, and its default tuning."""
    if not keys:
        return "nothing (no key it reads is swept)"
    d = default_tuning(sw, keys)
    tail = f" (default {tuning_text(d)})" if d else " (its default tuning is not in the grid)"
    return ", ".join(short_key(k) for k in keys) + tail


def _axis(sw: Sweep, keys: list[str]) -> str | None:
    """The key the table runs along: the comm delay if it is a cell key, else the first cell key swept."""
    delay = sw.key(*DELAY_KEYS)
    if delay in keys and len(sw.grid[delay]) >= 2:
        return delay
    return next((k for k in keys if len(sw.grid[k]) >= 2), None)


def _table(sw: Sweep, axis: str | None, held: dict[str, Any]) -> str:
    """Per algorithm and value of ``axis``: best error, its tuning, the default tuning's error, the runs' mark."""
    rows = ["| algorithm | " + (short_key(axis) if axis else "cell") + " | best error (95 %) | its tuning | "
            "default tuning's error | converged in dt |", "|---|---|---|---|---|---|"]  # fmt: skip
    for alg in sw.algorithms:
        for x in sw.grid[axis] if axis else [None]:
            cell = {**held, **({axis: x} if axis else {})}
            b = best_at(sw, alg, cell)
            if b.best.n == 0:
                continue
            label = fmt_value(axis, x) if axis else "-"
            rows.append(
                f"| {alg} | {label} | {best_text(b)} | {tuning_text(b.tuning)} | {_stat_text(b.default)} "
                f"| {short_mark(rows_at(sw, cell))} |"
            )
    return "\n".join(rows)


def _as_found(c: EnvelopeCrossing, default: bool) -> Found:
    r = c.default if default else c.envelope
    v = "default" if default else "best"
    pts = [{"x": p["x"], **{f"e{a}{s}": p[f"e{a}"][v + s] for a in (1, 2) for s in ("", "_ci95")}} for p in c.points]
    return Found(c.key, c.held, (c.xs[0], c.xs[-1]), r, pts)  # type: ignore[arg-type]


def pair_text(c: EnvelopeCrossing) -> str:
    """``at their best, Algorithm 2's error crosses at ...; at the default tuning it crosses at ...``."""
    env = crossing_text(_as_found(c, False))
    dflt = "the default tuning is not in the grid" if c.default is None else crossing_text(_as_found(c, True))
    return f"at their best, Algorithm 2's tail tracking error {env}; at the default tuning it {dflt}"


def default_found(sw: Sweep, c: EnvelopeCrossing) -> Found | None:
    """The default tuning's crossover beside ``c`` as the Crossovers section finds it (held: the default tuning too)."""
    keys = sorted(set(tuning_keys(sw, 1)) | set(tuning_keys(sw, 2)), key=sw.keys.index)
    d = default_tuning(sw, keys)
    if d is None or c.default is None:
        return None
    f = _as_found(c, True)
    return Found(f.key, {**c.held, **d}, f.range, f.result)


def envelope_mark(key: str, chk: dict[str, Any] | None) -> str:
    """The envelope crossover's mark from its own check (:func:`sim.study.report.checked.crossover_mark`)."""
    text = crossover_mark(key, chk)
    if chk is not None:
        text = text[:-1] + "; recomputed at each step on the tunings that were best at dt]"
    return text


def envelope_section(sw: Sweep) -> tuple[Section | None, str | None, list[str]]:
    """The envelope section, or None and why not; its findings (one per crossover key, at the first held values)."""
    per_alg = {a: tuning_keys(sw, a) for a in sw.algorithms}
    if not any(per_alg.values()):
        return None, "the envelope needs a tuning key swept (algorithm.layer_s, algorithm.eps or a gain)", []
    keys = cell_keys(sw)
    axis = _axis(sw, keys)
    held = {k: sw.first(k) for k in keys if k != axis}
    tuned = "; ".join(f"Algorithm {a} over {_over_text(sw, ks)}" for a, ks in per_alg.items())
    facts: list[str] = []
    lines = []
    checks = folder_checks(sw)
    for c in crossings_of(sw):
        base = all(same_value(c.held[k], sw.first(k)) for k in c.held)
        if not base or not c.tuned:
            continue  # one tuning along the whole line: the Crossovers section has it already
        where = {k: v for k, v in c.held.items() if len(sw.grid.get(k, [])) > 1}
        lead = f"Along {short_key(c.key)}" + (f" ({held_text(where)})" if where else "")
        if c.envelope.crosses:  # checked as itself: the best tunings' runs around it at dt/2 (dt/4)
            chk = crossover_check(checks, _as_found(c, False), "envelope_crossovers")
            fact = f"{lead}, {pair_text(c)}. At their best: {envelope_mark(c.key, chk)}"
            dflt = default_found(sw, c)
            if dflt is not None and dflt.result.crosses:
                fact += f" At the default tuning: {crossover_mark(c.key, crossover_check(checks, dflt))}"
        else:
            (fact,) = mark_convergence(rows_at(sw, c.held), [f"{lead}, {pair_text(c)}."])
        facts.append(fact)
        lines.append(f"- {fact}")
    shown = {k: v for k, v in held.items() if len(sw.grid.get(k, [])) > 1}
    text = (
        "Each algorithm at its best: per cell (the values of every key that is not a tuning key), the lowest "
        "tail tracking error (mean over the seeds, with its 95 % interval) over the tunings swept, and the tuning "
        f"that achieved it. Tunings: {tuned}. A tuning at which a seed diverged is never the best. The lowest of "
        "several noisy means is biased low by about their intervals' width, so each best value carries its own "
        "interval. The envelopes' crossover (the same interpolation and interval as the Crossovers section) is "
        "given beside the default tuning's.\n\n"
        + (
            "\n".join(lines)
            if lines
            else "No crossover key has both algorithms at two or more cells with a tuning swept."
        )
        + ("\n\nPer algorithm" + (f", at {held_text(shown)}" if shown else "") + ":\n\n")
        + _table(sw, axis, held)
    )
    return Section("Algorithms at their best (the envelope)", text, []), None, facts


__all__ = [
    "best_text", "crossings_of", "default_found", "envelope_mark", "envelope_section", "pair_text", "tuning_text",
]  # fmt: skip
