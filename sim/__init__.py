"""Whole runs, one subpackage per job: scenario, engine, results, record, net, study, bench; demo and the CLI on top.

The public Python API is the names in ``__all__`` (:mod:`sim.api`): :func:`~sim.api.load`,
:func:`~sim.api.check`, :func:`~sim.api.simulate`, :func:`~sim.api.sweep`, :func:`~sim.api.run`,
:func:`~sim.api.report`, and :class:`~sim.api.Scenario`, :class:`~sim.api.Result`,
:class:`~sim.api.Rows`, :class:`~sim.api.ScenarioError`. They are kept stable; everything else in
``sim`` (every module, every other name) is internal and may change.

``import sim`` imports none of them: each is imported from :mod:`sim.api` when first used (PEP 562),
so ``hetdat --help`` and the agent process, which import ``sim``'s subpackages, load no numpy,
numba or Zenoh through it.

The layers and what may import what: ``docs/architecture.md``.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Result", "Rows", "Scenario", "ScenarioError", "check", "load", "report", "run", "simulate", "sweep"]


def __getattr__(name: str) -> Any:
    """The public name ``name``, imported from :mod:`sim.api` on first use."""
    if name in __all__:
        from sim import api

        value = getattr(api, name)
        globals()[name] = value  # found directly from now on
        return value
    raise AttributeError(f"module 'sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
