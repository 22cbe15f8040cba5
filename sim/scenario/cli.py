"""``hetdat check``'s command line (the work: :mod:`sim.scenario.check`).

Registered by :mod:`sim.cli`; light on purpose: building the parser imports no numpy, Zenoh or rerun.
"""

from __future__ import annotations

from sim.args import Subparsers, lazy, scenario_args


def register(sub: Subparsers) -> None:
    """Add this package's subcommands to ``sub``, in the order ``hetdat --help`` lists them."""
    _add_check(sub)


def _add_check(sub: Subparsers) -> None:
    """``hetdat check``, run by :func:`sim.scenario.check.check_command`."""
    p = sub.add_parser(
        "check", help="validate a scenario and print it resolved (agents, graph, eps, warnings) without running it"
    )
    scenario_args(p)
    p.add_argument("--json", action="store_true", help="print the resolved scenario as JSON")
    p.set_defaults(func=lazy("sim.scenario.check", "check_command"))
