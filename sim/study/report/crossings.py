"""The crossovers section: where Algorithm 2's tail tracking error crosses Algorithm 1's, along each key swept."""

from __future__ import annotations

from typing import Any

from sim.study.crossover import Found, crossover_keys
from sim.study.dataset import Sweep
from sim.study.report.checked import crossover_check, crossover_mark, crossovers_mark, diverged_cells, folder_checks
from sim.study.report.marks import mark_convergence, short_mark
from sim.study.report.runs import rows_at, same_value
from sim.study.report.text import Section, fmt, fmt_x, held_text, short_key


def _held_short(sw: Sweep, held: dict[str, Any]) -> str:
    """The held values worth naming: keys with more than one value in the grid."""
    shown = {k: v for k, v in held.items() if len(sw.grid.get(k, [])) > 1}
    return held_text(shown) if shown else "-"


def seeds_text(f: Found) -> str:
    """Why a crossover's interval is a point: its seeds have no spread, or their intervals are narrower than shown.

    Said only as it is true: "the seeds agree" would claim the two algorithms' intervals overlap,
    which a zero-width interval does not show.
    """
    halves = [p.get(f"e{a}_ci95") for p in f.points for a in (1, 2)]
    if halves and all(h == 0 for h in halves):
        return "every seed gives the same errors: no spread to bound it"
    return "its seeds' 95 % intervals bound it more tightly than the digits shown"


def crossing_text(f: Found) -> str:
    """``crosses at 4.3 ms, between 4.1 and 4.6 ms`` or ``does not cross in the range swept (0 to 5 ms)``."""
    r, k = f.result, f.key
    if not r.crosses:
        return f"does not cross in the range swept ({fmt_x(k, f.range[0])} to {fmt_x(k, f.range[1])})"
    if r.value is None:
        return f"crosses between {fmt_x(k, r.low)} and {fmt_x(k, r.high)} ({r.note})"
    text = f"crosses at {fmt_x(k, r.value)}"
    if r.low is not None and r.high is not None and fmt_x(k, r.low) == fmt_x(k, r.high):
        text += f" ({seeds_text(f)})"
    elif r.low is not None and r.high is not None:
        lo = ("at or below " if r.low_open else "") + fmt_x(k, r.low)
        hi = ("at or above " if r.high_open else "") + fmt_x(k, r.high)
        text += f", between {lo} and {hi}"
    elif r.note:
        text += f" ({r.note})"
    if r.crossings > 1:
        text += f"; the order changes {r.crossings} times in the range, this is the first"
    return text


def _cell_mark(checks: list[dict[str, Any]], f: Found, sw: Sweep) -> str:
    """A table cell's mark: a crossover's own check; else the runs' check."""
    if not f.result.crosses:
        return short_mark(rows_at(sw, f.held))
    c = crossover_check(checks, f)
    if c is None:
        return "not checked"
    return "yes" if c.get("converged") is True else "**no**: " + ", ".join(fmt_x(f.key, v) for v in c["values"])


def _lower_text(f: Found) -> str:
    r = f.result
    if any(n == len(f.points) for n in diverged_cells(f).values()):
        return "no winner (an algorithm diverged in every cell)"
    if r.lower_first is None:
        return "-"
    if not r.crosses:
        return f"Algorithm {r.lower_first} is lower throughout"
    return f"Algorithm {r.lower_first} is lower below it"


def _broke_text(f: Found) -> tuple[str, bool]:
    """What broke along ``f``, said first: ``Algorithm 1 diverged in 5 of 5 cells: ...``; and whether one always did."""
    n = len(f.points)
    div = diverged_cells(f)
    every = [a for a in (1, 2) if div[a] == n]
    some = [a for a in (1, 2) if 0 < div[a] < n]
    if len(every) == 2:
        return f"Both algorithms diverged in every one of the {n} cells: no crossover can be stated.", True
    if every:
        a, b = every[0], 3 - every[0]
        vals = [p[f"e{b}"] for p in f.points if p[f"e{b}"] is not None]
        rng = f" ({fmt(min(vals))} to {fmt(max(vals))})" if vals else ""
        return (f"Algorithm {a} diverged in {n} of {n} cells: no crossover can be stated, and no winner; Algorithm "
                f"{b}'s tail tracking error is finite in {len(vals)} of them{rng}.", True)  # fmt: skip
    text = " ".join(f"Algorithm {a} diverged in {div[a]} of {n} cells (counted as an infinite error)." for a in some)
    return text, False


def crossover_section(sw: Sweep, found: list[Found]) -> tuple[Section | None, str | None, list[str]]:
    """The crossovers section of ``found`` (:func:`sim.study.crossover.crossovers`), or None and why not; its findings.

    Its findings are one per key: the crossover at the first held values, and in how many of the
    held combinations it crosses, each marked by the runs it is drawn from.
    """
    if sw.algorithms != [1, 2]:
        return None, "a crossover needs both algorithms in the folders (--grid algorithm.id=1,2)", []
    keys = crossover_keys(sw)
    if not keys:
        return None, "a crossover needs a comm or sensing grid key with two or more numbers", []
    blocks, facts = [], []
    checks = folder_checks(sw)
    for key in keys:
        fs = [f for f in found if f.key == key]
        if not fs:
            blocks.append(f"### Along {short_key(key)}\n\nNo held combination has both algorithms at two values.")
            continue
        first = {k: sw.first(k) for k in fs[0].held}
        base = next((f for f in fs if all(same_value(f.held[k], v) for k, v in first.items())), fs[0])
        n_cross = sum(f.result.crosses for f in fs)
        where = _held_short(sw, base.held)
        broke, no_stating = _broke_text(base)
        head = f"Along {short_key(key)}" + (f" ({where})" if where != "-" else "") + ": "
        if no_stating:
            (fact,) = mark_convergence(rows_at(sw, base.held), [head + broke])
        elif base.result.crosses:
            # a crossover is checked as itself: its value at dt, dt/2 and dt/4 from its own runs
            fact = (f"{head}{broke + ' ' if broke else ''}Algorithm 2's tail tracking error {crossing_text(base)}; "
                    f"{_lower_text(base)}. {crossover_mark(key, crossover_check(checks, base))}")  # fmt: skip
        else:
            text = f"{head}{broke + ' ' if broke else ''}Algorithm 2's tail tracking error {crossing_text(base)}; "
            (fact,) = mark_convergence(rows_at(sw, base.held), [text + f"{_lower_text(base)}."])
        every = f"It crosses in {n_cross} of the {len(fs)} held combinations the folders hold."
        mark = crossovers_mark(checks, fs)
        every = f"{every} {mark}" if mark else every
        facts.append(f"{fact} {every}")
        rows = ["| held | crossover | lower | converged in dt |", "|---|---|---|---|"]
        rows += [
            f"| {_held_short(sw, f.held)} | {crossing_text(f)} | {_lower_text(f)} | {_cell_mark(checks, f, sw)} |"
            for f in fs
        ]
        blocks.append(f"### Along {short_key(key)}\n\n" + "\n".join(rows))
    text = (
        "Where Algorithm 2's tail tracking error (mean over the seeds) crosses Algorithm 1's, along each comm and "
        "sensing key swept, at every combination of the other keys that the folders hold with both algorithms: "
        "interpolated linearly between grid points, and bounded by where the seeds' 95 % intervals of the two "
        "errors overlap around it. A diverged cell counts as an infinite error.\n\n" + "\n\n".join(blocks)
    )
    return Section("Crossovers", text, []), None, facts
