"""What the sweeps' step checks say of a finding: a crossover's own check, what broke, the order of the findings.

A crossover is marked by its own check (``check.json``, :mod:`sim.study.check`): its value
at dt, dt / 2 and dt / 4, which way it moves and, where first order, the Richardson
estimate. What broke (an algorithm that diverged, a check that was skipped, a finding
that is not converged or not checked) is said first.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sim.study.check import read_check
from sim.study.crossover import Found
from sim.study.dataset import Sweep
from sim.study.grid import canon
from sim.study.report.text import fmt_x


def folder_checks(sw: Sweep) -> list[dict[str, Any]]:
    """The ``check.json`` of each folder of ``sw`` (folders without one are left out)."""
    return [c for c in (read_check(p) for p in sw.folders or [sw.path]) if c is not None]


def crossover_check(checks: Sequence[dict[str, Any]], f: Found, kind: str = "crossovers") -> dict[str, Any] | None:
    """The check of the crossover ``f`` (same key and held values), from the first folder that has one.

    ``kind`` is ``"crossovers"`` (at one tuning) or ``"envelope_crossovers"`` (each algorithm at its best).
    """
    for c in checks:
        for x in c.get(kind, []):
            if x.get("key") == f.key and _held_in(x.get("held") or {}, f.held) and x.get("values") and _same(x, f):
                return x
    return None


def _held_in(checked: dict[str, Any], held: dict[str, Any]) -> bool:
    """Whether a folder's checked crossover was held at ``held``: every key it held agrees.

    A merged data set holds more keys (one folder sweeps the layer, another does not); the keys
    the folder did not sweep are its scenario's, and its value at dt must be this one's too (:func:`_same`).
    """
    return all(k in held and canon(held[k]) == canon(v) for k, v in checked.items())


def _same(x: dict[str, Any], f: Found) -> bool:
    """Whether a check is of this crossover at dt: merged folders with more cells may move it elsewhere."""
    a, b = x["values"][0], f.result.value
    if a is None or b is None:
        return a is None and b is None
    return abs(a - b) <= 1e-9 * max(1.0, abs(b))


def _trend_text(key: str, c: dict[str, Any]) -> str:
    steps = ["dt", "dt/2", "dt/4"]
    vals = ", ".join(f"{fmt_x(key, v)} at {steps[i]}" for i, v in enumerate(c["values"]))
    t = c.get("trend") or {}
    direction = {"rises": "it rises as dt shrinks", "falls": "it falls as dt shrinks", "mixed": "it moves both ways",
                 "flat": "it does not move"}.get(t.get("direction") or "", "")  # fmt: skip
    parts = [vals + f" (dt = {c['dt'][0]:g} s)"] + ([direction] if direction else [])
    if len(c["values"]) >= 3:
        if t.get("first_order") and t.get("estimate") is not None:
            parts.append(f"first order (ratio of successive changes {t['ratio']:.2g}): Richardson estimate "
                         f"{fmt_x(key, t['estimate'])}")  # fmt: skip
        else:
            ratio = t.get("ratio")
            parts.append("not first order" + (f" (ratio of successive changes {ratio:.2g})" if ratio else "")
                          + ": no Richardson estimate")  # fmt: skip
    return "; ".join(parts)


def crossover_mark(key: str, c: dict[str, Any] | None) -> str:
    """The mark of a crossover from its own check: converged or not, with its value at each step."""
    if c is None:
        return ("[crossover NOT checked in dt: its runs were not rerun at dt/2 (a folder from before the step "
                "check, or --no-check); it belongs to forward Euler at the sweep's step]")  # fmt: skip
    if c.get("converged") is True:
        return f"[converged in dt as a crossover: {_trend_text(key, c)}; {c.get('why', '')}]"
    return f"[crossover NOT converged in dt: {c.get('why', '')}; {_trend_text(key, c)}]"


def crossovers_mark(checks: Sequence[dict[str, Any]], fs: Sequence[Found]) -> str:
    """The mark of "it crosses in k of n combinations": how many of those crossovers converged as themselves."""
    crossing = [f for f in fs if f.result.crosses]
    if not crossing:
        return ""
    got = [crossover_check(checks, f) for f in crossing]
    ok = sum(1 for c in got if c is not None and c.get("converged") is True)
    bad = sum(1 for c in got if c is not None and c.get("converged") is not True)
    none = sum(1 for c in got if c is None)
    if ok == len(crossing):
        return f"[converged in dt: each of the {ok} crossovers, checked as itself]"
    parts = ([f"{bad} NOT converged"] if bad else []) + ([f"{none} not checked"] if none else [])
    return f"[of the {len(crossing)} crossovers, checked each as itself: " + ", ".join(parts) + f", {ok} converged]"


def diverged_cells(f: Found) -> dict[int, int]:
    """For each algorithm, in how many of ``f``'s cells it diverged (a seed's error is missing: its mean is None)."""
    return {alg: sum(1 for p in f.points if p[f"e{alg}"] is None) for alg in (1, 2)}


def skipped_lead(checks: Sequence[dict[str, Any]], n_folders: int) -> list[str]:
    """The first finding when a folder's step check was skipped: every finding of it is unchecked."""
    skip = [c for c in checks if c.get("how") == "skipped"]
    if not skip:
        return []
    why = "; ".join(sorted({str(c.get("why")) for c in skip}))
    of = "" if len(skip) == n_folders else f" in {len(skip)} of the {n_folders} folders"
    return [f"The step check was skipped{of} ({why}): every finding drawn from those runs below is unchecked in dt, "
            "a number of forward Euler at the sweep's step."]  # fmt: skip


RANK = (("diverge", 0), ("NOT converged", 1), ("NOT checked", 2), ("not checked", 2))


def broken_first(findings: Sequence[str]) -> list[str]:
    """``findings`` with what broke first: divergence, then not converged, then not checked (stable)."""

    def rank(s: str) -> int:
        return min((r for word, r in RANK if word in s), default=3)

    return sorted(findings, key=rank)
