"""``hetdat sim``'s command line (the work: :mod:`sim.engine.command`).

Registered by :mod:`sim.cli`; light on purpose: building the parser imports no numpy, Zenoh or rerun.
"""

from __future__ import annotations

from sim.args import Subparsers, lazy, scenario_args


def register(sub: Subparsers) -> None:
    """Add this package's subcommands to ``sub``, in the order ``hetdat --help`` lists them."""
    _add_sim(sub)


def _add_sim(sub: Subparsers) -> None:
    """``hetdat sim``, run by :func:`sim.engine.command.sim_command`."""
    p = sub.add_parser("sim", help="simulate a scenario in process (the vectorised engine)")
    scenario_args(p)
    p.add_argument("--out", default=None, help="output folder (default: out/<scenario name>)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the table")
    p.add_argument("--no-figure", action="store_true", help="skip trajectories.png")
    p.add_argument(
        "--force",
        action="store_true",
        help="run anyway a run refused before its start: its memory or its outputs' disk space",
    )
    check = p.add_mutually_exclusive_group()
    check.add_argument(
        "--converge",
        action="store_true",
        help="check the step down to dt/4 always (as run.converge=true; the default stops at dt/2 when it agrees)",
    )
    check.add_argument(
        "--no-check",
        action="store_true",
        help="skip the default step check (a rerun at dt/2); the summary then says the step was not checked",
    )
    p.add_argument(
        "--check-seeds",
        type=int,
        default=None,
        metavar="R",
        help="seeds the step check runs at each step when the steps draw different realizations "
        "(as run.check_seeds; default 5)",
    )
    p.set_defaults(func=lazy("sim.engine.command", "sim_command"))
