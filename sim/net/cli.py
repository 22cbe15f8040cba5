"""The command lines of networked runs: ``run``, ``assemble``, ``router``, ``agent``, ``secrets``, ``compose``.

Registered by :mod:`sim.cli`; light on purpose: building the parser imports no numpy, Zenoh or rerun.
"""

from __future__ import annotations

from router.security import add_security_args
from sim.args import Subparsers, lazy, scenario_args
from sim.zenoh_args import add_zenoh_args


def register(sub: Subparsers) -> None:
    """Add this package's subcommands to ``sub``, in the order ``hetdat --help`` lists them."""
    _add_run(sub)
    _add_assemble(sub)
    _add_router(sub)
    _add_agent(sub)
    _add_secrets(sub)
    _add_compose(sub)


def _add_run(sub: Subparsers) -> None:
    """``hetdat run``, run by :func:`sim.net.commands.run_command`."""
    p = sub.add_parser("run", help="run a scenario as one OS process per agent over Zenoh")
    scenario_args(p)
    p.add_argument(
        "--force",
        action="store_true",
        help="run anyway what the checks before the start refuse: a team too big, a realtime rate beyond this "
        "machine's measured capacity (hetdat check prints it), outputs beyond the free disk space",
    )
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
    p.set_defaults(func=lazy("sim.net.commands", "run_command"))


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
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="first collect the agents' files of run --run over Zenoh (agents started with --send-results), "
        "until every agent has finished or been lost; then assemble",
    )
    p.add_argument("--run", dest="run_id", default=None, help="with --connect: the run id to collect")
    add_security_args(p, credentials=True, users=False)
    p.set_defaults(func=lazy("sim.net.commands", "assemble_command"))


def _add_router(sub: Subparsers) -> None:
    """``hetdat router``, run by :func:`router.server.router_command`."""
    p = sub.add_parser("router", help="run a Zenoh router (Python, router mode)")
    add_zenoh_args(p, ("listen",), listen_help="endpoint to listen on (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--config", default=None, help="Zenoh JSON5 configuration file to start from")
    add_security_args(p, credentials=False, users=True)
    p.add_argument("--acl", default=None, metavar="FILE", help="access_control block (JSON5), e.g. from hetdat secrets")
    p.set_defaults(func=lazy("router.server", "router_command"))


def _add_agent(sub: Subparsers) -> None:
    """``hetdat agent``, run by :func:`sim.net.commands.agent_command`."""
    p = sub.add_parser("agent", help="run one agent of a scenario as this process")
    scenario_args(p)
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
    p.add_argument(
        "--await-recorder",
        action="store_true",
        help="take step 0 only once the run's live recorder is subscribed (within run.timeout_s)",
    )
    p.add_argument(
        "--send-results",
        action="store_true",
        help="at the end send this agent's files to the run's collector (hetdat assemble --connect); "
        "step 0 waits for the collector too",
    )
    add_security_args(p, credentials=True, users=True)
    p.set_defaults(func=lazy("sim.net.commands", "agent_command"))


def _add_secrets(sub: Subparsers) -> None:
    """``hetdat secrets``, run by :func:`sim.net.commands.secrets_command`."""
    p = sub.add_parser("secrets", help="write a run's credentials, users file and access control (and certificates)")
    scenario_args(p)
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
    p.set_defaults(func=lazy("sim.net.commands", "secrets_command"))


def _add_compose(sub: Subparsers) -> None:
    """``hetdat compose``, run by :func:`sim.net.compose.compose_command`."""
    p = sub.add_parser(
        "compose",
        help="write docker compose file(s) for a scenario: one host, or one per host of a hosts file, "
        "each with only its own agents' credentials",
    )
    scenario_args(p)
    p.add_argument(
        "--hosts", default=None, metavar="FILE", help="TOML: router = HOST, address = ADDR, [hosts] HOST = [ids]"
    )
    p.add_argument("--out", default=None, help="folder for the compose file(s) (default: out/<scenario name>-compose)")
    p.add_argument(
        "--run",
        dest="run_id",
        default=None,
        help="run id of the deployment (default: a fresh compose-<hex>; 'compose' with --one-shot-secrets)",
    )
    p.add_argument("--image", default="hetdat:latest", help="the image every service runs (default hetdat:latest)")
    p.add_argument("--port", type=int, default=7447, help="the router's port, published on its host (default 7447)")
    p.add_argument("--build", default=None, metavar="CONTEXT", help="also a build: CONTEXT for the image")
    p.add_argument(
        "--one-shot-secrets",
        action="store_true",
        help="one host: a service makes fresh secrets into a named volume at each up (the shipped docker-compose.yml)",
    )
    p.set_defaults(func=lazy("sim.net.compose", "compose_command"))
