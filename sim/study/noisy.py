"""A noisy run's step check judged against its seeds' interval, where the levels draw different realizations.

With random impairments (loss, noise, drawn delays) on a link that carries a message every
step, a finer step carries more messages and so draws another realization
(:func:`sim.results.convergence.step_notes` says when): a run's change between dt and dt / 2
is then partly the step and partly chance, and a bare tolerance passes or fails by chance.
There the cell is judged on its seeds (:data:`RULE`); where the levels draw the same
realization, run by run (:func:`sim.results.convergence.judge`), as before.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sim.results.convergence import ATOL_FRACTION, TAIL_METRICS, step_notes
from sim.scenario.model import Scenario
from sim.study.stats import t_quantile_975

RULE = (
    "where a run has random impairments and its levels draw different realizations (step_notes), its cell is "
    "judged on the seeds' means: converged when, for every tail metric and each step against its half, the "
    "change of the mean is within the tolerance (relative, as for one run) or within the 95 % interval of the "
    "difference of the two means (t(0.975, n1 + n2 - 2) sqrt(s1^2/n1 + s2^2/n2)); a diverged seed fails; one "
    "seed gives no interval (the tolerance alone). Where the levels draw the same realization: run by run. A "
    "crossover of such runs has not moved when its value at dt/2 lies in its seeds' 95 % interval at dt"
)


def draws_differ(scn: Scenario) -> bool:
    """Whether ``scn``'s levels dt, dt / 2 compare different draws of its random impairments."""
    return any("different draws" in n for n in step_notes(scn, (1, 2)))


def _diff_half(a: np.ndarray, b: np.ndarray) -> float | None:
    """The 95 % half-width of ``mean(b) - mean(a)`` (None with fewer than two seeds on a side)."""
    if len(a) < 2 or len(b) < 2:
        return None
    se = math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    return t_quantile_975(len(a) + len(b) - 2) * se


def judge_seeds(dts: Sequence[float], levels: Sequence[Sequence[dict[str, Any]]], scale: float, tol: float
                ) -> dict[str, Any]:  # fmt: skip
    """A cell judged on its seeds' means at each level (coarsest first): :data:`RULE`.

    Parameters
    ----------
    dts : sequence of float
    levels : sequence of sequence of dict
        At each step, each seed's tail metrics (with ``diverged``).
    scale : float
        The reference's scale, for the floor of a relative change.
    tol : float
    """
    floor = ATOL_FRACTION * scale if math.isfinite(scale) and scale > 0 else ATOL_FRACTION
    diverged = any(bool(m.get("diverged")) for lv in levels for m in lv)
    pairs: list[dict[str, Any]] = []
    ok = not diverged
    for lo, hi in zip(levels[:-1], levels[1:], strict=True):
        for k in TAIL_METRICS:
            va = [m.get(k) for m in lo]
            vb = [m.get(k) for m in hi]
            if any(v is None or not math.isfinite(v) for v in (*va, *vb)):
                ok = False
                pairs.append({"metric": k, "change": None})
                continue
            a, b = np.array(va, float), np.array(vb, float)
            change = abs(b.mean() - a.mean())
            rel = change / max(abs(b.mean()), floor)
            half = _diff_half(a, b)
            within = rel <= tol or (half is not None and change <= half)
            ok &= bool(within)
            pairs.append({"metric": k, "mean": [float(a.mean()), float(b.mean())], "relative_change": rel,
                          "diff_ci95": half, "within": bool(within)})  # fmt: skip
    rels = [p["relative_change"] for p in pairs if p.get("relative_change") is not None]
    return {
        "dt": list(dts), "seeds": [len(lv) for lv in levels], "converged": bool(ok),
        "worst_relative_change": max(rels) if rels and len(rels) == len(pairs) else None,
        "by": "the seeds' means (the levels draw different realizations)", "pairs": pairs,
    }  # fmt: skip


def within_interval(value: float | None, interval: tuple[float | None, float | None] | None) -> bool:
    """Whether ``value`` lies in ``interval`` (False when either is unknown)."""
    if value is None or interval is None or interval[0] is None or interval[1] is None:
        return False
    return interval[0] <= value <= interval[1]


__all__ = ["RULE", "draws_differ", "judge_seeds", "within_interval"]
