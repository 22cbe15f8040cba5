"""The ``hetdat`` command line: ``sim | run | router | agent | secrets | record | view | bench | demo``.

Every command line of the project lives here, one function per subcommand
(:data:`COMMANDS`, in the order ``--help`` lists them); the work is done by the
module each subcommand names, imported only when that subcommand runs (so
``hetdat sim`` never imports Zenoh or rerun, and building the parser imports
none of them). Bad input is one line on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import errno
import sys
from collections.abc import Callable, Sequence

from router.security import add_security_args
from sim.zenoh_args import add_zenoh_args

EXIT_BAD_INPUT = 2
Subparsers = argparse._SubParsersAction  # what add_subparsers returns

_EPILOG = """\
examples:
  hetdat sim examples/paper.toml                      # the paper's example, in process
  hetdat sim examples/paper.toml --set algorithm.id=2 --set algorithm.mode=robust
  hetdat run examples/paper-filter.toml --out out/run # one OS process per agent, over Zenoh
  hetdat bench engine --json
Any scenario value can be overridden with --set KEY=VALUE (a TOML value; bare words are strings),
e.g. --set run.dt=2e-4, --set graph.kind=ring, --set agents.5.beta=30.
"""


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario file (TOML), e.g. examples/paper.toml")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one scenario value, e.g. --set run.dt=2e-4 (repeatable)",
    )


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


def _add_sim(sub: Subparsers) -> None:
    """``hetdat sim``, run by :func:`sim.engine.command.sim_command`."""
    p = sub.add_parser("sim", help="simulate a scenario in process (the vectorised engine)")
    _scenario_args(p)
    p.add_argument("--out", default=None, help="output folder (default: out/<scenario name>)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the table")
    p.add_argument("--no-figure", action="store_true", help="skip trajectories.png")
    p.add_argument("--force", action="store_true", help="try a team this machine likely cannot hold (see README)")
    p.add_argument(
        "--converge",
        action="store_true",
        help="rerun at dt/2 and dt/4 (durations kept in seconds) and write the convergence block (as run.converge)",
    )
    p.set_defaults(func=_lazy("sim.engine.command", "sim_command"))


def _add_run(sub: Subparsers) -> None:
    """``hetdat run``, run by :func:`sim.net.commands.run_command`."""
    p = sub.add_parser("run", help="run a scenario as one OS process per agent over Zenoh")
    _scenario_args(p)
    p.add_argument("--force", action="store_true", help="try a team this machine likely cannot run (see README)")
    p.add_argument("--out", default=None, help="output folder (default: out/<scenario name>-run)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the table")
    p.add_argument("--topology", choices=("router", "peer"), default="router", help="through a router or peer to peer")
    p.add_argument("--run-id", default=None, help="key prefix hetdat/<run-id>/... (default: a fresh id)")
    p.add_argument("--router-listen", default="tcp/127.0.0.1:0", help="router endpoint (port 0 picks a free port)")
    p.add_argument("--no-record", action="store_true", help="do not start the rerun recorder")
    p.add_argument(
        "--record-max-mb",
        type=float,
        default=None,
        metavar="MB",
        help="the recording's size budget (default 1024 MB); the recorder also stops with 256 MB left on the disk",
    )
    sec = p.add_mutually_exclusive_group()
    sec.add_argument(
        "--secure",
        dest="secure",
        action="store_true",
        default=None,
        help="the default: every process logs in with its own generated credentials and the router lets each do "
        "only what its role needs (peer to peer, with no router: every link authenticated, no access control)",
    )
    sec.add_argument("--insecure", dest="secure", action="store_false", help="no authentication, no access control")
    p.add_argument("--tls", action="store_true", help="mutual TLS on every link too (generated CA and certificates)")
    p.add_argument(
        "--share",
        action="store_true",
        help="let the umask decide who may read the run's folder (a secure run's is otherwise 0700: its recording "
        "and logs hold the run's telemetry); secrets/, run.json and the agents' files stay 0600 either way",
    )
    p.set_defaults(func=_lazy("sim.net.commands", "run_command"))


def _add_check(sub: Subparsers) -> None:
    """``hetdat check``, run by :func:`sim.scenario.check.check_command`."""
    p = sub.add_parser(
        "check", help="validate a scenario and print it resolved (agents, graph, eps, warnings) without running it"
    )
    _scenario_args(p)
    p.add_argument("--json", action="store_true", help="print the resolved scenario as JSON")
    p.set_defaults(func=_lazy("sim.scenario.check", "check_command"))


def _add_compose(sub: Subparsers) -> None:
    """``hetdat compose``, run by :func:`sim.net.compose.compose_command`."""
    p = sub.add_parser(
        "compose",
        help="write docker compose file(s) for a scenario: one host, or one per host of a hosts file, "
        "each with only its own agents' credentials",
    )
    _scenario_args(p)
    p.add_argument(
        "--hosts", default=None, metavar="FILE", help="TOML: router = HOST, address = ADDR, [hosts] HOST = [ids]"
    )
    p.add_argument("--out", default=None, help="folder for the compose file(s) (default: out/<scenario name>-compose)")
    p.add_argument("--run", dest="run_id", default="compose", help="run id of the deployment (default compose)")
    p.add_argument("--image", default="hetdat:latest", help="the image every service runs (default hetdat:latest)")
    p.add_argument("--port", type=int, default=7447, help="the router's port, published on its host (default 7447)")
    p.add_argument("--build", default=None, metavar="CONTEXT", help="also a build: CONTEXT for the image")
    p.add_argument(
        "--one-shot-secrets",
        action="store_true",
        help="one host: a service makes fresh secrets into a named volume at each up (the shipped docker-compose.yml)",
    )
    p.set_defaults(func=_lazy("sim.net.compose", "compose_command"))


def _add_assemble(sub: Subparsers) -> None:
    """``hetdat assemble``, run by :func:`sim.net.commands.assemble_command`."""
    p = sub.add_parser(
        "assemble", help="rebuild a networked run's summary.json, trajectory.npz and figure from its agent files"
    )
    p.add_argument("dir", help="run folder (holding agents/agent-<id>.npz and run.json), or a folder of agent files")
    p.add_argument("--scenario", default=None, help="scenario file, when the folder has no run.json")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override, as for run"
    )
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the table")
    p.add_argument("--no-figure", action="store_true", help="skip trajectories.png")
    p.set_defaults(func=_lazy("sim.net.commands", "assemble_command"))


def _add_router(sub: Subparsers) -> None:
    """``hetdat router``, run by :func:`router.server.router_command`."""
    p = sub.add_parser("router", help="run a Zenoh router (Python, router mode)")
    add_zenoh_args(p, ("listen",), listen_help="endpoint to listen on (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--config", default=None, help="Zenoh JSON5 configuration file to start from")
    add_security_args(p, credentials=False, users=True)
    p.add_argument("--acl", default=None, metavar="FILE", help="access_control block (JSON5), e.g. from hetdat secrets")
    p.set_defaults(func=_lazy("router.server", "router_command"))


def _add_agent(sub: Subparsers) -> None:
    """``hetdat agent``, run by :func:`sim.net.commands.agent_command`."""
    p = sub.add_parser("agent", help="run one agent of a scenario as this process")
    _scenario_args(p)
    p.add_argument("--id", type=int, required=True, help="the agent's id in the scenario")
    add_zenoh_args(p)
    p.add_argument("--run", dest="run_id", default="default", help="run id: keys are hetdat/<run>/...")
    p.add_argument("--out", default=None, help="folder for this agent's own trajectory file")
    p.add_argument(
        "--rejoin",
        action="store_true",
        help="come back into a realtime run under way (after this agent was lost): resume from its last "
        "sample in its --out folder, on the run's clock; its neighbours take it back",
    )
    add_security_args(p, credentials=True, users=True)
    p.set_defaults(func=_lazy("sim.net.commands", "agent_command"))


def _add_secrets(sub: Subparsers) -> None:
    """``hetdat secrets``, run by :func:`sim.net.commands.secrets_command`."""
    p = sub.add_parser("secrets", help="write a run's credentials, users file and access control (and certificates)")
    _scenario_args(p)
    p.add_argument("--run", dest="run_id", default="default", help="run id the access control is for")
    p.add_argument("--out", required=True, help="folder for the secrets (created, mode 0700)")
    p.add_argument("--tls", action="store_true", help="also a CA and a certificate per process")
    p.add_argument(
        "--host",
        action="append",
        default=None,
        metavar="NAME",
        help="with --tls: a name or address clients reach the router by (default 127.0.0.1; repeatable)",
    )
    p.set_defaults(func=_lazy("sim.net.commands", "secrets_command"))


def _add_record(sub: Subparsers) -> None:
    """``hetdat record``, run by :func:`sim.record.convert.record_command`."""
    p = sub.add_parser("record", help="write recording.rrd for a finished run folder (sim or run)")
    p.add_argument("dir", help="run folder holding trajectory.npz or the agents' files")
    p.set_defaults(func=_lazy("sim.record.convert", "record_command"))


def _add_view(sub: Subparsers) -> None:
    """``hetdat view``, run by :func:`sim.record.view.view_command`."""
    p = sub.add_parser("view", help="open a run folder's recording.rrd in the rerun viewer")
    p.add_argument("dir", help="run folder holding recording.rrd")
    p.set_defaults(func=_lazy("sim.record.view", "view_command"))


def _add_sweep(sub: Subparsers) -> None:
    """``hetdat sweep``, run by :func:`sim.study.sweep.sweep_command`."""
    p = sub.add_parser("sweep", help="run a grid of experiments in process (batched, parallel, resumable)")
    _scenario_args(p)
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a grid key (any --set key) and its values, e.g. --grid network.comm.loss.p=0,0.1,0.3 (repeatable; "
        "replaces the scenario's [sweep] grid key of that name); a value may be a TOML array: "
        "--grid 'network.links=[],[{from=3,to=4,channel=\"comm\",loss={p=0.8}}]'; new values or seeds on an "
        "existing --out add runs to it",
    )
    p.add_argument("--repeat", type=int, default=None, help="seeds per cell: run.seed + 0..K-1 (default 1)")
    p.add_argument("--jobs", type=int, default=None, help="processes for the batches (default: all cores)")
    p.add_argument("--batch-size", type=int, default=None, help="distinct runs per engine batch, at most; each "
                   "batch is written when it ends (default 4)")  # fmt: skip
    p.add_argument(
        "--networked", action="store_true", help="each cell as a lockstep multi-process run, checked against its twin"
    )
    p.add_argument(
        "--cluster", default=None, metavar="ADDRESS", help="Dask scheduler to run the batches on (tcp://host:8786)"
    )
    p.add_argument("--out", default=None, help="sweep folder (default: out/<scenario name>-sweep)")
    p.add_argument("--force", action="store_true", help="start over a folder that holds another sweep")
    p.add_argument(
        "--converge",
        action="store_true",
        help="check every distinct run at dt/2 and dt/4 (as run.converge=true); fills the converged column",
    )
    p.set_defaults(func=_lazy("sim.study.sweep", "sweep_command"))


def _add_report(sub: Subparsers) -> None:
    """``hetdat report``, run by :func:`sim.study.report.report_command`."""
    p = sub.add_parser("report", help="write report.md and its figures for one or more sweep folders")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="sweep folder(s); the report goes into the first")
    p.add_argument("--out", default=None, help="folder for report.md and the figures (default: the first DIR)")
    p.set_defaults(func=_lazy("sim.study.report", "report_command"))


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
    p.set_defaults(func=_lazy("sim.bench.command", "bench_command"))


def _add_demo(sub: Subparsers) -> None:
    """``hetdat demo``, run by :func:`sim.demo.demo_command`."""
    p = sub.add_parser("demo", help="the paper's example under both algorithms, with a comparison report")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.set_defaults(func=_lazy("sim.demo", "demo_command"))


COMMANDS: tuple[Callable[[Subparsers], None], ...] = (
    _add_check,
    _add_sim,
    _add_run,
    _add_assemble,
    _add_router,
    _add_agent,
    _add_secrets,
    _add_compose,
    _add_record,
    _add_view,
    _add_sweep,
    _add_report,
    _add_bench,
    _add_demo,
)
"""Each subcommand's parser, in the order ``hetdat --help`` lists them."""


def _lazy(module: str, name: str) -> Callable[[argparse.Namespace], int]:
    def call(args: argparse.Namespace) -> int:
        import importlib

        return importlib.import_module(module).__getattribute__(name)(args)

    return call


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
