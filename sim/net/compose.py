"""``hetdat compose SCENARIO [--hosts FILE] [--out DIR]``: docker compose files for the user's own scenario.

One file for one host, or one per host of a hosts file, each in a folder that is
copied to its host as it is:

``docker-compose.yml``
    The services of that host, all from the one image (``--image``, the
    Dockerfile's): on the router's host the ``router`` (its port published on
    the host, a healthcheck), the ``recorder`` and ``collect`` (``hetdat
    assemble --connect``: it receives every agent's files over the run's own
    Zenoh session, :mod:`sim.net.collect`, says when every agent has finished
    or been lost, then assembles); on every host one ``agent-<id>`` service per
    agent placed there, which takes step 0 only once the recorder and the
    collector are subscribed and sends its files to the collector at its end.
    The header says which port to open and the start window (``run.timeout_s``).
``scenario/``
    A copy of the scenario file (and of any file it names, e.g. an empirical
    delay's samples), mounted read-only at ``/scenario``: the image holds no
    scenario, so the same image runs any team.
``secrets/`` (0700)
    Only what that host's processes need, written now with fresh passwords
    (:func:`sim.net.credentials.write_secrets`, the same as ``hetdat secrets``):
    the router's users file and access control and the recorder's and the
    collector's credentials on the router's host, each agent's own credentials
    on its own host and nowhere else. Mounted read-only at ``/secrets``.
``out/``
    Mounted at ``/out``: the agents write ``out/agents/agent-<id>.npz`` on their
    own host, the recorder ``out/recording/``, ``collect`` every agent's file into
    the router host's ``out/agents/`` and the run's ``summary.json``,
    ``trajectory.npz`` and figures into ``out/``.

Every deployment has its own run id (``compose-<hex>``, or ``--run``), so two
deployments never share keys; its passwords are fresh. The containers run as the
image's unprivileged user (uid :data:`SERVICE_UID`, ``user:`` in every service),
never as root: ``secrets/`` and ``out/`` must be owned by that uid. Run as root,
``hetdat compose`` gives them to it; otherwise it says what to ``chown``.

The hosts file is TOML::

    router = "lab1"             # the host of the router, the recorder and collect
    address = "10.0.0.1"        # how the other hosts reach the router (name or IP)
    port = 7447                 # optional, the router's port (default --port)
    [hosts]
    lab1 = [1, 2]               # host name = the agent ids it runs
    lab2 = [3, 4]
    lab3 = [5, 6]

Every agent is placed exactly once; the router's host may run no agent (``[]``).

``--one-shot-secrets`` writes the single-host form the repository ships
(``docker-compose.yml``): no secrets are written now; a one-shot ``secrets``
service makes fresh ones into a named volume at every ``up``, and the outputs go
to the named volume ``out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import textwrap
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from secrets import token_hex
from typing import Any

from sim.net.credentials import COLLECTOR_USER, RECORDER_USER, agent_user, write_secrets
from sim.net.options import check_run_id
from sim.net.processes import ONE_WORKER_ENV
from sim.results.paths import default_out
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario, load
from sim.scenario.overrides import apply_override
from sim.scenario.runconfig import require_step

COMPOSE_NAME = "docker-compose.yml"
IMAGE = "hetdat:latest"
PORT = 7447
RUN_ID = "compose"  # the shipped single-host file's (its one router meets no other deployment)
SERVICE_UID = 10001  # the Dockerfile's user 'hetdat': every service runs as it, never as root
SERVICE_USER = f"{SERVICE_UID}:{SERVICE_UID}"
SCENARIO_DIR = "/scenario"
SECRETS_DIR = "/secrets"
OUT_DIR = "/out"
LOCAL = "local"  # the one host of a compose without a hosts file
_HOST_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,62}")
_HEALTHCHECK = {
    "test": ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', {port}), 1).close()"],
    "start_period": "20s",
    "start_interval": "1s",
    "interval": "30s",
    "timeout": "2s",
    "retries": 3,
}


@dataclass(frozen=True)
class Placement:
    """Which host runs what.

    Attributes
    ----------
    router : str
        The host of the router, the recorder and ``collect``.
    address : str
        How the other hosts reach the router's host.
    port : int
        The router's port, published on its host.
    hosts : dict of str to tuple of int
        Host name -> the ids of the agents it runs, in the hosts file's order.
    """

    router: str
    address: str
    port: int
    hosts: dict[str, tuple[int, ...]]


def single_host(scn: Scenario, port: int = PORT) -> Placement:
    """Every process on one host: the agents reach the router by its service name."""
    return Placement(LOCAL, "router", port, {LOCAL: scn.ids})


def read_hosts(path: str | Path, scn: Scenario, port: int = PORT) -> Placement:
    """Read and check a hosts file (module docstring) against the scenario's agents.

    Raises
    ------
    ScenarioError
        One line naming the file, the field and the fix: an unknown key, a host
        name that cannot be a folder, an agent placed twice, not placed, or not in
        the scenario, a router host that is not listed.
    """
    where = f"--hosts {str(path)!r}"
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError(f"{where}: cannot read it ({exc.strerror or exc})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{where}: not a TOML file ({exc})") from None
    unknown = sorted(set(raw) - {"router", "address", "port", "hosts"})
    if unknown:
        raise ScenarioError(f"{where}: unknown key {unknown[0]!r}; allowed: router, address, port, hosts")
    hosts_tab = raw.get("hosts")
    if not isinstance(hosts_tab, dict) or not hosts_tab:
        raise ScenarioError(f"{where}: hosts: expected a table of host = [agent ids], e.g. [hosts] lab1 = [1, 2]")
    hosts: dict[str, tuple[int, ...]] = {}
    placed: dict[int, str] = {}
    known = set(scn.ids)
    for name, ids in hosts_tab.items():
        if not _HOST_NAME.fullmatch(name):
            raise ScenarioError(f"{where}: hosts.{name}: a host name is letters, digits, '.', '_' and '-'")
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise ScenarioError(f"{where}: hosts.{name}: expected a list of agent ids, got {ids!r}")
        for i in ids:
            if i not in known:
                raise ScenarioError(f"{where}: hosts.{name}: no agent with id {i} in the scenario (ids: {_ids(known)})")
            if i in placed:
                raise ScenarioError(f"{where}: hosts.{name}: agent {i} is already on host {placed[i]!r}")
            placed[i] = name
        hosts[name] = tuple(ids)
    missing = sorted(known - set(placed))
    if missing:
        raise ScenarioError(f"{where}: agents {_ids(missing)} are on no host; add them to a host's list")
    router = raw.get("router")
    if not isinstance(router, str) or router not in hosts:
        raise ScenarioError(f"{where}: router: expected the name of a listed host ({', '.join(hosts)}), got {router!r}")
    address = raw.get("address")
    if not isinstance(address, str) or not address or any(c in address for c in " /:"):
        raise ScenarioError(f"{where}: address: expected the router host's name or IP address, got {address!r}")
    p = raw.get("port", port)
    if not isinstance(p, int) or isinstance(p, bool) or not 0 < p < 65536:
        raise ScenarioError(f"{where}: port: expected a TCP port 1-65535, got {p!r}")
    return Placement(router, address, p, hosts)


def _ids(ids: Any) -> str:
    ids = sorted(ids)
    shown = ", ".join(map(str, ids[:8]))
    return shown + (f" and {len(ids) - 8} more" if len(ids) > 8 else "")


@dataclass(frozen=True)
class ComposeSettings:
    """How the compose files are written (the command line's options)."""

    scenario: Path
    overrides: tuple[str, ...] = ()
    run_id: str = RUN_ID
    image: str = IMAGE
    build: str | None = None
    one_shot_secrets: bool = False
    user: str | None = SERVICE_USER
    timeout_s: float = 10.0


def host_services(scn: Scenario, place: Placement, host: str, cfg: ComposeSettings) -> dict[str, Any]:
    """The compose document of ``host``: its services and volumes (a dictionary, YAML-ready)."""
    scenario = f"{SCENARIO_DIR}/{cfg.scenario.name}"
    sets = [a for o in cfg.overrides for a in ("--set", o)]
    on_router = host == place.router
    connect = f"tcp/router:{place.port}" if on_router else f"tcp/{place.address}:{place.port}"
    mounts = _mounts(cfg)
    services: dict[str, Any] = {}
    if cfg.one_shot_secrets:
        services["secrets"] = {
            **_base(cfg, zenoh=False),
            "command": ["secrets", scenario, *sets, "--run", cfg.run_id, "--out", SECRETS_DIR],
            "volumes": [mounts["scenario"], f"secrets:{SECRETS_DIR}"],
        }
    if on_router:
        services["router"] = {
            **_base(cfg),
            "command": [
                "router",
                "--listen",
                f"tcp/0.0.0.0:{place.port}",
                "--users",
                f"{SECRETS_DIR}/users",
                "--acl",
                f"{SECRETS_DIR}/acl.json5",
            ],  # fmt: skip
            # Published on the host: agents on other hosts connect to address:port.
            "ports": [f"{place.port}:{place.port}"],
            "volumes": [mounts["secrets"]],
            "healthcheck": _healthcheck(place.port),
        }
        if cfg.one_shot_secrets:
            services["router"]["depends_on"] = {"secrets": {"condition": "service_completed_successfully"}}
    for i in place.hosts[host]:
        svc = {
            **_base(cfg),
            "command": [
                "agent",
                scenario,
                *sets,
                "--id",
                str(i),
                "--connect",
                connect,
                "--run",
                cfg.run_id,
                "--out",
                f"{OUT_DIR}/agents",
                "--credentials",
                f"{SECRETS_DIR}/{agent_user(i)}.cred",
                # Step 0 once the recorder and the collector are subscribed; the files go to the collector.
                "--await-recorder",
                "--send-results",
            ],  # fmt: skip
            "volumes": [mounts["out"], mounts["scenario"], mounts["secrets"]],
        }
        if on_router:
            svc["depends_on"] = {"router": {"condition": "service_healthy"}}
        services[f"agent-{i}"] = svc
    if on_router:
        services["recorder"] = {
            **_base(cfg),
            "entrypoint": ["python", "-m", "sim.record"],
            "command": [
                "live",
                "--run",
                cfg.run_id,
                "--connect",
                connect,
                "--out",
                f"{OUT_DIR}/recording",
                "--agents",
                str(len(scn.agents)),
                "--credentials",
                f"{SECRETS_DIR}/{RECORDER_USER}.cred",
            ],  # fmt: skip
            "depends_on": {"router": {"condition": "service_healthy"}},
            "volumes": [mounts["out"], mounts["secrets"]],
        }
        # The agents' files come over the run's own session (sim/net/collect.py): no copy, on any host.
        services["collect"] = {
            **_base(cfg),
            "command": [
                "assemble",
                OUT_DIR,
                "--scenario",
                scenario,
                *sets,
                "--run",
                cfg.run_id,
                "--connect",
                connect,
                "--credentials",
                f"{SECRETS_DIR}/{COLLECTOR_USER}.cred",
            ],  # fmt: skip
            "depends_on": {"router": {"condition": "service_healthy"}},
            "volumes": [mounts["out"], mounts["scenario"], mounts["secrets"]],
        }
    doc: dict[str, Any] = {"services": services}
    if cfg.one_shot_secrets:
        doc["volumes"] = {"out": None, "secrets": None}
    return doc


def _base(cfg: ComposeSettings, zenoh: bool = True) -> dict[str, Any]:
    base: dict[str, Any] = {}
    if cfg.build is not None:
        base["build"] = cfg.build
    base["image"] = cfg.image
    if cfg.user is not None:
        base["user"] = cfg.user
    if zenoh:
        # One zenoh worker thread per process, as `hetdat run` gives them (sim/net/processes.py).
        base["environment"] = dict(ONE_WORKER_ENV)
    return base


def _mounts(cfg: ComposeSettings) -> dict[str, str]:
    if cfg.one_shot_secrets:
        folder = cfg.scenario.parent.as_posix()
        scenario = folder if folder.startswith(("/", ".")) else f"./{folder}"
        return {
            "out": f"out:{OUT_DIR}",
            "secrets": f"secrets:{SECRETS_DIR}:ro",
            "scenario": f"{scenario}:{SCENARIO_DIR}:ro",
        }
    return {
        "out": f"./out:{OUT_DIR}",
        "secrets": f"./secrets:{SECRETS_DIR}:ro",
        "scenario": f"./scenario:{SCENARIO_DIR}:ro",
    }


def _healthcheck(port: int) -> dict[str, Any]:
    check = dict(_HEALTHCHECK)
    check["test"] = [part.replace("{port}", str(port)) for part in _HEALTHCHECK["test"]]
    return check


def to_yaml(doc: dict[str, Any], indent: int = 0) -> str:
    """``doc`` as block-style YAML: mappings as blocks, lists and small maps of strings in JSON flow style.

    Every string is JSON-quoted (JSON is YAML), so no value is ever misread (``on``, ``7447:7447``,
    a ``#``); keys are plain. This is the subset ``tests/test_compose.py`` parses.
    """
    pad = " " * indent
    out: list[str] = []
    for key, value in doc.items():
        if isinstance(value, dict) and not _flat_strings(value):
            out.append(f"{pad}{key}:")
            if value:
                out.append(to_yaml(value, indent + 2))
        elif value is None:
            out.append(f"{pad}{key}:")
        else:
            out.append(f"{pad}{key}: {json.dumps(value)}")
    return "\n".join(out)


def _flat_strings(d: dict[str, Any]) -> bool:
    """A map small and flat enough for one JSON line (an ``environment``)."""
    return bool(d) and all(isinstance(v, str) for v in d.values()) and all(k.isupper() for k in d)


def network_lines(place: Placement, cfg: ComposeSettings) -> list[str]:
    """What the network and the clock need: the router's port to open, the start window."""
    if len(place.hosts) > 1:
        lines = [
            f"Open TCP port {place.port} on the router's host ({place.router}) to the other hosts; they need "
            f"outbound TCP to {place.address}:{place.port}"
        ]
    else:
        lines = [f"The router's TCP port {place.port} is published on this host (open it to agents from elsewhere)"]
    lines.append(
        f"Start window: every agent must be up within run.timeout_s = {cfg.timeout_s:g} s of the first, and the "
        "recorder and collect with them (the agents wait for both); else the run stops naming who is missing"
    )
    return lines


def _header(scn: Scenario, place: Placement, host: str, cfg: ComposeSettings) -> str:
    here = ", ".join(f"agent-{i}" for i in place.hosts[host]) or "no agent"
    sets = "".join(f" --set {o}" for o in cfg.overrides)
    lines = [f"# {scn.name} ({cfg.scenario.name}{sets}), run {cfg.run_id!r}: written by hetdat compose."]
    if len(place.hosts) == 1:
        lines.append(f"# One host: the router (its port published), {len(scn.agents)} agents, the recorder, collect.")
    else:
        role = "; the router (its port published), the recorder and collect" if host == place.router else ""
        lines.append(f"# Host {host} of {len(place.hosts)}: {here}{role}.")
    lines.append(f"# The image: docker build -t {cfg.image} . in the hetdat repository (on every host, or push it).")
    lines.append("# The scenario is mounted at /scenario (read-only), not built in: the image runs any team.")
    lines += [f"# {part}" for line in network_lines(place, cfg) for part in textwrap.wrap(line + ".", 100)]
    if host == place.router:
        lines.append(
            "# collect says when every agent has finished or been lost (docker compose logs -f collect), then\n"
            "# writes the run's summary.json, trajectory.npz and figure into out/: no file is copied by hand."
        )
    if cfg.one_shot_secrets:
        lines += [
            "#   docker compose up --build    # agents, recorder and collect stop by themselves; then Ctrl-C",
            "#   docker compose cp collect:/out ./out   # the run's summary.json, trajectory.npz, figures",
            "# The one-shot service 'secrets' writes fresh credentials (0600) into the volume 'secrets' at every",
            "# up; the router admits only those users and its access control lets agent i publish only under",
            "# hetdat/<run>/agent/<i>/** and its results key. Every container runs as the image's user (uid",
            f"# {SERVICE_UID}), so on one host the modes do not keep one container from another's file: for",
            "# several hosts, hetdat compose --hosts FILE gives each host only its own credentials.",
        ]
    else:
        if len(place.hosts) == 1:
            lines.append("#   docker compose up    # agents, recorder and collect stop by themselves; results in ./out")
        else:
            lines += [
                "# Start the router's host first, then the others within the start window:",
                "#   docker compose up    # results in the router host's ./out",
            ]
        which = "every credential of the run" if len(place.hosts) == 1 else "only this host's credentials"
        lines += [
            f"# secrets/ holds {which} (0600). The services run as uid {SERVICE_UID} (the image's user"
            " 'hetdat'), never root:",
            f"# secrets/ and out/ must be owned by it: sudo chown -R {SERVICE_USER} secrets out",
        ]
    return "\n".join(lines) + "\n"


def write_compose(scn: Scenario, place: Placement, out: Path, cfg: ComposeSettings) -> dict[str, Path]:
    """Write each host's folder (module docstring) under ``out``; return host -> its compose file.

    With one host the folder is ``out`` itself; with several, ``out/<host>``.
    """
    check_run_id(cfg.run_id, "--run")
    written: dict[str, Path] = {}
    folders = {h: out if len(place.hosts) == 1 else out / h for h in place.hosts}
    if not cfg.one_shot_secrets:
        secrets = write_secrets(scn, cfg.run_id, out / ".secrets-all")
        try:
            for host, folder in folders.items():
                _host_folder(scn, place, host, folder, cfg, secrets)
        finally:
            shutil.rmtree(secrets.folder, ignore_errors=True)
    for host, folder in folders.items():
        folder.mkdir(parents=True, exist_ok=True)
        text = _header(scn, place, host, cfg) + to_yaml(host_services(scn, place, host, cfg)) + "\n"
        path = folder / COMPOSE_NAME
        path.write_text(text)
        written[host] = path
    return written


def _host_folder(scn: Scenario, place: Placement, host: str, folder: Path, cfg: ComposeSettings, secrets: Any) -> None:
    """``scenario/``, ``secrets/`` (only this host's) and ``out/`` of one host's folder."""
    from router.security import secret_dir

    (folder / "out" / "agents").mkdir(parents=True, exist_ok=True)
    for src, rel in scenario_files(cfg.scenario, cfg.overrides):
        dst = folder / "scenario" / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
    own = secret_dir(folder / "secrets")
    for stale in own.iterdir():  # a host that no longer runs an agent keeps none of its credentials
        stale.unlink()
    names = [agent_user(i) for i in place.hosts[host]]
    if host == place.router:
        names += [RECORDER_USER, COLLECTOR_USER]
        _copy_secret(secrets.users, own)
        _copy_secret(secrets.acl, own)
    for name in names:
        _copy_secret(secrets.credentials[name], own)


def _copy_secret(src: Path, folder: Path) -> None:
    from router.security import write_secret

    write_secret(folder / src.name, src.read_bytes())


def scenario_files(path: Path, overrides: Sequence[str] = ()) -> list[tuple[Path, Path]]:
    """The scenario file and every file it names (a ``file`` key, relative to its folder): (source, relative path).

    ``overrides`` are the ``--set`` items the agents get: a file named there is mounted too.

    Raises
    ------
    ScenarioError
        A named file that is outside the scenario's folder (it could not be mounted beside it).
    """
    out = [(path, Path(path.name))]
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    for item in overrides:
        apply_override(raw, item)
    base = path.parent.resolve()
    for value in _file_keys(raw):
        src = (path.parent / value).resolve()
        try:
            rel = src.relative_to(base)
        except ValueError:
            raise ScenarioError(
                f"{path}: the file {value!r} it names is outside its folder; move it beside the scenario"
            ) from None
        out.append((src, rel))
    return out


def _file_keys(node: Any) -> list[str]:
    if isinstance(node, dict):
        found = [v for k, v in node.items() if k == "file" and isinstance(v, str)]
        return found + [f for v in node.values() for f in _file_keys(v)]
    if isinstance(node, list):
        return [f for v in node for f in _file_keys(v)]
    return []


def compose_command(args: argparse.Namespace) -> int:
    """``hetdat compose SCENARIO``: write the compose file(s) and say how to start them."""
    scn = load(args.scenario, args.overrides)
    require_step(scn.run, "hetdat compose")
    place = read_hosts(args.hosts, scn, args.port) if args.hosts else single_host(scn, args.port)
    if args.one_shot_secrets and len(place.hosts) > 1:
        raise ScenarioError("--one-shot-secrets: one host only (each host needs its own credentials); drop --hosts")
    out = Path(args.out) if args.out else default_out(scn.name, "-compose")
    cfg = ComposeSettings(
        Path(args.scenario),
        tuple(args.overrides),
        args.run_id or fresh_run_id(args.one_shot_secrets),
        args.image,
        args.build,
        args.one_shot_secrets,
        timeout_s=scn.run.timeout_s,
    )
    if cfg.one_shot_secrets:
        # The scenario is mounted from where it is, relative to the compose file.
        rel = os.path.relpath(Path(args.scenario).resolve(), out.resolve())
        cfg = dataclasses.replace(cfg, scenario=Path(rel))
    try:
        written = write_compose(scn, place, out, cfg)
        owned = _own_by_service_user(written, cfg)
    except OSError as exc:
        raise ScenarioError(f"--out {str(out)!r}: cannot write there ({exc.strerror or exc})") from None
    for host, path in written.items():
        agents = ", ".join(map(str, place.hosts[host])) or "none"
        role = " (router, recorder, collect)" if host == place.router else ""
        print(f"wrote {path}: agents {agents}{role}")
    print(f"run id {cfg.run_id!r}")
    for line in network_lines(place, cfg):
        print(line)
    if not cfg.one_shot_secrets and not owned:
        print(f"the services run as uid {SERVICE_UID}: on each host, sudo chown -R {SERVICE_USER} secrets out")
    if len(written) > 1:
        print(f"copy each folder to its host, start {place.router} first: docker compose up")
    return 0


def fresh_run_id(one_shot: bool = False) -> str:
    """A deployment's own run id, ``compose-<8 hex>``; the shipped single-host file's fixed :data:`RUN_ID`."""
    return RUN_ID if one_shot else f"{RUN_ID}-{token_hex(4)}"


def _own_by_service_user(written: dict[str, Path], cfg: ComposeSettings) -> bool:
    """As root, give each folder's ``secrets/`` and ``out/`` to the services' uid; whether that was done."""
    if cfg.one_shot_secrets or os.geteuid() != 0:
        return False
    for path in written.values():
        for top in (path.parent / "secrets", path.parent / "out"):
            for p in [top, *top.rglob("*")]:
                os.chown(p, SERVICE_UID, SERVICE_UID)
    return True
