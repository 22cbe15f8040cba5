"""The container files: docker-compose.yml runs the paper's example, every command a valid hetdat invocation.

The shipped file is what ``hetdat compose`` writes for the paper's example (one host); the tool's own
tests, for other scenarios and several hosts, are in ``tests/test_compose_tool.py``.

PyYAML is not a dependency, so the compose file is read by :func:`parse_yaml`, a
parser of the small YAML subset it is written in (block mappings, ``- item``
sequences, JSON flow sequences, plain scalars, full-line comments); anything
outside the subset fails the test rather than being misread.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from sim.cli import build_parser
from sim.net import compose as compose_mod
from sim.record import live as record
from sim.scenario import model as scenario

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
PORT = 7447
SECRETS = "/secrets"


def _scalar(text: str) -> Any:
    if text.startswith(("[", "{", '"')):
        return json.loads(text)
    if re.fullmatch(r"-?\d+", text):
        return int(text)
    if text in ("", "null", "~"):
        return None
    if text[0] in "'&*!|>%@`" or ": " in text or " #" in text:
        raise ValueError(f"outside the supported YAML subset: {text!r}")
    return text


def parse_yaml(text: str) -> Any:
    """Parse the block-style YAML subset described in the module docstring."""
    lines = [
        (len(raw) - len(raw.lstrip(" ")), raw.strip())
        for raw in text.splitlines()
        if raw.strip() and not raw.lstrip().startswith("#")
    ]
    if any("\t" in raw for raw in text.splitlines()):
        raise ValueError("tabs are not YAML indentation")

    def block(i: int, indent: int) -> tuple[Any, int]:
        if lines[i][1].startswith("- "):
            items: list[Any] = []
            while i < len(lines) and lines[i][0] == indent and lines[i][1].startswith("- "):
                items.append(_scalar(lines[i][1][2:].strip()))
                i += 1
            return items, i
        mapping: dict[str, Any] = {}
        while i < len(lines) and lines[i][0] == indent:
            key, sep, rest = lines[i][1].partition(":")
            if not sep or key in mapping or (rest and not rest.startswith(" ")):
                raise ValueError(f"bad mapping line {lines[i][1]!r}")
            i += 1
            if rest.strip():
                mapping[key] = _scalar(rest.strip())
            elif i < len(lines) and lines[i][0] > indent:
                mapping[key], i = block(i, lines[i][0])
            else:
                mapping[key] = None
        return mapping, i

    doc, end = block(0, lines[0][0])
    if end != len(lines):
        raise ValueError(f"unexpected indentation at {lines[end][1]!r}")
    return doc


def test_the_subset_parser_reads_what_it_claims() -> None:
    doc = parse_yaml('# c\na:\n  b: ["x", 1]\n  c:\n    - 2\n    - y\n  d:\ne: plain words\n')
    assert doc == {"a": {"b": ["x", 1], "c": [2, "y"], "d": None}, "e": "plain words"}
    for bad in ("a: &anchor 1\n", "a:\n  b: 1\n c: 2\n", "a: x # comment\n", "a: 1\na: 2\n"):
        with pytest.raises(ValueError):
            parse_yaml(bad)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return parse_yaml(COMPOSE.read_text())


def agents_of(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: svc for name, svc in compose["services"].items() if svc.get("command", [None])[0] == "agent"}


def on_host(arg: str, svc: dict[str, Any], base: Path = ROOT) -> str:
    """A container path of ``svc`` as the host sees it, through the service's bind mounts (``./x:/y``)."""
    for vol in svc.get("volumes", []):
        src, dst = vol.split(":")[:2]
        if src.startswith(".") and (arg == dst or arg.startswith(dst + "/")):
            return str(base / src) + arg[len(dst) :]
    return arg


def test_router_listens_on_every_interface_with_its_port_published(compose: dict[str, Any]) -> None:
    router = compose["services"]["router"]
    args = build_parser().parse_args(router["command"])
    assert args.command == "router" and args.listen == [f"tcp/0.0.0.0:{PORT}"]
    # Published on the host (not only exposed to the compose network), so agents on other hosts reach it.
    assert "entrypoint" not in router and router["ports"] == [f"{PORT}:{PORT}"]
    assert "healthcheck" in router
    # It admits only the run's users and enforces the run's access control, once the secrets are written.
    assert args.users == f"{SECRETS}/users" and args.acl == f"{SECRETS}/acl.json5"
    assert router["depends_on"]["secrets"]["condition"] == "service_completed_successfully"
    assert f"secrets:{SECRETS}:ro" in router["volumes"]


def test_one_agent_service_per_agent_of_the_papers_example(compose: dict[str, Any]) -> None:
    agents = agents_of(compose)
    ids = []
    for name, svc in agents.items():
        args = build_parser().parse_args(svc["command"])
        # The scenario is mounted from the repository, not built into the image.
        assert "./examples:/scenario:ro" in svc["volumes"] and args.scenario == "/scenario/paper-filter.toml"
        scn = scenario.load(on_host(args.scenario, svc), args.overrides)
        assert scn.name == "paper-filter"
        scn.agent(args.id)  # the id is in the scenario
        ids.append(args.id)
        assert name == f"agent-{args.id}"
        assert args.connect == [f"tcp/router:{PORT}"] and args.mode == "client"
        assert args.run_id == "compose"
        assert args.out.startswith("/out/")
        assert svc["depends_on"]["router"]["condition"] == "service_healthy"
        assert "out:/out" in svc["volumes"] and f"secrets:{SECRETS}:ro" in svc["volumes"]
        assert args.credentials == f"{SECRETS}/agent-{args.id}.cred"  # its own, nobody else's
    assert sorted(ids) == [1, 2, 3, 4, 5, 6] == sorted(scenario.load(ROOT / "examples/paper-filter.toml").ids)


def test_recorder_service_records_the_compose_run(compose: dict[str, Any]) -> None:
    rec = compose["services"]["recorder"]
    assert rec["entrypoint"] == ["python", "-m", "sim.record"]
    args = record.build_parser().parse_args(rec["command"])
    assert args.run == "compose" and args.connect == [f"tcp/router:{PORT}"]
    assert args.agents == len(agents_of(compose)) and args.out.startswith("/out/")
    assert "out:/out" in rec["volumes"]
    assert args.credentials == f"{SECRETS}/recorder.cred" and f"secrets:{SECRETS}:ro" in rec["volumes"]


def test_collect_receives_the_agents_files_over_the_run_and_assembles_them(compose: dict[str, Any]) -> None:
    collect = compose["services"]["collect"]
    args = build_parser().parse_args(collect["command"])
    assert args.command == "assemble" and args.dir == "/out"
    agents = [build_parser().parse_args(s["command"]) for s in agents_of(compose).values()]
    assert {a.out for a in agents} == {"/out/agents"}  # where assemble looks for agent-<id>.npz
    # Every agent sends its files to the collector and waits for it and the recorder before step 0.
    assert all(a.send_results and a.await_recorder for a in agents)
    assert on_host(args.scenario, collect) == str(ROOT / "examples/paper-filter.toml")
    # It collects over the run's own session as the user 'collector': up with the router, not after the agents.
    assert args.run_id == "compose" and args.connect == [f"tcp/router:{PORT}"]
    assert args.credentials == f"{SECRETS}/collector.cred"
    assert collect["depends_on"] == {"router": {"condition": "service_healthy"}}
    assert "out:/out" in collect["volumes"] and f"secrets:{SECRETS}:ro" in collect["volumes"]


def test_every_service_runs_the_one_image_and_only_known_commands(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(services) == {"secrets", "router", "recorder", "collect", *(f"agent-{i}" for i in range(1, 7))}
    for name, svc in services.items():
        assert svc["image"] == "hetdat:latest" and svc["build"] == ".", name
        assert svc["user"] == compose_mod.SERVICE_USER != "0:0", name  # never root, whoever generated it
        assert all(isinstance(c, str) for c in svc["command"]), name
        if "entrypoint" not in svc:
            build_parser().parse_args(svc["command"])
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            assert src in compose["volumes"] or (src.startswith("./") and (ROOT / src).is_dir()), (name, vol)
        for dep in svc.get("depends_on", {}):
            assert dep in services, name
    # Agents reach the router by its service name.
    talk = [n for n in services if n not in ("router", "secrets", "collect")]
    assert all(f"tcp/router:{PORT}" in services[n]["command"] for n in talk)


def test_every_zenoh_service_runs_zenoh_on_one_worker_as_hetdat_run_does(compose: dict[str, Any]) -> None:
    from sim.net.processes import ONE_WORKER_ENV

    services = compose["services"]
    for name in ("router", "recorder", "collect", *agents_of(compose)):
        assert services[name]["environment"] == ONE_WORKER_ENV, name
    assert "environment" not in services["secrets"]  # no zenoh there


def test_the_secrets_service_writes_what_every_other_service_reads(compose: dict[str, Any], tmp_path: Path) -> None:
    """Run the one-shot ``hetdat secrets`` as the file says, into a folder standing in for the volume."""
    from router.server import router_security
    from sim.cli import main
    from sim.net.commands import security_of as _security_of

    svc = compose["services"]["secrets"]
    args = build_parser().parse_args(svc["command"])
    assert args.command == "secrets" and args.out == SECRETS
    assert svc["volumes"] == ["./examples:/scenario:ro", f"secrets:{SECRETS}"]
    assert "depends_on" not in svc and not args.tls

    def here(argv: list[str], service: dict[str, Any] = svc) -> list[str]:
        return [on_host(a, service).replace(SECRETS, str(tmp_path)) for a in argv]

    assert main(here(svc["command"])) == 0
    scn = scenario.load(on_host(args.scenario, svc), args.overrides)
    acl = json.loads((tmp_path / "acl.json5").read_text())
    router = build_parser().parse_args(here(compose["services"]["router"]["command"]))
    security, acl_text = router_security(router)
    assert security is not None and security.users_file == str(tmp_path / "users") and json.loads(acl_text) == acl
    for name, agent in agents_of(compose).items():
        a = build_parser().parse_args(here(agent["command"], agent))
        # The access control is for the run the agents are in, and the agent logs in as itself.
        assert a.run_id == args.run_id and a.scenario == on_host(args.scenario, svc)
        assert _security_of(a).user == name
        own = [f"hetdat/{a.run_id}/agent/{a.id}/**", f"hetdat/{a.run_id}/results/{a.id}"]  # its keys, its results
        assert any(r["key_exprs"] == own and r["id"] == f"{name}/ingress/put" for r in acl["rules"])
    rec = record.build_parser().parse_args(here(compose["services"]["recorder"]["command"]))
    assert record.security_from_args(rec).user == "recorder" and rec.run == args.run_id
    assert {s["id"] for s in acl["subjects"]} == {*agents_of(compose), "recorder", "launcher", "collector"}
    assert len(scn.ids) == len(agents_of(compose))


def test_the_shipped_file_is_what_hetdat_compose_writes_for_the_papers_example(tmp_path: Path) -> None:
    scn = scenario.load(ROOT / "examples/paper-filter.toml")
    cfg = compose_mod.ComposeSettings(
        Path("examples/paper-filter.toml"), build=".", one_shot_secrets=True, timeout_s=scn.run.timeout_s
    )
    (path,) = compose_mod.write_compose(scn, compose_mod.single_host(scn), tmp_path, cfg).values()
    # Regenerate it with: hetdat compose examples/paper-filter.toml --one-shot-secrets --build . --out .
    assert path.read_text() == COMPOSE.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["docker-compose.yml"]  # nothing secret written


def test_dockerfile_installs_the_project_with_hetdat_as_entrypoint() -> None:
    lines = [ln for ln in (ROOT / "Dockerfile").read_text().splitlines() if not ln.lstrip().startswith("#")]
    logical = re.sub(r"\\\n", " ", "\n".join(lines))  # join continuation lines
    instructions = [ln.split(None, 1) for ln in logical.splitlines() if ln.strip()]
    keywords = [kw for kw, _ in instructions]
    assert all(kw.isupper() for kw in keywords)
    assert instructions[0] == ["FROM", "python:3.11-slim"]
    assert ["ENTRYPOINT", '["hetdat"]'] in instructions
    assert any(kw == "RUN" and "pip install . -c constraints.txt" in rest for kw, rest in instructions)
    assert keywords.index("COPY") < keywords.index("RUN") < keywords.index("ENTRYPOINT")
    # The secrets volume starts owned by the image's user, private (hetdat secrets writes into it).
    assert "chown hetdat:hetdat /out /secrets" in logical and "chmod 700 /secrets" in logical
    # An unprivileged user of the fixed uid every generated service runs as.
    uid = compose_mod.SERVICE_UID
    assert f"--uid {uid} --gid {uid} hetdat" in logical and ["USER", f"{uid}:{uid}"] in instructions
    ignored = (ROOT / ".dockerignore").read_text().split()
    for needed in ("pyproject.toml", "constraints.txt", "agents", "sim", "router", "examples"):
        assert needed not in ignored and (ROOT / needed).exists()
    assert {".venv", "out", ".git"} <= set(ignored)
