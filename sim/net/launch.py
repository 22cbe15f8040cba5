"""Networked runs: a Zenoh router, one OS process per agent and the recorder; stopping them all.

``hetdat run SCENARIO`` (:func:`run_command`) starts, each in its own process
group (``start_new_session=True``):

- a router, ``hetdat router --listen ENDPOINT`` (``--topology router``, the
  default), or none (``--topology peer``: every agent listens on its own loopback
  port and connects to the agents started before it);
- one ``hetdat agent SCENARIO --id I`` per agent;
- the recorder ``python -m sim.record live`` (skipped with ``--no-record``; a
  recorder that fails or is absent is a warning, never the run's failure).
  Through a router it starts before the agents, which wait (at most 30 s) for
  its liveliness token, so it misses nothing; peer to peer it is a client of
  the agents' own endpoints, so it starts once they listen.

It waits for the agents, then assembles a :class:`sim.engine.batch.Result` from the
files the agents wrote themselves (``agents/agent-<id>.npz``) and writes the
same outputs as ``hetdat sim`` (``summary.json``, ``trajectory.npz``,
``trajectories.png``) with a ``network`` block (and, in realtime mode, a
``realtime`` block) added to the summary. SIGINT or SIGTERM stops every child
within 2 s (SIGTERM to each group, SIGKILL after a grace period) and still
writes what was run, marked incomplete. Children also get SIGTERM if the
launcher itself dies (``PR_SET_PDEATHSIG`` on Linux), so no process outlives a run.

**Router loss.** Every client (agents, recorder, the launcher's own sessions)
reconnects to its router by itself (:func:`agents.transport.zenoh_config`). If the
router the launcher started dies during the run, :class:`RouterSupervisor`
restarts it once (``router_restarts``) on the same endpoint with the same
credentials and ACL, and says so on stderr. The summary's ``faults`` block lists
``router_outages`` (merged from the agents' own records, :func:`merge_router_outages`)
and ``router_restarts``; a realtime run with an outage is ``degraded``, a lockstep
run that completed is not (it waited the outage out: its result is the
in-process one). ``recording`` says how much of the run's telemetry the live
recording holds (:func:`recording_block`), with a warning when it is short.

The router is confirmed by its own log line (:func:`wait_router`), not by a
connection to its port: a fixed ``--router-listen`` port that another process
holds (another run's router, say) is one line and exit 2, where it used to let
the agents join that other router; port 0 picks a free port and retries.

**Authenticated runs** (``--secure``, the default; ``--insecure`` turns it off):
:func:`write_secrets` writes, per run, in ``OUT/secrets`` (0700, files 0600),
one ``user:password`` credential per agent (``agent-<i>``), one for the
recorder and one for the launcher's own sessions (progress line, recorder
wait), the router's users file and its access control (:func:`run_grants`).
The router admits only those users and forwards only what each is granted:
agent ``i`` publishes only under ``hetdat/<run>/agent/<i>/**``, declares only
``hetdat/<run>/alive/<i>``, hears only its neighbours' data and the statuses;
the recorder and the launcher only listen. Passwords travel as file paths on
command lines, never as values. ``--tls`` adds mutual TLS on every link: a CA
made for the run signs a certificate per process, the router listens on
``tls/``, and each ACL subject needs the user name and the certificate of the
same name. **Peer to peer** there is no router to enforce an ACL: ``--secure``
then means user/password (and with ``--tls`` mutual TLS) on every link, each
agent admitting the run's users, so an outsider cannot join, but an agent's
credentials can publish anything; use the router where that matters.

``hetdat agent SCENARIO --id I`` (:func:`agent_command`) is the agent's own
command line: it resolves the agent's spec here, in ``sim/``, and hands it to
:func:`agents.node.main`. ``hetdat secrets SCENARIO --run RUN --out DIR``
(:func:`secrets_command`) writes the same files for processes started by hand
(docker-compose.yml): ``hetdat router --users DIR/users --acl DIR/acl.json5``,
``hetdat agent ... --credentials DIR/agent-<i>.cred``.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import math
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents import messages as wire
from agents.agentfile import agent_ids, agent_path, load_agent_file, parts_of
from sim.net.faults import agents_lost, loss_warnings, remaining_block
from sim.net.ports import free_ports
from sim.results.paths import default_out, output_dir
from sim.scenario.budget import check as check_budget
from sim.scenario.model import Scenario, ScenarioError, load

if TYPE_CHECKING:
    from agents.transport import Security
    from router.security import Certificate, Grant

TOPOLOGIES = ("router", "peer")
# Authenticated runs with the router's access control, unless --insecure: measured to cost
# at most 10 % of lockstep steps per second (``hetdat bench net``: secure_over_plain).
SECURE_DEFAULT = True
STOP_GRACE_S = 1.2  # SIGTERM -> SIGKILL for agents and recorder; the router gets the rest of the 2 s
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/([^/:]+|\[[0-9a-fA-F:]+\]):(\d+)$")
_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]+$")
# Zenoh's thread pools (ZENOH_RUNTIME) for every process of a run (router, agents, recorder), unless
# the caller's environment sets its own: every pool handed over to one worker thread. A client's
# one link, a peer's few and the router's many carry small messages that one thread handles; zenoh's
# default of a worker per pool (two for receiving) only adds wake-ups between them. Measured with 32
# realtime agents at 100 Hz through the router on two shared cores, in alternating 10 s runs:
# 0.4-0.5 % deadline misses, against 1.1-3.3 % with only the agents on one worker and 7-12 % with the
# former setting (one receiving worker for each client agent, zenoh's pools for the router), with
# 10-15 % less CPU; lockstep 16-17 % more steps per second through the router (hetdat bench net)
# and, in three alternating pairs, 27-39 % more for the paper's six peer to peer. Peers had kept
# zenoh's pools because one opening links to several others with one receiving worker hung in about
# one start in six (2026-12-13, before peers connected inside zenoh.open: agents/transport.py); with
# one worker since, 130 consecutive peer starts (hetdat bench starts, agents and pattern) all came up
# at the first attempt.
ONE_WORKER_ZENOH_RUNTIME = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"
)
ONE_WORKER_ENV = {"ZENOH_RUNTIME": ONE_WORKER_ZENOH_RUNTIME}  # spawn()'s env_defaults for those processes
# Peer to peer, a start whose agents do not all pass the start barrier (zenoh 1.10 can wedge a peer
# while its links come up: agents/transport.py PEER_RETRY; a listen port can be taken) is stopped and
# started again this many times, on fresh ports, and reported in the summary's faults.start_retries.
PEER_START_RETRIES = 1
_UP_LINE = re.compile(r"agent (\d+): all \d+ agents up; stepping")  # what agents.node.Node.run says on stderr


# --------------------------------------------------------------------------- the agent command
def node_settings(
    scn: Scenario,
    run_id: str,
    out_dir: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    session_mode: str = "client",
    security: Security | None = None,
) -> Any:
    """Build the :class:`agents.node.NodeSettings` shared by every agent of ``scn``.

    Raises
    ------
    ScenarioError
        For a run id that is not a single key chunk.
    """
    from agents.node import NodeSettings

    check_run_id(run_id, "--run")
    r = scn.run
    return NodeSettings(
        run_id=run_id,
        dt=r.dt,
        n_steps=r.n_steps,
        sample_every=r.sample_every,
        all_ids=scn.ids,
        time_mode=r.mode,
        timeout_s=r.timeout_s,
        telemetry_every=r.telemetry_every,
        out_dir=out_dir,
        connect=tuple(connect),
        listen=tuple(listen),
        session_mode=session_mode,
        security=security,
        seed=r.seed,
        on_agent_loss=r.on_agent_loss,
    )


def agent_command(args: argparse.Namespace) -> int:
    """``hetdat agent SCENARIO --id I``: run one agent of the scenario as this process.

    ``--credentials FILE`` (and, for a peer that others connect to, ``--users
    FILE``; for TLS, ``--tls-ca/--tls-cert/--tls-key``) are read here, so a
    password never appears on a command line.
    """
    from agents import node

    scn = load(args.scenario, args.overrides)
    spec = scn.agent(args.id)
    connect = [check_endpoint(e, "--connect") for e in (args.connect or [])]
    listen = [check_endpoint(e, "--listen") for e in (args.listen or [])]
    if not connect and not listen:
        connect = ["tcp/127.0.0.1:7447"]
    security = _security_of(args)
    settings = node_settings(scn, args.run_id, args.out, connect, listen, args.mode, security)
    if getattr(args, "rejoin", False):
        if scn.run.mode != "realtime":
            raise ScenarioError("--rejoin: only a realtime run can be rejoined (run.mode is lockstep)")
        if args.out is None or load_agent_file(args.out, args.id) is None:
            raise ScenarioError(
                f"--rejoin: no earlier file of agent {args.id} in --out {args.out!r}: give the folder it wrote to"
            )
        settings = dataclasses.replace(settings, rejoin=True)
    return node.main(spec, settings)


def _security_of(args: argparse.Namespace) -> Security | None:
    """The :class:`~agents.transport.Security` the security flags name; bad files are a ScenarioError (exit 2)."""
    from router.security import SecurityError, security_from_args

    try:
        return security_from_args(args)
    except SecurityError as exc:
        raise ScenarioError(str(exc)) from None


def check_endpoint(ep: str, where: str) -> str:
    """Return ``ep`` if it looks like ``tcp/HOST:PORT``; ScenarioError otherwise."""
    if not _ENDPOINT.match(ep):
        raise ScenarioError(f"{where} {ep!r}: expected an endpoint like tcp/127.0.0.1:7447")
    return ep


def check_run_id(run_id: str, flag: str = "--run-id") -> str:
    """Return ``run_id`` if it is one key chunk (letters, digits, ``_ . -``); else a ScenarioError naming ``flag``."""
    if not _RUN_ID.match(run_id or ""):
        raise ScenarioError(f"{flag} {run_id!r}: use letters, digits, '_', '.' or '-' (it is one key chunk)")
    return run_id


# --------------------------------------------------------------------------- credentials and access control
RECORDER_USER = "recorder"
LAUNCHER_USER = "launcher"
ROUTER_NAME = "router"  # a certificate, not a user: the router authenticates others, nobody logs in as it


def agent_user(agent_id: int) -> str:
    """User name of agent ``agent_id``: ``agent-<id>``."""
    return f"agent-{agent_id}"


def data_channel(algorithm: int) -> str:
    """The key chunk an agent's neighbour data goes on, as :class:`agents.node.Node` chooses it (``channel``)."""
    return "pos" if algorithm == 1 else "filter"


def run_grants(scn: Scenario, run_id: str) -> list[Grant]:
    """What each process of a run may do through the router (:class:`router.security.Grant`, least privilege).

    Agent ``i`` may publish only under ``hetdat/<run>/agent/<i>/**``, declare
    only the token ``hetdat/<run>/alive/<i>``, subscribe only to its neighbours'
    data keys (``pos`` or ``filter``, the one its algorithm uses) and to every
    agent's status, and ask which ``alive`` tokens exist and follow them; the router forwards
    it only those keys. The recorder may subscribe to ``hetdat/<run>/**``,
    watch the ``alive`` tokens and declare its own token; the launcher may
    subscribe to telemetry (the progress line) and look for the recorder's
    token. Neither may publish.

    Every agent is also told of every subscription within the run (an egress
    ``declare_subscriber`` on ``hetdat/<run>/**``): a declared publisher sends
    only to subscriptions the router has told it of, and the recorder's
    ``hetdat/<run>/**`` is one of them. It learns what is subscribed, never data.
    """
    from router.security import Grant
    from sim.record.recorder import recorder_token_key

    check_run_id(run_id)
    root = f"{wire.KEY_ROOT}/{run_id}"
    status = wire.key(run_id, "*", "status")
    alive = wire.alive_key(run_id, "*")
    channel = data_channel(scn.algorithm)
    grants = []
    for i in scn.ids:
        data = tuple(wire.key(run_id, j, channel) for j in scn.agent(i).neighbours)
        grants.append(
            Grant(
                agent_user(i),
                ingress={
                    "put": (wire.key(run_id, i, "**"),),
                    "declare_subscriber": (*data, status),
                    "liveliness_token": (wire.alive_key(run_id, i),),
                    "liveliness_query": (alive,),
                    "declare_liveliness_subscriber": (alive,),  # agent loss: a dead agent's token goes
                },
                egress={
                    "put": (*data, status),
                    "declare_subscriber": (f"{root}/**",),
                    "liveliness_token": (alive,),
                },
            )
        )
    token = recorder_token_key(run_id)
    grants.append(
        Grant(
            RECORDER_USER,
            ingress={
                "declare_subscriber": (f"{root}/**",),
                "declare_liveliness_subscriber": (alive,),
                "liveliness_token": (token,),
            },
            egress={"put": (f"{root}/**",), "liveliness_token": (alive,)},
        )
    )
    telemetry = wire.key(run_id, "*", "telemetry")
    grants.append(
        Grant(
            LAUNCHER_USER,
            ingress={"declare_subscriber": (telemetry,), "liveliness_query": (token,)},
            egress={"put": (telemetry,), "liveliness_token": (token,)},
        )
    )
    return grants


@dataclass(frozen=True)
class RunSecrets:
    """The files of one authenticated run, all mode 0600 in a 0700 folder (:func:`write_secrets`).

    Attributes
    ----------
    folder : Path
    users : Path
        ``user:password`` of every process: the router's dictionary (and a peer's).
    acl : Path
        The router's ``access_control`` block (JSON5).
    credentials : dict of str to Path
        User name -> its ``user:password`` file (``<user>.cred``).
    certificates : dict of str to Certificate, or None
        Name (user names and ``router``) -> certificate files, with ``--tls``.
    """

    folder: Path
    users: Path
    acl: Path
    credentials: dict[str, Path]
    certificates: dict[str, Certificate] | None = None

    def _tls_args(self, name: str) -> list[str]:
        if self.certificates is None:
            return []
        c = self.certificates[name]
        return ["--tls-ca", str(c.ca), "--tls-cert", str(c.cert), "--tls-key", str(c.key)]

    def args(self, user: str, admits: bool = False) -> list[str]:
        """Command-line flags of the process ``user``: its credentials file, and the users file if it ``admits``."""
        extra = ["--users", str(self.users)] if admits else []
        return ["--credentials", str(self.credentials[user]), *extra, *self._tls_args(user)]

    def router_args(self) -> list[str]:
        """The router's flags: ``--users``, ``--acl`` and its certificate."""
        return ["--users", str(self.users), "--acl", str(self.acl), *self._tls_args(ROUTER_NAME)]

    def security(self, user: str) -> Security:
        """The :class:`~agents.transport.Security` of an in-process session of ``user`` (the launcher's)."""
        from agents.transport import Security
        from router.security import read_credential

        cred = read_credential(self.credentials[user])
        c = self.certificates[user] if self.certificates is not None else None
        return Security(
            user=cred.user,
            password=cred.password,
            tls_ca=str(c.ca) if c else None,
            tls_cert=str(c.cert) if c else None,
            tls_key=str(c.key) if c else None,
        )


def write_secrets(
    scn: Scenario, run_id: str, folder: str | Path, tls: bool = False, hosts: Sequence[str] = ("127.0.0.1",)
) -> RunSecrets:
    """Write a run's credentials (one per agent, the recorder and the launcher), users file and ACL to ``folder``.

    Passwords are fresh and random; an old folder's files are replaced. With
    ``tls`` a CA and a certificate per process (and the router) are made too,
    valid for ``hosts`` (what clients connect to: ``127.0.0.1``, or the router's
    and agents' host names across machines); the subjects of the ACL then
    require both the user name and the certificate of the same name.
    """
    from router.security import access_control, make_certificates, new_credential, secret_dir, write_acl, write_secret

    folder = secret_dir(folder)
    grants = run_grants(scn, run_id)
    creds = [new_credential(g.user) for g in grants]
    paths = {c.user: write_secret(folder / f"{c.user}.cred", c.line()) for c in creds}
    users = write_secret(folder / "users", "".join(c.line() for c in creds))
    acl = write_acl(folder / "acl.json5", access_control(grants, cert_common_names=tls))
    certs = make_certificates(folder / "tls", [*paths, ROUTER_NAME], hosts) if tls else None
    return RunSecrets(folder, users, acl, paths, certs)


def secrets_command(args: argparse.Namespace) -> int:
    """``hetdat secrets SCENARIO --run RUN --out DIR``: write a run's secrets for processes started by hand."""
    scn = load(args.scenario, args.overrides)
    check_run_id(args.run_id, "--run")
    from router.security import SecurityError

    try:
        sec = write_secrets(scn, args.run_id, args.out, tls=args.tls, hosts=args.host or ["127.0.0.1"])
    except SecurityError as exc:
        raise ScenarioError(str(exc)) from None
    except OSError as exc:
        raise ScenarioError(f"--out {args.out!r}: {exc.strerror or exc}") from None
    print(f"wrote {sec.folder}: users, acl.json5, {len(sec.credentials)} credentials" + (", tls/" if args.tls else ""))
    print(f"  hetdat router {' '.join(sec.router_args())}")
    i = scn.ids[0]
    print(f"  hetdat agent {args.scenario} --id {i} --run {args.run_id} {' '.join(sec.args(agent_user(i)))}")
    return 0


# --------------------------------------------------------------------------- ports and children
def free_port(host: str = "127.0.0.1") -> int:
    """Return a TCP port that was free a moment ago (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def resolve_endpoint(ep: str) -> str:
    """``ep`` with port 0 replaced by a free port (zenoh does not report the port it bound)."""
    m = _ENDPOINT.match(ep)
    if not m:
        raise ScenarioError(f"--router-listen {ep!r}: expected an endpoint like tcp/127.0.0.1:7447 (port 0: any)")
    proto, host, port = m.groups()
    if int(port) == 0:
        port = str(free_port(host.strip("[]") if host != "localhost" else "127.0.0.1"))
    return f"{proto}/{host}:{port}"


def _host_port(ep: str) -> tuple[str, int]:
    m = _ENDPOINT.match(ep)
    assert m is not None
    return m.group(2).strip("[]"), int(m.group(3))


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@dataclass
class Child:
    """A child process in its own process group, with its log file."""

    name: str
    proc: subprocess.Popen
    log: Path
    exited_at: float = math.nan  # wall-clock time it ended, as its reaper saw it

    def _reap(self) -> None:
        self.proc.wait()
        self.exited_at = time.time()

    @property
    def alive(self) -> bool:
        """Whether it is still running."""
        return self.proc.poll() is None

    def tail(self, n: int = 5) -> str:
        """Return the last ``n`` lines of its log, for error messages."""
        try:
            lines = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def child_env(env_defaults: dict[str, str] | None = None) -> dict[str, str]:
    """A child's environment: ``env_defaults`` where this process's environment does not set them, unbuffered."""
    return {**(env_defaults or {}), **os.environ, "PYTHONUNBUFFERED": "1"}


def spawn(name: str, cmd: list[str], log_dir: Path, env_defaults: dict[str, str] | None = None) -> Child:
    """Start ``cmd`` in a new session (its own process group), output to ``log_dir/<name>.log``.

    ``env_defaults`` are environment variables set for the child unless this
    process's environment already sets them.
    """
    log = log_dir / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,  # noqa: PLW1509
            env=child_env(env_defaults),
        )
    child = Child(name, proc, log)
    # Waited on at once, so the time an agent died is known to the millisecond (agent loss is timed from it).
    threading.Thread(target=child._reap, name=f"reap-{name}", daemon=True).start()
    return child


def stop_children(children: Sequence[Child], grace: float) -> None:
    """SIGTERM every child's process group, wait up to ``grace`` s, then SIGKILL what is left, and reap."""
    for c in children:
        _signal_group(c, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for c in children:
        try:
            c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for c in children:
        _signal_group(c, signal.SIGKILL)  # also reaps grandchildren left in the group
        try:
            c.proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:  # pragma: no cover - a process that survives SIGKILL
            pass


def _signal_group(c: Child, sig: int) -> None:
    try:
        os.killpg(c.proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def wait_listening(ep: str, child: Child, timeout: float) -> None:
    """Wait until ``ep`` accepts TCP connections; ScenarioError if the child dies or time runs out."""
    host, port = _host_port(ep)
    deadline = time.monotonic() + timeout
    while True:
        if not child.alive:
            raise ScenarioError(
                f"{child.name} exited ({child.proc.returncode}) before listening on {ep}: {child.tail()}"
            )
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise ScenarioError(
                    f"{child.name} is not listening on {ep} after {timeout:g} s: {child.tail()}"
                ) from None
            time.sleep(0.02)


class PortTaken(ScenarioError):
    """The router could not listen: another process holds the port."""


def wait_router(ep: str, child: Child, timeout: float) -> None:
    """Wait until the router ``child`` says it listens on ``ep``; PortTaken or ScenarioError if it cannot.

    A TCP connection to the port is no proof: with the port taken, it reaches the
    process that holds it (another run's router, say) while ours has exited with
    "address in use". So the proof is our own router's log line, printed once
    zenoh has bound its listeners (``router.server.LISTENING``).
    """
    from router.server import LISTENING

    deadline = time.monotonic() + timeout
    while True:
        try:
            text = child.log.read_text(errors="replace")
        except OSError:
            text = ""
        if LISTENING in text:
            return
        if not child.alive:
            if "in use" in text.lower():  # zenoh: "Address already in use (os error 98)"
                raise PortTaken(f"--router-listen {ep}: the port is taken")
            raise ScenarioError(
                f"{child.name} exited ({child.proc.returncode}) before listening on {ep}: {child.tail()}"
            )
        if time.monotonic() > deadline:
            raise ScenarioError(f"{child.name} is not listening on {ep} after {timeout:g} s: {child.tail()}")
        time.sleep(0.02)


def start_router(
    router_listen: str,
    log_dir: Path,
    extra: Sequence[str] = (),
    tls: bool = False,
    attempts: int = 3,
    name: str = "router",
) -> tuple[Child, str]:
    """Start ``hetdat router`` and confirm it is the one listening; return it and its endpoint.

    Port 0 picks a free port, and another if it is taken by the time the router
    binds it (up to ``attempts``); a fixed port that is taken is a ScenarioError
    (exit 2) naming it. ``name`` names the child and its log (``<name>.log``).
    """
    resolve_endpoint(router_listen)  # a malformed endpoint is a ScenarioError before anything starts
    fixed = _host_port(router_listen)[1] != 0
    for attempt in range(attempts):
        ep = resolve_endpoint(router_listen)
        if tls:
            ep = "tls/" + ep.split("/", 1)[1]
        router = spawn(name, _cli("router", "--listen", ep, *extra), log_dir, ONE_WORKER_ENV)
        try:
            wait_router(ep, router, timeout=15.0)
            return router, ep
        except ScenarioError as exc:
            stop_children([router], 0.5)
            if isinstance(exc, PortTaken) and fixed:
                raise PortTaken(
                    f"{exc} (another process listens there, perhaps another run's router); "
                    "choose another port, or 0 for a free one"
                ) from None
            if attempt == attempts - 1 or fixed:
                raise
    raise AssertionError("unreachable")  # pragma: no cover


# --------------------------------------------------------------------------- a run
@dataclass
class RunHandle:
    """What :func:`launch` started, for tests and benchmarks that look inside."""

    run_id: str
    out: Path
    children: list[Child] = field(default_factory=list)


class RouterSupervisor:
    """Watch the run's router; if it dies while the run goes on, restart it on the same endpoint.

    The new router gets the same command line (endpoint, users file, ACL and
    certificates of a secure run), so every client reconnects to it by itself
    and logs in with the credentials it has (:func:`agents.transport.zenoh_config`).
    Each death is one entry of :attr:`events`, restarted or not. The watching
    thread lives until :meth:`close`: a child gets ``PR_SET_PDEATHSIG`` from the
    thread that started it, so a restarted router would be sent SIGTERM the
    moment that thread ended.

    Parameters
    ----------
    router : Child
        The router started first.
    endpoint : str
        Its endpoint (``tcp/127.0.0.1:PORT``, port resolved).
    log_dir : Path
    extra : sequence of str
        The router's flags (:meth:`RunSecrets.router_args`).
    tls : bool
    restarts : int
        How many deaths to restart (0: none).
    handle : RunHandle
        Its ``children`` follow the restarts, so whoever stops them stops the router that runs.
    say : callable
        Where the lines on the restart go (stderr).

    Attributes
    ----------
    events : list of dict
        ``died_wall`` (``time.time()``), ``exit_code``, ``restarted_wall`` (None if not restarted).
    """

    PORT_RETRY_S = 10.0  # the dead router's port can stay taken a moment (sockets closing)

    def __init__(
        self,
        router: Child,
        endpoint: str,
        log_dir: Path,
        extra: Sequence[str],
        tls: bool,
        restarts: int,
        handle: RunHandle,
        say: Callable[[str], None],
    ) -> None:
        self.router, self.endpoint, self.log_dir, self.extra, self.tls = router, endpoint, log_dir, list(extra), tls
        self.restarts, self.handle, self.say = restarts, handle, say
        self.events: list[dict[str, Any]] = []
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="hetdat-router-watch", daemon=True)
        self._thread.start()

    @property
    def gone(self) -> bool:
        """Whether the router is dead and will not be restarted."""
        return not self.router.alive and len(self.events) > self.restarts

    def report(self, origin: float) -> list[dict[str, Any]]:
        """The summary's ``faults.router_restarts``: each death, seconds since ``origin`` (wall clock).

        Entries are ``died_s``, ``exit_code``, ``restarted_s`` (None: not restarted) and ``endpoint``.
        """
        return [
            {
                "died_s": _since(e["died_wall"], origin),
                "exit_code": e["exit_code"],
                "restarted_s": _since(e["restarted_wall"], origin),
                "endpoint": self.endpoint,
            }
            for e in self.events
        ]

    def close(self) -> Child:
        """Stop watching (a restart under way finishes first); return the router that runs now, or ran last."""
        self._closing.set()
        self._thread.join(timeout=2 * self.PORT_RETRY_S + 15.0)
        return self.router

    def _watch(self) -> None:
        while not self._closing.wait(0.05):
            if self.router.alive:
                continue
            died, code = time.time(), self.router.proc.returncode
            event: dict[str, Any] = {"died_wall": died, "exit_code": code, "restarted_wall": None}
            self.events.append(event)
            ep = self.endpoint
            if len(self.events) > self.restarts:
                more = f"restarted {self.restarts} time(s) already" if self.restarts else "restarts are off"
                self.say(f"hetdat run: the router on {ep} died (exit {code}); not restarting it ({more})")
                break
            self.say(f"hetdat run: the router on {ep} died (exit {code}); restarting it on the same endpoint")
            new = self._restart(len(self.events))
            if new is None:
                break
            children = self.handle.children
            if self.router in children:
                children[children.index(self.router)] = new
            else:
                children.append(new)
            self.router = new
            event["restarted_wall"] = time.time()
            self.say(f"hetdat run: the router is back on {ep}, {event['restarted_wall'] - died:.1f} s after it died")
        self._closing.wait()

    def _restart(self, n: int) -> Child | None:
        deadline = time.monotonic() + self.PORT_RETRY_S
        while not self._closing.is_set():
            try:
                return start_router(self.endpoint, self.log_dir, self.extra, self.tls, 1, f"router-restart-{n}")[0]
            except PortTaken:
                if time.monotonic() > deadline:
                    self.say(f"hetdat run: cannot restart the router: {self.endpoint} stayed taken")
                    return None
                self._closing.wait(0.2)
            except ScenarioError as exc:
                self.say(f"hetdat run: cannot restart the router: {exc}")
                return None
        return None


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "sim.cli", *args]


def launch(
    scenario: str | Path,
    overrides: Sequence[str] = (),
    out: str | Path | None = None,
    topology: str = "router",
    run_id: str | None = None,
    router_listen: str = "tcp/127.0.0.1:0",
    record: bool = True,
    stop: threading.Event | None = None,
    figure: bool = True,
    on_start: Callable[[RunHandle], None] | None = None,
    log: Callable[[str], None] | None = None,
    progress: bool = False,
    secure: bool | None = None,
    tls: bool = False,
    router_restarts: int = 1,
    record_max_mb: float | None = None,
) -> dict[str, Any]:
    """Run ``scenario`` as one process per agent over Zenoh; write the outputs; return the summary.

    Parameters
    ----------
    scenario : str or Path
    overrides : sequence of str
        ``--set`` items, passed on to every agent.
    out : str or Path, optional
        Output folder (default ``out/<name>-run``).
    topology : {"router", "peer"}
    run_id : str, optional
        Key prefix; default a fresh random id.
    router_listen : str
        Router endpoint; port 0 picks a free port.
    record : bool
        Start the recorder.
    stop : threading.Event, optional
        Set to stop the run early (the command line sets it on SIGINT/SIGTERM).
    figure : bool
        Write ``trajectories.png``.
    on_start : callable, optional
        Called with the :class:`RunHandle` once every child is started.
    progress : bool
        Show the slowest agent's step on stderr while the run goes (:mod:`sim.net.progress`).
    log : callable, optional
        Progress and warnings (default: stderr).
    secure : bool, optional
        Authenticate every process and, through the router, enforce the run's
        access control (:func:`write_secrets`, secrets in ``out/secrets``).
        Default :data:`SECURE_DEFAULT`. Peer to peer there is no router to
        enforce it: every link is authenticated (each agent admits the run's
        users), and any agent may publish anything.
    tls : bool
        Mutual TLS on every link as well (implies ``secure``).
    router_restarts : int
        How many times a router that dies during the run is restarted on the
        same endpoint with the same configuration (:class:`RouterSupervisor`); 0: never.
    record_max_mb : float, optional
        The recording's size budget (the recorder's ``--max-mb``; default 1024):
        it stops recording there, or when the disk is nearly full, and the
        summary's ``recording`` says so.

    Returns
    -------
    dict
        The summary (also written to ``out/summary.json``), with ``network``
        (and ``realtime``) blocks, ``processes`` (each agent's status),
        ``faults`` (``router_outages``: :func:`merge_router_outages`; ``router_restarts``),
        ``degraded`` and, with a recording, ``recording`` (:func:`recording_block`).
    """
    say = log or (lambda m: print(m, file=sys.stderr, flush=True))
    if topology not in TOPOLOGIES:
        raise ScenarioError(f"--topology {topology!r}: allowed: {', '.join(TOPOLOGIES)}")
    if tls and secure is False:
        raise ScenarioError("--tls: not with --insecure (TLS runs authenticate every process)")
    secure = tls or (SECURE_DEFAULT if secure is None else secure)
    scn = load(scenario, list(overrides))
    run_id = check_run_id(run_id or f"run-{secrets.token_hex(4)}")
    check_budget(scn, mode="run", figure=figure)
    out_dir = output_dir(out, scn.name, "-run")
    agent_dir = out_dir / "agents"
    log_dir = out_dir / "logs"
    for d in (agent_dir, log_dir):
        d.mkdir(parents=True, exist_ok=True)
    _clear_agent_files(agent_dir)
    write_run_manifest(out_dir, scenario, overrides, run_id, topology)
    stop = stop or threading.Event()
    handle = RunHandle(run_id, out_dir)
    router: Child | None = None
    supervisor: RouterSupervisor | None = None
    recorder: Child | None = None
    agents: dict[int, Child] = {}
    start = time.perf_counter()
    interrupted = False
    close_progress: Callable[[], None] | None = None
    sets = [a for o in overrides for a in ("--set", o)]
    scenario_path = str(Path(scenario).resolve())
    sec: RunSecrets | None = None
    if secure:
        from router.security import SecurityError

        try:
            sec = write_secrets(scn, run_id, out_dir / "secrets", tls=tls)
        except SecurityError as exc:  # cryptography missing for --tls
            raise ScenarioError(str(exc)) from None
    launcher_security = sec.security(LAUNCHER_USER) if sec is not None else None
    proto = "tls" if tls else "tcp"
    start_retries: list[dict[str, Any]] = []
    try:
        if topology == "router":
            router_args = sec.router_args() if sec else ()
            router, router_ep = start_router(router_listen, log_dir, router_args, tls)
            handle.children.append(router)
            supervisor = RouterSupervisor(router, router_ep, log_dir, router_args, tls, router_restarts, handle, say)
            agent_eps: dict[int, tuple[list[str], list[str]]] = {i: ([router_ep], []) for i in scn.ids}
            recorder_eps = [router_ep]
            mode = "client"
        else:
            agent_eps, recorder_eps = peer_endpoints(scn.ids, proto)
            mode = "peer"
        recorder_args = sec.args(RECORDER_USER) if sec is not None else []
        if record_max_mb is not None:
            recorder_args += ["--max-mb", repr(float(record_max_mb))]
        if record and topology == "router":
            recorder = _start_recorder(run_id, recorder_eps, out_dir, log_dir, len(scn.ids), say, recorder_args)
            if recorder is not None:
                handle.children.append(recorder)
                _wait_recorder(run_id, recorder_eps[0], recorder, stop, say, launcher_security)

        def start_agents() -> None:
            nonlocal recorder, close_progress
            for i in scn.ids:
                connect, listen_eps = agent_eps[i]
                cmd = _cli(
                    "agent", scenario_path, *sets, "--id", str(i), "--run", run_id, "--out", str(agent_dir),
                    "--mode", mode,
                )  # fmt: skip
                if sec is not None:
                    # A peer admits the run's users on the links the others open to it.
                    cmd += sec.args(agent_user(i), admits=mode == "peer")
                for ep in connect:
                    cmd += ["--connect", ep]
                for ep in listen_eps:
                    cmd += ["--listen", ep]
                agents[i] = spawn(f"agent-{i}", cmd, log_dir, ONE_WORKER_ENV)
                handle.children.append(agents[i])
            if topology == "peer" and (record or progress):
                # The recorder and the progress line are clients of the agents' own endpoints:
                # the agents must listen first.
                for i, ep in zip(scn.ids, recorder_eps, strict=True):
                    wait_listening(ep, agents[i], timeout=30.0)
            if record and topology == "peer":
                recorder = _start_recorder(run_id, recorder_eps, out_dir, log_dir, len(scn.ids), say, recorder_args)
                if recorder is not None:
                    handle.children.append(recorder)
            if progress:
                from sim.net.progress import watch

                label = f"{scn.name}, slowest agent"
                close_progress = watch(run_id, recorder_eps, scn.ids, scn.run.n_steps, label, launcher_security)

        start_agents()
        if on_start is not None:
            on_start(handle)  # a start made again replaces handle.children
        while topology == "peer":
            # A start that does not come up is never left to hang: it is started again, once, and reported.
            not_up = _await_start(agents, log_dir, stop, scn.run.timeout_s)
            if not not_up:
                break
            details = _start_details(agent_dir, agents, not_up)
            final = len(start_retries) >= PEER_START_RETRIES
            start_retries.append({"attempt": len(start_retries) + 1, "not_up": not_up, "details": details})
            if final:
                say(f"hetdat run: agent(s) {not_up} did not pass the start barrier again; stopping the run")
                stop_children([c for c in handle.children if c.alive], STOP_GRACE_S)
                break
            say(f"hetdat run: agent(s) {not_up} did not pass the start barrier; starting the agents again, once")
            if close_progress is not None:
                close_progress()
                close_progress = None
            stop_children(handle.children, STOP_GRACE_S)
            attempt_dir = log_dir / f"start-{len(start_retries)}"
            attempt_dir.mkdir(exist_ok=True)
            for f in log_dir.glob("*.log"):
                f.replace(attempt_dir / f.name)
            _clear_agent_files(agent_dir)
            handle.children.clear()
            recorder = None
            agent_eps, recorder_eps = peer_endpoints(scn.ids, proto)
            start_agents()
        interrupted = _wait_agents(agents, stop, scn.run.timeout_s, agent_dir, scn.run.on_agent_loss == "continue")
        if not interrupted:
            _wait_rejoined(agent_dir, scn, stop)
    except BaseException:
        if supervisor is not None:
            supervisor.close()  # before the router is stopped, or it would be restarted
        stop_children(handle.children, STOP_GRACE_S)
        raise
    finally:
        router_gone = supervisor is not None and supervisor.gone
        if supervisor is not None:
            router = supervisor.close()
        if close_progress is not None:
            close_progress()
        if interrupted:
            stop_children([c for c in handle.children if c is not router], STOP_GRACE_S)
            if router is not None:
                stop_children([router], 0.5)
        elif handle.children:
            # Without its router the recorder cannot hear the agents finish: stop it now.
            if recorder is not None and recorder.alive and not router_gone:
                try:
                    recorder.proc.wait(timeout=5.0)  # it stops by itself once every agent is done
                except subprocess.TimeoutExpired:
                    say("hetdat run: warning: the recorder did not stop by itself; stopping it")
            stop_children([c for c in handle.children if c is not router], STOP_GRACE_S)
            if router is not None:
                stop_children([router], 0.5)
    wall = time.perf_counter() - start
    if recorder is not None and recorder.proc.returncode not in (0, None, -signal.SIGTERM):
        say(f"hetdat run: warning: the recorder exited with {recorder.proc.returncode}: {recorder.tail(3)}")

    from sim.results.outputs import summary, write_outputs

    exited = {i: c.exited_at for i, c in agents.items()}
    res, extra = assemble(scn, agent_dir, wall, interrupted, exited)
    # What protected the run: user/password on every link, mutual TLS, and the router's access control.
    parts = ["usrpwd"] * bool(secure) + ["mtls"] * tls + ["acl"] * (bool(secure) and topology == "router")
    extra["network"].update({"topology": topology, "run_id": run_id, "security": "+".join(parts) or "none"})
    extra["processes"] = {
        str(i): {**extra["processes"].get(str(i), {}), "exit_code": agents[i].proc.returncode} for i in agents
    }
    origin = run_start_wall(agent_dir, scn.ids)
    faults = extra.setdefault("faults", {})
    faults["router_restarts"] = supervisor.report(origin) if supervisor is not None else []
    faults["start_retries"] = start_retries
    notes: list[str] = [
        f"start {r['attempt']}: agent(s) {r['not_up']} did not pass the start barrier"
        + ("; started again" if r["attempt"] <= PEER_START_RETRIES else "; the run was stopped")
        for r in start_retries
    ]
    if record and recorder is not None:
        extra["recording"] = recording_block(scn, out_dir, run_id, extra["processes"], origin)
        notes += recording_warnings(extra["recording"])
    degraded, fault_notes = degradation(scn, res.complete, faults, extra.get("realtime"))
    extra["degraded"] = bool(extra.get("degraded")) or degraded
    summ = summary(scn, res, extra)
    summ["warnings"] = [*summ.get("warnings", []), *fault_notes, *notes]
    write_outputs(out_dir, scn, res, summ, figure=figure)
    return summ


RUN_MANIFEST = "run.json"


def write_run_manifest(
    out_dir: Path, scenario: str | Path, overrides: Sequence[str], run_id: str, topology: str
) -> None:
    """Write ``run.json``: what ``hetdat assemble`` needs to rebuild the outputs if the launcher dies."""
    from sim.results.outputs import _atomic

    body = {
        "scenario": str(Path(scenario).resolve()),
        "overrides": list(overrides),
        "run_id": run_id,
        "topology": topology,
        "started": time.time(),
    }
    with _atomic(out_dir / RUN_MANIFEST) as tmp:
        Path(tmp).write_text(json.dumps(body, indent=2) + "\n")


def assemble_command(args: argparse.Namespace) -> int:
    """``hetdat assemble DIR``: summary.json, trajectory.npz and the figure from whatever agent files exist.

    The scenario and its overrides come from ``DIR/run.json`` (written by ``hetdat
    run`` when it starts), or from ``--scenario`` and ``--set`` for agents started by
    hand. What no agent file covers is NaN, the run is marked incomplete, and the
    metrics are those of what was run. Exit 0 for a complete run, 1 otherwise.
    """
    from sim.results.outputs import show_summary, summary, write_outputs

    out_dir = Path(args.dir)
    manifest = out_dir / RUN_MANIFEST
    if args.scenario is not None:
        scenario, overrides = args.scenario, list(args.overrides)
    elif manifest.is_file():
        try:
            body = json.loads(manifest.read_text())
            scenario, overrides = body["scenario"], [*body.get("overrides", []), *args.overrides]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ScenarioError(f"{manifest}: not a run manifest ({exc}); give --scenario FILE") from None
    else:
        raise ScenarioError(f"{args.dir}: no {RUN_MANIFEST} here; give --scenario FILE (and --set) for this run")
    agent_dir = out_dir / "agents" if (out_dir / "agents").is_dir() else out_dir
    if not agent_ids(agent_dir):
        raise ScenarioError(f"{agent_dir}: no agent-<id>.npz files (or parts) to assemble")
    scn = load(scenario, overrides)
    walls = [float(f["wall_time_s"]) for i in scn.ids if (f := load_agent_file(agent_dir, i)) is not None]
    res, extra = assemble(scn, agent_dir, max(walls, default=math.nan))
    degraded, notes = degradation(scn, res.complete, extra.setdefault("faults", {}), extra.get("realtime"))
    extra["degraded"] = bool(extra.get("degraded")) or degraded
    extra["assembled"] = {"by": "hetdat assemble", "agent_files": len(walls), "agents": len(scn.agents)}
    summ = summary(scn, res, extra)
    summ["warnings"] = [*summ.get("warnings", []), *notes]
    if len(walls) < len(scn.agents):
        summ["warnings"].append(f"assembled from {len(walls)} of {len(scn.agents)} agent files")
    write_outputs(out_dir, scn, res, summ, figure=not args.no_figure)
    show_summary(summ, out_dir, figure=not args.no_figure, as_json=args.json)
    return 0 if summ["complete"] else 1


def _start_recorder(
    run_id: str,
    eps: list[str],
    out_dir: Path,
    log_dir: Path,
    n_agents: int,
    say: Callable[[str], None],
    security_args: Sequence[str] = (),
) -> Child | None:
    import importlib.util

    try:
        found = importlib.util.find_spec("sim.record.recorder") is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        say("hetdat run: warning: no recorder (sim.record.recorder) installed; running without a recording")
        return None
    cmd = [sys.executable, "-m", "sim.record", "live", "--run", run_id, "--out", str(out_dir)]
    cmd += ["--agents", str(n_agents)]
    for ep in eps:
        cmd += ["--connect", ep]
    cmd += list(security_args)
    try:
        return spawn("recorder", cmd, log_dir, ONE_WORKER_ENV)
    except OSError as exc:
        say(f"hetdat run: warning: cannot start the recorder ({exc}); running without a recording")
        return None


def _wait_recorder(
    run_id: str,
    ep: str,
    recorder: Child,
    stop: threading.Event,
    say: Callable[[str], None],
    security: Security | None = None,
) -> None:
    """Wait (at most 30 s) for the recorder's liveliness token, so it misses no message; warn if it never shows."""
    import zenoh

    from agents.transport import zenoh_config
    from sim.record.recorder import recorder_token_key

    key = recorder_token_key(run_id)
    deadline = time.monotonic() + 30.0
    with zenoh.open(zenoh_config("client", [ep], security=security)) as session:
        while not stop.is_set():
            if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
                return
            if not recorder.alive:
                say(f"hetdat run: warning: the recorder exited ({recorder.proc.returncode}): {recorder.tail(3)}")
                return
            if time.monotonic() > deadline:
                say("hetdat run: warning: the recorder is not subscribed after 30 s; starting the agents anyway")
                return
            time.sleep(0.05)


def _await_start(agents: dict[int, Child], log_dir: Path, stop: threading.Event, timeout_s: float) -> list[int]:
    """Peer to peer: wait until every agent says it passed the start barrier; the ids of those that did not.

    An agent that has not said so is given up on once another agent has failed (it
    gives up on the barrier after ``timeout_s`` itself), or after ``timeout_s`` plus
    15 s in all (a whole mesh that hangs, where no agent gets as far as failing).
    Agents that ended well (a zero-step run) count as up; a stop request returns at once.
    """
    deadline = time.monotonic() + timeout_s + 15.0
    up: set[int] = set()
    while not stop.wait(0.05):
        for i, c in agents.items():
            if i not in up:
                try:
                    said = bool(_UP_LINE.search(c.log.read_text(errors="replace")))
                except OSError:
                    said = False
                if said or c.proc.poll() == 0:
                    up.add(i)
        if len(up) == len(agents):
            return []
        failed = any(c.proc.poll() not in (None, 0) for c in agents.values())
        if failed or time.monotonic() > deadline:
            return sorted(set(agents) - up)
    return []


def _start_details(agent_dir: Path, agents: dict[int, Child], ids: Sequence[int]) -> dict[str, str]:
    """What each agent of ``ids`` said of its failed start: its file's detail, or the last line of its log."""
    out: dict[str, str] = {}
    for i in ids:
        f = load_agent_file(agent_dir, i)
        detail = str(f.get("detail", "")) if f is not None else ""
        out[str(i)] = detail or ("still running (hung)" if agents[i].alive else agents[i].tail(1))
    return out


def _wait_agents(
    agents: dict[int, Child], stop: threading.Event, timeout_s: float, agent_dir: Path, go_on: bool = False
) -> bool:
    """Wait for every agent to exit; True if stopped by ``stop``. Agents left hanging after a failure are ended.

    After an agent failed, the others are given ``timeout_s`` (plus 5 s) to end
    by themselves; with ``go_on`` (``run.on_agent_loss = "continue"``) they go on
    without it, and are ended only once none of them has flushed its file (about
    once a second while it steps) for that long.
    """
    failed_at: float | None = None
    while any(c.alive for c in agents.values()):
        if stop.wait(0.05):
            return True
        now = time.monotonic()
        if failed_at is None and any(c.proc.returncode not in (None, 0) for c in agents.values()):
            failed_at = now
        if failed_at is not None and now - failed_at > timeout_s + 5.0:
            if go_on and _flushed_within(agent_dir, timeout_s + 5.0):
                failed_at = now - 5.0  # still stepping: look again in a while
                continue
            stop_children([c for c in agents.values() if c.alive], STOP_GRACE_S)
    return False


def peer_endpoints(ids: Sequence[int], proto: str) -> tuple[dict[int, tuple[list[str], list[str]]], list[str]]:
    """Peer to peer on loopback: each agent's (connect, listen) endpoints, and every listen endpoint in order.

    Agent ``ids[n]`` listens on its own free port (all distinct) and connects to
    the agents before it, so each pair is linked once.
    """
    listen = {i: f"{proto}/127.0.0.1:{port}" for i, port in zip(ids, free_ports(len(ids)), strict=True)}
    order = list(ids)
    return {i: ([listen[j] for j in order[:n]], [listen[i]]) for n, i in enumerate(order)}, [listen[i] for i in order]


def _clear_agent_files(agent_dir: Path) -> None:
    """Remove the agent files (whole and parts) of an earlier run or start in ``agent_dir``."""
    for f in [*agent_dir.glob("agent-*.npz"), *agent_dir.glob("agent-*.part-*")]:
        f.unlink()


def _wait_rejoined(agent_dir: Path, scn: Scenario, stop: threading.Event) -> None:
    """Wait (up to ``run.timeout_s``) for the whole files of agents not started here that still flush parts.

    An agent that rejoined a realtime run (``hetdat agent --rejoin``) is not a
    child of the launcher; it ends with the others, and its whole file follows.
    """
    deadline = time.monotonic() + scn.run.timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        busy = [
            i
            for i in scn.ids
            if not agent_path(agent_dir, i).exists()
            and any(time.time() - _mtime(p) < 2.0 for _, p in parts_of(agent_dir, i))
        ]
        if not busy:
            return
        time.sleep(0.1)


def _flushed_within(agent_dir: Path, seconds: float) -> bool:
    """Whether any agent file in ``agent_dir`` was written in the last ``seconds``."""
    cutoff = time.time() - seconds
    return any(_mtime(p) > cutoff for p in agent_dir.glob("agent-*"))


def _mtime(p: Path) -> float:
    """When ``p`` was last written; 0 if it is gone (an agent's parts go when its whole file is written)."""
    try:
        return p.stat().st_mtime
    except OSError:
        return 0.0


# --------------------------------------------------------------------------- assembling the result
def sample_times(scn: Scenario) -> np.ndarray:
    """Return the engine's sample times: every ``sample_every`` steps from 0, plus the final state."""
    n, every, dt = scn.run.n_steps, scn.run.sample_every, scn.run.dt
    n_samples = n // every + 1 + (1 if n % every else 0)
    return np.minimum(np.arange(n_samples) * every, n) * dt


def assemble(
    scn: Scenario,
    agent_dir: Path,
    wall_time_s: float,
    interrupted: bool = False,
    exited_at: dict[int, float] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Build a :class:`sim.engine.batch.Result` and the summary's extra blocks from the agents' own files.

    Samples an agent did not reach (it stopped, failed or never wrote a file) are
    NaN. If an agent diverged, every sample from its divergence time on is NaN
    for every agent, as in the engine.

    ``exited_at`` (agent id -> wall time its process ended, the launcher's) times
    the detection of lost agents (:func:`sim.net.faults.agents_lost`).

    Returns
    -------
    result : Result
    extra : dict
        ``network``, ``processes``, ``faults`` (``router_outages``,
        ``agents_lost`` and, after a loss, ``remaining``: :mod:`sim.net.faults`) and,
        in realtime mode, ``realtime``.
    """
    from agents.references import bank_of, evaluate_bank
    from sim.engine.batch import Result
    from sim.results.impairments import links_from_agent_files

    t = sample_times(scn)
    S, N, P = len(t), len(scn.agents), scn.dim
    n_theta = max((len(a.theta_hat0) for a in scn.agents), default=0) or 1
    x = np.full((S, N, P), np.nan)
    v = np.full_like(x, np.nan)
    th = np.full((S, N, n_theta), np.nan)
    alg2 = scn.algorithm == 2
    pf = np.full_like(x, np.nan) if alg2 else None
    qf = np.full_like(x, np.nan) if alg2 else None
    files: dict[int, dict[str, Any]] = {}
    for n, a in enumerate(scn.agents):
        f = load_agent_file(agent_dir, a.id)
        if f is None:
            continue
        files[a.id] = f
        # Each sample at its time: a rejoined agent's file has a gap, a lost one's stops early.
        at = np.searchsorted(t, f["t"] - 1e-9 * scn.run.dt)
        ok = at < S
        ok[ok] = np.abs(t[at[ok]] - f["t"][ok]) <= 1e-6 * scn.run.dt
        at = at[ok]
        x[at, n] = f["x"][ok]
        v[at, n] = f["v"][ok]
        k = f["theta_hat"].shape[1]
        if k:
            th[at, n, :k] = f["theta_hat"][ok]
        if alg2 and "p" in f:
            pf[at, n] = f["p"][ok]  # type: ignore[index]
            qf[at, n] = f["q"][ok]  # type: ignore[index]
    div_times = [float(f["diverged_at"]) for f in files.values() if math.isfinite(float(f["diverged_at"]))]
    diverged = bool(div_times)
    diverged_at = min(div_times) if diverged else None
    if diverged:
        bad = t >= diverged_at - 1e-12  # type: ignore[operator]
        for arr in (x, v, th, pf, qf):
            if arr is not None:
                arr[bad] = np.nan
    statuses = {i: str(f["status"]) for i, f in files.items()}
    complete = not interrupted and len(files) == N and all(s in ("done", "diverged") for s in statuses.values())
    steps = [int(f["steps_done"]) for f in files.values()]
    if diverged:
        steps_done = min(int(f["steps_done"]) for f in files.values() if math.isfinite(float(f["diverged_at"])))
    else:
        steps_done = min(steps, default=0)  # of the agents that wrote a file
    r_s, _, _ = evaluate_bank(bank_of([a.reference for a in scn.agents]), t)
    links, link_counts, stale_log = links_from_agent_files(scn, files)
    res = Result(
        t=t,
        x=x,
        v=v,
        theta_hat=th,
        p=pf,
        q=qf,
        r=r_s,
        r_avg=r_s.mean(axis=1),
        diverged=diverged,
        diverged_at=diverged_at,
        complete=complete,
        steps_done=steps_done,
        wall_time_s=wall_time_s,
        ids=scn.ids,
        kinds=tuple(a.kind for a in scn.agents),
        links=links,
        link_counts=link_counts,
        stale_log=stale_log,
    )
    extra: dict[str, Any] = {
        "network": network_stats(scn, files),
        "processes": {
            str(a.id): (
                {
                    "status": statuses[a.id],
                    "detail": str(files[a.id]["detail"]),
                    "steps_done": int(files[a.id]["steps_done"]),
                }
                if a.id in files
                else {"status": "missing", "detail": "no trajectory file", "steps_done": 0}
            )
            for a in scn.agents
        },
    }
    if scn.run.mode == "realtime":
        extra["realtime"] = realtime_stats(scn, files)
    faults = extra.setdefault("faults", {})
    faults["router_outages"] = merge_router_outages(files)
    faults["agents_lost"] = agents_lost(scn, files, exited_at)
    if faults["agents_lost"]:
        faults["remaining"] = remaining_block(scn, res, faults["agents_lost"])
        # Even if every agent ended well (a lost one rejoined), the run is not the scenario's.
        res = dataclasses.replace(res, complete=False)
    return res, extra


# --------------------------------------------------------------------------- router loss
OUTAGE_JOIN_S = 0.5  # agents see one router death a few ms apart (up to a lease apart across hosts)
COVERAGE_WARN = 0.99


def _since(wall: float | None, origin: float) -> float | None:
    return None if wall is None or not math.isfinite(wall) else round(wall - origin, 3)


def _wall_start(f: dict[str, Any]) -> float:
    return float(f.get("wall_start", math.nan))


def run_start_wall(agent_dir: Path, ids: Sequence[int]) -> float:
    """The run's time origin: the wall-clock time the first agent started stepping (now, if none did)."""
    starts = [_wall_start(f) for i in ids if (f := load_agent_file(agent_dir, i)) is not None]
    starts = [w for w in starts if math.isfinite(w)]
    return min(starts) if starts else time.time()


def merge_router_outages(files: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """The summary's ``faults.router_outages``: every agent's intervals without a router, merged.

    Each agent's file holds ``router_outages`` (shape (n, 2), seconds since
    ``router_outages_origin``, wall clock; end NaN for one that lasted to its
    end). Intervals that overlap, or lie within :data:`OUTAGE_JOIN_S` of each
    other, are one outage.

    Returns
    -------
    list of dict
        ``start_s``, ``end_s`` (None: the router never came back), ``duration_s``
        (for one that never came back, until the last of its agents stopped
        stepping: a lower bound) and ``agents`` (ids that saw it), in seconds
        since the first agent started stepping.
    """
    spans: list[tuple[float, float, int, float]] = []  # start, end (inf: open), agent, last time it was seen
    for i, f in files.items():
        ivs = np.asarray(f.get("router_outages", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        origin = float(f.get("router_outages_origin", _wall_start(f)))
        if not math.isfinite(origin):
            continue
        # An outage that lasted to the agent's end lasted at least until it stopped stepping.
        stopped = _wall_start(f) + float(f.get("wall_time_s", math.nan))
        for a, b in ivs:
            a, b = origin + a, origin + b
            last = b if math.isfinite(b) else (stopped if math.isfinite(stopped) and stopped > a else a)
            spans.append((a, b if math.isfinite(b) else math.inf, int(i), last))
    starts = [_wall_start(f) for f in files.values()]
    t0 = min((w for w in starts if math.isfinite(w)), default=min((s[0] for s in spans), default=0.0))
    groups: list[list[Any]] = []
    for a, b, who, last in sorted(spans):
        if groups and a <= groups[-1][1] + OUTAGE_JOIN_S:
            g = groups[-1]
            g[1], g[3] = max(g[1], b), max(g[3], last)
            g[2].add(who)
        else:
            groups.append([a, b, {who}, last])
    return [
        {
            "start_s": round(a - t0, 3),
            "end_s": round(b - t0, 3) if math.isfinite(b) else None,
            "duration_s": round((b if math.isfinite(b) else last) - a, 3),
            "agents": sorted(who),
        }
        for a, b, who, last in groups
    ]


def degradation(
    scn: Scenario, complete: bool, faults: dict[str, Any], realtime_block: dict[str, Any] | None = None
) -> tuple[bool, list[str]]:
    """Whether router outages, lost agents or missed deadlines degraded a run, and a warning for each.

    A realtime run that had an outage is degraded: its agents went on stepping
    with what they last heard. A lockstep run that completed waited the outage
    out and is not (it equals the in-process result); one that did not complete
    is. A realtime run whose agents missed more than ``run.max_miss_fraction`` of
    their deadlines is degraded too: its steps used data older than the model says.
    """
    missed = False
    miss_notes: list[str] = []
    rt = realtime_block or {}
    frac = rt.get("deadline_miss_fraction")
    if frac is not None and frac > scn.run.max_miss_fraction:
        missed = True
        rates = rt.get("per_agent_update_rate_hz", {})
        held = f"; the slowest agent held {min(rates.values()):.0f} Hz" if rates else ""
        miss_notes.append(
            f"realtime: {100 * frac:.1f} % of step deadlines missed at {1 / scn.run.dt:g} Hz, more than "
            f"run.max_miss_fraction = {scn.run.max_miss_fraction:g}{held}: the result is degraded"
        )
    outages = faults.get("router_outages", [])
    realtime = scn.run.mode == "realtime"
    notes = []
    for o in outages:
        if o["end_s"] is not None:
            span = f"to {o['end_s']:g} s ({o['duration_s']:g} s)"
        else:
            span = f"on, for at least {o['duration_s']:g} s (it never came back)"
        what = f"router outage from t = {o['start_s']:g} s {span}, agents {o['agents']}"
        if realtime:
            notes.append(f"{what}: their realtime steps went on with the neighbour data they last had")
        elif complete:
            notes.append(f"{what}: lockstep waited it out; the result is unaffected")
        else:
            notes.append(what)
    for r in faults.get("router_restarts", []):
        back = f"restarted at t = {r['restarted_s']:g} s" if r["restarted_s"] is not None else "not restarted"
        notes.append(f"the router on {r['endpoint']} died (exit {r['exit_code']}) at t = {r['died_s']:g} s; {back}")
    lost = faults.get("agents_lost", [])
    notes += loss_warnings(lost, faults.get("remaining"))
    return (bool(outages) and (realtime or not complete)) or missed or bool(lost), notes + miss_notes


def expected_telemetry(scn: Scenario, processes: dict[str, Any]) -> int:
    """Telemetry samples the agents published: every ``telemetry_every`` steps from 0, of the steps they reached."""
    every, n = scn.run.telemetry_every, scn.run.n_steps
    total = 0
    for p in processes.values():
        k = int(p.get("steps_done", 0))
        # An agent that finished published at steps 0 .. n-1; one stopped at step k published at k too.
        reached = n if p.get("status") in ("done", "diverged") else min(n, k + 1)
        total += -(-reached // every)
    return total


def recording_block(
    scn: Scenario, out_dir: Path, run_id: str, processes: dict[str, Any], origin: float
) -> dict[str, Any]:
    """The summary's ``recording``: how much of the run the live recording covers, from ``recorder-stats.json``.

    Keys: ``samples`` (telemetry samples recorded), ``expected`` (published:
    :func:`expected_telemetry`), ``coverage`` (their ratio, None if nothing was
    expected), ``stopped_by`` and ``router_outages`` (the recorder's own
    intervals without a router, ``[start_s, end_s]`` in seconds since the run's
    start, end None if it never came back); ``samples`` is None when the recorder
    left no statistics of this run.
    """
    expected = expected_telemetry(scn, processes)
    try:
        stats = json.loads((out_dir / "recorder-stats.json").read_text())
    except (OSError, ValueError):
        stats = {}
    block: dict[str, Any] = {"samples": None, "expected": expected, "coverage": None}
    block.update({"stopped_by": stats.get("stopped_by"), "router_outages": []})
    if stats.get("budget"):
        block["budget"] = stats["budget"]
    if stats.get("run") != run_id or "telemetry_samples" not in stats:
        return block
    samples = int(stats["telemetry_samples"])
    w0 = float(stats.get("wall_start", origin))
    spans = stats["router_outages"]
    outages = [[_since(w0 + a, origin), _since(None if b is None else w0 + b, origin)] for a, b in spans]
    block.update(samples=samples, router_outages=outages)
    block["coverage"] = round(min(1.0, samples / expected), 4) if expected else None
    return block


def recording_warnings(rec: dict[str, Any]) -> list[str]:
    """A warning when the recording is short of the run, saying why if the recorder knows."""
    if rec["samples"] is None:
        return ["the recorder left no statistics: the recording's coverage of the run is unknown"]
    c = rec["coverage"]
    if c is None or c >= COVERAGE_WARN:
        return []
    why = ""
    if rec["router_outages"]:
        spans = ", ".join(
            f"t = {a:g}-{b:g} s" if b is not None else f"from t = {a:g} s on" for a, b in rec["router_outages"]
        )
        why = f"; the recorder had no router at {spans}"
    elif rec.get("budget"):
        why = f"; the recorder stopped at its disk budget: {rec['budget']}"
    elif rec["stopped_by"] != "all-done":
        why = f"; the recorder stopped by {rec['stopped_by']}"
    n = f"{rec['samples']} of {rec['expected']} telemetry samples"
    return [f"the recording covers {100 * c:.0f} % of the run ({n}){why}"]


def _dist(a: np.ndarray) -> dict[str, float | None]:
    a = a[np.isfinite(a)]
    if not a.size:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def network_stats(scn: Scenario, files: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Sum the agents' files into the summary's ``network`` block."""

    def total(key: str) -> int:
        return int(sum(int(f.get(key, 0)) for f in files.values()))  # an older agent file may lack a count

    lat = np.concatenate([f["latency"].astype(float) for f in files.values()]) if files else np.zeros(0)
    return {
        "mode": scn.run.mode,
        "messages_sent": total("sent"),
        "messages_received": total("received"),
        "messages_dropped": total("dropped"),
        "bytes_sent": total("bytes_sent"),
        "malformed": total("malformed"),
        "stale": total("stale"),
        "foreign": total("foreign"),
        "duplicate": total("duplicate"),
        "resent": total("resent"),
        "resend_copies": total("resend_copies"),
        "latency_s": _dist(lat),
    }


def realtime_stats(scn: Scenario, files: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Gather the summary's ``realtime`` block: data ages, step start lateness and deadline misses."""
    ages = np.concatenate([f["ages"].astype(float) for f in files.values()]) if files else np.zeros(0)
    late = np.concatenate([f["lateness"].astype(float) for f in files.values()]) if files else np.zeros(0)
    steps = int(sum(len(f["lateness"]) for f in files.values()))
    misses = int(sum(int(f["deadline_misses"]) for f in files.values()))
    return {
        "rate_hz": 1.0 / scn.run.dt,
        "steps": steps,
        "deadline_misses": misses,
        "deadline_miss_fraction": misses / steps if steps else None,
        "data_age_s": _dist(ages),
        "step_lateness_s": _dist(late),
        "per_agent_deadline_misses": {str(i): int(f["deadline_misses"]) for i, f in files.items()},
        # Achieved control updates per second of wall time, and how far each step started from when it was
        # meant to (including the injected jitter), per agent.
        "per_agent_update_rate_hz": {
            str(i): float(f["update_rate_hz"]) for i, f in files.items() if "update_rate_hz" in f
        },
        "per_agent_start_error_s": {
            str(i): _dist(f["start_error"].astype(float)) for i, f in files.items() if "start_error" in f
        },
    }


# --------------------------------------------------------------------------- command line
def run_command(args: argparse.Namespace) -> int:
    """``hetdat run SCENARIO``: the networked run; prints the summary (or its JSON)."""
    from sim.results.outputs import print_summary

    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summ = launch(
            args.scenario,
            args.overrides,
            out=args.out,
            topology=args.topology,
            run_id=args.run_id,
            router_listen=args.router_listen,
            record=not args.no_record,
            stop=stop,
            progress=not args.json,
            secure=args.secure,
            tls=args.tls,
            record_max_mb=args.record_max_mb,
        )
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    out = Path(args.out) if args.out else default_out(summ["scenario"], "-run")
    if args.json:
        print(json.dumps(summ, indent=2))
    else:
        print_summary(summ)
        net = summ["network"]
        lat = net["latency_s"]
        p50 = "n/a" if lat["p50"] is None else f"{1e6 * lat['p50']:.0f} us"
        print(
            f"  network: {net['topology']}, {net['mode']}; {net['messages_sent']} sent, {net['messages_received']} "
            f"received, {net['messages_dropped']} dropped ({net['malformed']} malformed); latency p50 {p50}"
        )
        for i, p in summ["processes"].items():
            if p["status"] not in ("done", "diverged"):
                print(f"  agent {i}: {p['status']} {p['detail']}".rstrip())
        print(f"  wrote {out}/summary.json, trajectory.npz, trajectories.png")
    if stop.is_set():
        return 130
    if summ.get("degraded"):
        # Complete, but not to be trusted as is: the warnings say why (a router outage, missed deadlines).
        if not args.json:
            print("  degraded: " + "; ".join(w for w in summ["warnings"] if "degraded" in w or "outage" in w))
        return 1
    return 0 if summ["complete"] else 1


def demo_runs(out: Path, example: Callable[[str], str]) -> list[tuple[str, str, dict[str, Any]]]:
    """Run the networked rows of ``hetdat demo``: the corrected Algorithm 2 over a router, lockstep."""
    label = "alg2-robust"
    print(f"[net] {label}: 6 agent processes, router, recorder ...", file=sys.stderr, flush=True)
    summ = launch(example("examples/paper-filter.toml"), out=out / f"{label}-zenoh", topology="router", progress=True)
    return [(label, "zenoh router, lockstep", summ)]
