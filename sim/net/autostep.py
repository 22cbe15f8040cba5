"""``run.dt = "auto"`` for a networked run: the step chosen in process, then given to every agent.

The in-process engine is the networked run's twin, so the search of
:func:`sim.engine.autostep.choose` runs there; every agent process then loads the file with
``--set run.dt=<chosen>``. That is the chosen level itself only when loading the file at the
chosen step gives the level the search ran (its levels are rescaled from the first one, so a count
given in steps keeps its duration in seconds, where an agent loading the file at the chosen step
would keep the count): :func:`same_level` compares every step-counted field, and a file where
they differ is refused with the fix.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario, load


def step_counts(scn: Scenario) -> list[tuple[Any, ...]]:
    """Every field of ``scn`` counted in steps that changes what a run computes: agents' holds, links' intervals."""
    out: list[tuple[Any, ...]] = [(a.id, a.period, a.offset) for a in scn.agents]
    out += [(lk.channel, lk.src, lk.dst, lk.model.every, lk.src_period, lk.src_offset) for lk in scn.links()]
    return out


def same_level(searched: Scenario, loaded: Scenario) -> bool:
    """Whether the file loaded at the chosen step is the level the search ran (same step and step counts)."""
    return searched.run.dt == loaded.run.dt and step_counts(searched) == step_counts(loaded)


def choose_networked(
    scenario: str | Path, overrides: Sequence[str], say: Callable[[str], None]
) -> tuple[list[str], dict[str, Any]]:
    """The ``--set`` items that give every agent the chosen step, and the ``dt_choice`` record.

    Raises
    ------
    ScenarioError
        When no step passes (the record's table is printed first), or when the agents loading the
        file at the chosen step would not run the level the search chose.
    """
    from sim.engine.autostep import choose, print_no_step

    sets = list(overrides)
    tol = load(scenario, sets).run.converge_tolerance
    say(f'hetdat run: run.dt = "auto": choosing the step in process (the networked run\'s twin), tolerance {tol:g}')
    choice, found = choose(lambda dt: load(scenario, [*sets, f"run.dt={dt!r}"]), tol,
                           lambda line: say(f'hetdat run: run.dt = "auto": {line}'))  # fmt: skip
    block = choice.block()
    if found is None:
        print_no_step(block)
        raise ScenarioError(
            f'run.dt = "auto": no step agrees with its half (the finest tried is {block["finest_tried"]:g} s): '
            "there is no step to run at; give run.dt as a number to run anyway"
        )
    chosen = found[0]
    item = f"run.dt={chosen.run.dt!r}"
    if not same_level(chosen, load(scenario, [*sets, item])):
        raise ScenarioError(
            f'run.dt = "auto": the chosen step is {chosen.run.dt:g} s, but this file gives a hold or an interval in '
            "steps, which an agent loading it at that step would keep as a count, not as a duration: give those in "
            f"seconds (period_s, every_s, run.control_period_s), or run with --set {item} as it is"
        )
    say(f'hetdat run: run.dt = "auto": chose {chosen.run.dt:g} s (it agreed with {chosen.run.dt / 2:g} s in process)')
    return [*sets, item], block
