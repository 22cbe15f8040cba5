"""The ``hetdat`` command line: ``sim | run | router | agent | secrets | record | view | bench | demo``.

The one entry point. Each package registers its own subcommands' parsers (its
``cli`` module's ``register``; ``hetdat demo``'s is :func:`sim.demo.register`),
called here in :data:`COMMANDS`' order; the work is done by the module each
subcommand names, imported only when that subcommand runs (so ``hetdat sim``
never imports Zenoh or rerun, and building the parser imports none of them).
Bad input is one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import errno
import sys
from collections.abc import Callable, Sequence

from sim import demo
from sim.args import Subparsers
from sim.bench import cli as bench_cli
from sim.engine import cli as engine_cli
from sim.net import cli as net_cli
from sim.record import cli as record_cli
from sim.scenario import cli as scenario_cli
from sim.study import cli as study_cli

EXIT_BAD_INPUT = 2

COMMANDS: tuple[Callable[[Subparsers], None], ...] = (
    scenario_cli.register,  # check
    engine_cli.register,  # sim
    net_cli.register,  # run, assemble, router, agent, secrets, compose
    record_cli.register,  # record, view
    study_cli.register,  # sweep, report
    bench_cli.register,  # bench
    demo.register,  # demo
)
"""Each package's registering function, in the order ``hetdat --help`` lists their subcommands."""

_EPILOG = """\
examples:
  hetdat sim examples/paper.toml                      # the paper's example, in process
  hetdat sim examples/paper.toml --set algorithm.id=2 --set algorithm.mode=robust
  hetdat run examples/paper-filter.toml --out out/run # one OS process per agent, over Zenoh
  hetdat bench engine --json
Any scenario value can be overridden with --set KEY=VALUE (a TOML value; bare words are strings),
e.g. --set run.dt=2e-4, --set graph.kind=ring, --set agents.5.beta=30.
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="hetdat",
        description="Heterogeneous distributed average tracking (Rahili and Ren): simulate it in process, "
        "run it as one OS process per agent over Eclipse Zenoh, record and compare.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hetdat`` console script; returns the exit code."""
    from sim.scenario.fields import ScenarioError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        return _fail(args.command, str(exc))
    except MemoryError:
        # sim.scenario.budget refuses what it expects not to fit; this is what it did not foresee.
        return _fail(args.command, "run: out of memory; raise run.sample_dt or shorten run.T (or run fewer agents)")
    except OSError as exc:
        # A file the command could not read or write (disk full, permission, a folder gone): its path and
        # errno, not a traceback. The writers name their files themselves; this is the rest.
        where = f"{exc.filename!r}: " if exc.filename is not None else ""
        code = errno.errorcode.get(exc.errno or 0)
        text = exc.strerror or str(exc) or type(exc).__name__
        return _fail(args.command, f"{where}{text}{f', {code}' if code else ''}")
    except KeyboardInterrupt:
        print(f"hetdat {args.command}: interrupted", file=sys.stderr)
        return 130


def _fail(command: str, message: str) -> int:
    """Print ``message`` as one line on stderr; return the exit code of bad input."""
    print(f"hetdat {command}: {' '.join(message.splitlines())}", file=sys.stderr)
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
