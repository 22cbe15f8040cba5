"""The Zenoh session flags ``--connect``, ``--listen`` and ``--mode``, defined once for every parser that takes them.

``hetdat agent`` takes all three, ``hetdat router`` its ``--listen`` and the
live recorder (``python -m sim.record live``) ``--connect`` and ``--mode``;
each names them in the order its help has always listed them. Only argparse is
imported, so building a parser stays cheap.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

CONNECT_HELP = "router or peer endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)"
LISTEN_HELP = "endpoint to listen on (peer-to-peer runs)"
MODE_HELP = "Zenoh session mode"
MODES = ("client", "peer")
ZENOH_ARGS = ("connect", "listen", "mode")


def add_zenoh_args(
    parser: argparse.ArgumentParser,
    which: Sequence[str] = ZENOH_ARGS,
    *,
    required: bool = False,
    connect_help: str = CONNECT_HELP,
    listen_help: str = LISTEN_HELP,
) -> None:
    """Add the Zenoh session flags named in ``which`` to ``parser``, in that order.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    which : sequence of {"connect", "listen", "mode"}
        The flags to add, in the order they are added (and listed by ``--help``).
    required : bool
        Whether ``--connect`` must be given (the live recorder's must).
    connect_help, listen_help : str
        The help of ``--connect`` and ``--listen``, where a command says more than the default.

    Raises
    ------
    ValueError
        For a name in ``which`` that is none of the three.
    """
    for name in which:
        if name == "connect":
            parser.add_argument(
                "--connect", action="append", required=required, default=None, metavar="ENDPOINT", help=connect_help
            )
        elif name == "listen":
            parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help=listen_help)
        elif name == "mode":
            parser.add_argument("--mode", choices=MODES, default="client", help=MODE_HELP)
        else:
            raise ValueError(f"no Zenoh flag {name!r}; known: {', '.join(ZENOH_ARGS)}")
