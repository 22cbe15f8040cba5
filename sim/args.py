"""What every subcommand's parser shares: the scenario arguments, the lazy handler, the subparsers type.

Light on purpose: each package's ``cli`` module registers its commands with these,
and building ``hetdat``'s parser must import no numpy, Zenoh or rerun.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable

Subparsers = argparse._SubParsersAction  # what add_subparsers returns


def scenario_args(p: argparse.ArgumentParser) -> None:
    """The positional scenario file and the repeatable ``--set KEY=VALUE``."""
    p.add_argument("scenario", help="scenario file (TOML), e.g. examples/paper.toml")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one scenario value, e.g. --set run.dt=2e-4 (repeatable)",
    )


def lazy(module: str, name: str) -> Callable[[argparse.Namespace], int]:
    """A handler that imports ``module`` only when its command runs, then calls ``module.name(args)``."""

    def call(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module), name)(args)

    return call
