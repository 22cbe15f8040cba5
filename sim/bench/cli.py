"""``hetdat bench``'s command line (the work: :mod:`sim.bench.command`).

Registered by :mod:`sim.cli`; light on purpose: building the parser imports no numpy, Zenoh or rerun.
"""

from __future__ import annotations

from sim.args import Subparsers, lazy


def register(sub: Subparsers) -> None:
    """Add this package's subcommands to ``sub``, in the order ``hetdat --help`` lists them."""
    _add_bench(sub)


def _add_bench(sub: Subparsers) -> None:
    """``hetdat bench``, run by :func:`sim.bench.command.bench_command`."""
    p = sub.add_parser("bench", help="benchmarks: medians of several runs, as JSON or a table")
    p.add_argument(
        "what",
        choices=("engine", "net", "sweep", "starts", "load"),
        help="engine: in-process simulator; net: Zenoh runtime; sweep: an in-process 48-cell sweep; "
        "starts: K consecutive short networked starts, each judged (does every one come up?); "
        "load: realtime deadlines, losses and capacity of many agents through one router",
    )
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--repeats", type=int, default=5, help="runs per measurement (median reported)")
    p.add_argument("--quick", action="store_true", help="shorter workloads, for a smoke test")
    g = p.add_argument_group("bench starts")
    g.add_argument("--runs", type=int, default=50, help="consecutive starts (default 50)")
    g.add_argument("--topology", choices=("peer", "router"), default="peer", help="default peer")
    g.add_argument("--workload", choices=("agents", "pattern"), default="agents", help="agents (default): the "
                   "scenario's agents; pattern: bench net's 6 message-pattern processes")  # fmt: skip
    g.add_argument("--scenario", default=None, help="scenario file (default examples/paper-filter.toml)")
    g.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override")
    g.add_argument("--T", type=float, default=0.5, help="run.T of each start, s (default 0.5)")
    g.add_argument("--hang-after", type=float, default=8.0, help="s before an agent not up is dumped (default 8)")
    g.add_argument("--no-dump", action="store_true", help="no stack dumps of hung agents")
    g.add_argument("--no-retry", action="store_true", help="do not retry a start that failed")
    g.add_argument("--out", default=None, help="folder for the runs (default: temporary; failed ones are kept)")
    g.add_argument("--keep", action="store_true", help="keep the folders of the starts that came up too")
    g = p.add_argument_group("bench load")
    g.add_argument("--agents", type=int, default=32, help="agents of the generated scenario (default 32)")
    g.add_argument("--seconds", type=float, default=60.0, help="length of the main run, s (default 60)")
    g.add_argument("--rate", type=float, default=100.0, help="step rate of the main run, Hz (default 100)")
    g.add_argument("--probe-seconds", type=float, default=5.0, help="length of each capacity probe, s (default 5)")
    g.add_argument("--probes", type=int, default=6, help="capacity probes per search, at most (default 6; 0: none)")
    p.set_defaults(func=lazy("sim.bench.command", "bench_command"))
