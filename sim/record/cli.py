"""``hetdat record`` and ``hetdat view``'s command lines.

Registered by :mod:`sim.cli`; light on purpose: building the parser imports no numpy, Zenoh or rerun.
"""

from __future__ import annotations

from sim.args import Subparsers, lazy


def register(sub: Subparsers) -> None:
    """Add this package's subcommands to ``sub``, in the order ``hetdat --help`` lists them."""
    _add_record(sub)
    _add_view(sub)


def _add_record(sub: Subparsers) -> None:
    """``hetdat record``, run by :func:`sim.record.convert.record_command`."""
    p = sub.add_parser("record", help="write recording.rrd for a finished run folder (sim or run)")
    p.add_argument("dir", help="run folder holding trajectory.npz or the agents' files")
    p.set_defaults(func=lazy("sim.record.convert", "record_command"))


def _add_view(sub: Subparsers) -> None:
    """``hetdat view``, run by :func:`sim.record.view.view_command`."""
    p = sub.add_parser("view", help="open a run folder's recording.rrd in the rerun viewer")
    p.add_argument("dir", help="run folder holding recording.rrd")
    p.set_defaults(func=lazy("sim.record.view", "view_command"))
