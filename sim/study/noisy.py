"""A noisy run's step check judged against its seeds' interval, where the levels draw different realizations.

With random impairments (loss, noise, drawn delays) on a link that carries a message every
step, a finer step carries more messages and so draws another realization
(:func:`sim.results.convergence.same_realization` says when): a run's change between dt and
dt / 2 is then partly the step and partly chance, and a bare tolerance passes or fails by
chance. There the cell is judged on its seeds by the rule ``hetdat sim`` uses
(:func:`sim.results.convergence.judge_seeds`); where the levels draw the same realization,
run by run (:func:`sim.results.convergence.judge`), as before.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sim.results.convergence import SEEDS_RULE, same_realization
from sim.results.convergence import judge_seeds as judge_levels
from sim.scenario.model import Scenario

RULE = (
    "where a run has random impairments and its levels draw different realizations, its cell is judged on its "
    f"seeds: {SEEDS_RULE}; a diverged seed fails. Where the levels draw the same realization: run by run. A "
    "crossover of such runs has not moved when its value at dt/2 lies in its seeds' 95 % interval at dt"
)


def draws_differ(scn: Scenario) -> bool:
    """Whether ``scn``'s levels dt, dt / 2 compare different draws of its random impairments."""
    return not same_realization(scn, (1, 2))


def judge_seeds(
    dts: Sequence[float], levels: Sequence[Sequence[dict[str, Any]]], scale: float, tol: float
) -> dict[str, Any]:
    """A cell judged on its seeds' means at each level (coarsest first), as ``hetdat sim`` judges a noisy run.

    Parameters
    ----------
    dts : sequence of float
    levels : sequence of sequence of dict
        At each step, each seed's tail metrics (with ``diverged``), the same seeds in the same order.
    scale : float
        The reference's scale, for the floor of a relative change.
    tol : float
    """
    block = judge_levels(dts, levels, scale, tol)
    return {**block, "by": "the seeds' means (the levels draw different realizations)"}


def within_interval(value: float | None, interval: tuple[float | None, float | None] | None) -> bool:
    """Whether ``value`` lies in ``interval`` (False when either is unknown)."""
    if value is None or interval is None or interval[0] is None or interval[1] is None:
        return False
    return interval[0] <= value <= interval[1]


__all__ = ["RULE", "draws_differ", "judge_seeds", "within_interval"]
