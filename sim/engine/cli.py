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
    p.add_argument("--force", action="store_true", help="try a team this machine likely cannot hold (see README)")
    p.add_argument(
        "--converge",
        action="store_true",
        help="rerun at dt/2 and dt/4 (durations kept in seconds) and write the convergence block (as run.converge)",
    )
    p.set_defaults(func=lazy("sim.engine.command", "sim_command"))
