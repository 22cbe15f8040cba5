"""``hetdat compose``: compose files for a user's own team, on one host or several (no docker engine here).

Each generated file is read back with the YAML subset parser of ``tests/test_compose.py``, and every
service's command is parsed by hetdat's own parsers, its paths followed through its bind mounts to the
files ``hetdat compose`` wrote: the scenario it mounts, the credentials it names. The netns test stays the
running multi-host test.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

import pytest

from router.security import read_credential
from sim.cli import build_parser, main
from sim.net import compose
from sim.record import live as record
from sim.scenario import model as scenario
from sim.scenario.fields import ScenarioError
from tests.test_compose import on_host, parse_yaml

ROOT = Path(__file__).resolve().parents[1]

# Not the paper's team: ids 10.., three kinds, an empirical delay read from a file beside the scenario.
TEAM = """
name = "lab-team"
[run]
T = 5.0
dt = 1e-3
tail_from = 2.0
[algorithm]
id = 2
mode = "robust"
[graph]
edges = [[10, 11], [11, 12], [12, 20], [20, 21], [21, 10], [10, 12]]
[[agents]]
id = 10
kind = "single"
x0 = [0.0, 0.0]
reference = { kind = "constant", value = [1.0, 1.0] }
[[agents]]
id = 11
kind = "single"
x0 = [1.0, 0.0]
reference = { kind = "constant", value = [0.0, 1.0] }
[[agents]]
id = 12
kind = "double"
x0 = [0.0, 2.0]
reference = { kind = "constant", value = [0.0, 0.5] }
[[agents]]
id = 20
kind = "double"
x0 = [2.0, 2.0]
reference = { kind = "constant", value = [2.0, 0.0] }
[[agents]]
id = 21
kind = "euler-lagrange"
x0 = [0.5, 0.5]
plant = { model = "point-mass", m = 2.0, c = 0.3 }
theta_hat0 = [0.0, 0.0]
reference = { kind = "constant", value = [0.5, 0.2] }
[network.comm]
delay = { kind = "empirical", file = "data/delays.csv" }
"""

HOSTS = """
router = "lab1"
address = "10.1.2.3"
port = 7500
[hosts]
lab1 = []
lab2 = [10, 11, 12]
lab3 = [20, 21]
"""


@pytest.fixture()
def team(tmp_path: Path) -> Path:
    folder = tmp_path / "src"
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "delays.csv").write_text("0.001, 0.002\n0.003\n")
    (folder / "team.toml").write_text(TEAM)
    (tmp_path / "hosts.toml").write_text(HOSTS)
    return folder / "team.toml"


def read(path: Path) -> dict[str, Any]:
    return parse_yaml(path.read_text())["services"]


def secrets_of(folder: Path) -> set[str]:
    return {p.name for p in (folder / "secrets").iterdir()}


def test_three_hosts_each_with_only_its_own_agents_and_credentials(
    team: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "deploy"
    sets = ["--set", "run.T=8"]
    assert main(["compose", str(team), *sets, "--hosts", str(tmp_path / "hosts.toml"), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "start lab1 first" in said
    # The port to open, the other hosts' outbound need and the start window, printed and in every header.
    needs = ["Open TCP port 7500 on the router's host (lab1)", "outbound TCP to 10.1.2.3:7500",
             "run.timeout_s = 10 s"]  # fmt: skip
    assert all(n in said for n in needs)
    run_id = next(line.split("'")[1] for line in said.splitlines() if line.startswith("run id "))
    assert run_id.startswith("compose-") and len(run_id) == len("compose-") + 8
    assert sorted(p.name for p in out.iterdir()) == ["lab1", "lab2", "lab3"]  # the full secrets folder is gone
    scn = scenario.load(team, ["run.T=8"])
    placed = {"lab1": [], "lab2": [10, 11, 12], "lab3": [20, 21]}
    users: set[str] = set()
    for host, ids in placed.items():
        folder = out / host
        services = read(folder / "docker-compose.yml")
        agents = {n: s for n, s in services.items() if n.startswith("agent-")}
        assert sorted(agents) == [f"agent-{i}" for i in ids]
        # Only this host's agents' credentials, and on the router's host the router's and recorder's files.
        own = {f"agent-{i}.cred" for i in ids}
        services_of_router = {"users", "acl.json5", "recorder.cred", "collector.cred"}
        assert secrets_of(folder) == (own | services_of_router if host == "lab1" else own)
        header = " ".join(ln[2:] for ln in (folder / "docker-compose.yml").read_text().splitlines() if ln[:1] == "#")
        assert all(n in header for n in needs), host
        assert stat.S_IMODE((folder / "secrets").stat().st_mode) == 0o700
        assert {stat.S_IMODE(p.stat().st_mode) for p in (folder / "secrets").iterdir()} == {0o600}
        for name, svc in agents.items():
            args = build_parser().parse_args(svc["command"])
            assert args.command == "agent" and f"agent-{args.id}" == name
            # The router is on another host: reached by its address and published port.
            assert args.connect == ["tcp/10.1.2.3:7500"] and "depends_on" not in svc
            assert args.run_id == run_id and args.out == "/out/agents" and args.overrides == ["run.T=8"]
            assert args.send_results and args.await_recorder
            # The scenario is mounted from the host's folder, and is the user's scenario with its file.
            assert "./scenario:/scenario:ro" in svc["volumes"] and "./out:/out" in svc["volumes"]
            assert scenario.load(on_host(args.scenario, svc, folder), args.overrides) == scn
            cred = Path(on_host(args.credentials, svc, folder))
            assert cred.is_file() and read_credential(cred).user == name
            users.add(read_credential(cred).user)
            assert svc["user"] == compose.SERVICE_USER and svc["image"] == "hetdat:latest" and "build" not in svc
        if host != "lab1":
            assert set(services) == set(agents)  # no router, recorder or collect off the router's host
    router_host = out / "lab1"
    services = read(router_host / "docker-compose.yml")
    assert set(services) == {"router", "recorder", "collect"}
    r = build_parser().parse_args(services["router"]["command"])
    assert r.listen == ["tcp/0.0.0.0:7500"] and services["router"]["ports"] == ["7500:7500"]
    assert Path(on_host(r.users, services["router"], router_host)).is_file()
    # Every agent's credentials (on their own hosts) are admitted by the router's users file.
    admitted = {line.split(":")[0] for line in (router_host / "secrets" / "users").read_text().splitlines()}
    assert users == {f"agent-{i}" for i in scn.ids} <= admitted
    acl = json.loads((router_host / "secrets" / "acl.json5").read_text())
    assert {s["id"] for s in acl["subjects"]} >= users | {"recorder"}
    rec = record.build_parser().parse_args(services["recorder"]["command"])
    assert rec.connect == ["tcp/router:7500"] and rec.agents == 5 and rec.run == run_id
    assert read_credential(Path(on_host(rec.credentials, services["recorder"], router_host))).user == "recorder"
    collect = services["collect"]
    c = build_parser().parse_args(collect["command"])
    assert c.command == "assemble" and c.dir == "/out" and c.overrides == ["run.T=8"]
    assert scenario.load(on_host(c.scenario, collect, router_host), c.overrides) == scn
    # Its agents are on other hosts: their files come over the run's session, nobody copies them.
    assert c.connect == ["tcp/router:7500"] and c.run_id == run_id and "profiles" not in collect
    assert read_credential(Path(on_host(c.credentials, collect, router_host))).user == "collector"
    assert collect["depends_on"] == {"router": {"condition": "service_healthy"}}
    assert (router_host / "scenario" / "data" / "delays.csv").is_file()


def test_one_host_for_the_papers_example_with_generated_secrets(tmp_path: Path) -> None:
    out = tmp_path / "one"
    filt = ROOT / "examples/paper-filter.toml"
    assert main(["compose", str(filt), "--out", str(out), "--run", "lab-run", "--port", "7600"]) == 0
    services = read(out / "docker-compose.yml")
    scn = scenario.load(filt)
    assert set(services) == {"router", "recorder", "collect", *(f"agent-{i}" for i in scn.ids)}
    assert secrets_of(out) == {f"agent-{i}.cred" for i in scn.ids} | {
        "users",
        "acl.json5",
        "recorder.cred",
        "collector.cred",
    }
    for i in scn.ids:
        svc = services[f"agent-{i}"]
        args = build_parser().parse_args(svc["command"])
        assert args.connect == ["tcp/router:7600"] and args.run_id == "lab-run"
        assert svc["depends_on"] == {"router": {"condition": "service_healthy"}}
        assert read_credential(Path(on_host(args.credentials, svc, out))).user == f"agent-{i}"
    # collect is up with the router: the agents wait for it, and send it their files at their end.
    assert services["collect"]["depends_on"] == {"router": {"condition": "service_healthy"}}
    assert (out / "scenario" / "paper-filter.toml").read_text() == filt.read_text()
    assert (out / "out" / "agents").is_dir()


def test_each_deployment_has_its_own_run_id(team: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ids = []
    for n in range(2):
        assert main(["compose", str(team), "--out", str(tmp_path / str(n))]) == 0
        ids.append(build_parser().parse_args(read(tmp_path / str(n) / "docker-compose.yml")["agent-10"]["command"]))
    assert ids[0].run_id != ids[1].run_id and all(a.run_id.startswith("compose-") for a in ids)
    said = capsys.readouterr().out
    owners = {(p.stat().st_uid, p.stat().st_gid) for p in (tmp_path / "0" / "secrets").iterdir()}
    if os.geteuid() == 0:  # generated as root: given to the services' unprivileged user
        assert owners == {(compose.SERVICE_UID, compose.SERVICE_UID)} and "chown" not in said
    else:  # the user is told what to chown
        assert owners == {(os.getuid(), os.getgid())} and "sudo chown -R 10001:10001 secrets out" in said


def test_a_second_compose_replaces_the_secrets_and_leaves_none_behind(team: Path, tmp_path: Path) -> None:
    out = tmp_path / "d"
    hosts = tmp_path / "hosts.toml"
    assert main(["compose", str(team), "--hosts", str(hosts), "--out", str(out)]) == 0
    old = (out / "lab2" / "secrets" / "agent-10.cred").read_text()
    moved = HOSTS.replace("lab2 = [10, 11, 12]", "lab2 = [11, 12]").replace("lab3 = [20, 21]", "lab3 = [10, 20, 21]")
    hosts.write_text(moved)
    assert main(["compose", str(team), "--hosts", str(hosts), "--out", str(out)]) == 0
    assert secrets_of(out / "lab2") == {"agent-11.cred", "agent-12.cred"}  # agent 10's moved away with it
    assert (out / "lab3" / "secrets" / "agent-10.cred").read_text() != old  # fresh passwords


ALL = "[10, 11, 12, 20, 21]"


@pytest.mark.parametrize(
    ("hosts", "needle"),
    [
        ('router = "a"\naddress = "h"\n[hosts]\na = [10, 11, 12, 20]\n', "agents 21 are on no host"),
        (f'router = "a"\naddress = "h"\n[hosts]\na = {ALL}\nb = [10]\n', "agent 10 is already on host 'a'"),
        ('router = "a"\naddress = "h"\n[hosts]\na = [10, 11, 12, 20, 21, 99]\n', "no agent with id 99"),
        (f'router = "z"\naddress = "h"\n[hosts]\na = {ALL}\n', "router: expected the name of a listed host"),
        (f'router = "a"\naddress = "h:1"\n[hosts]\na = {ALL}\n', "address:"),
        (f'router = "a"\naddress = "h"\nrouters = 1\n[hosts]\na = {ALL}\n', "unknown key 'routers'"),
        (f'router = "a"\naddress = "h"\n[hosts]\n"../x" = {ALL}\n', "a host name is letters"),
    ],
)
def test_a_bad_hosts_file_is_one_line_naming_the_field(team: Path, tmp_path: Path, hosts: str, needle: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(hosts)
    with pytest.raises(ScenarioError, match="--hosts") as info:
        compose.read_hosts(path, scenario.load(team))
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_bad_input_is_exit_2_and_writes_nothing(team: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "nothing"
    assert main(["compose", str(team), "--set", "run.dt=0", "--out", str(out)]) == 2
    assert "run.dt: must be > 0" in capsys.readouterr().err
    assert main(["compose", str(team), "--hosts", str(tmp_path / "hosts.toml"), "--one-shot-secrets",
                 "--out", str(out)]) == 2  # fmt: skip
    assert "one host only" in capsys.readouterr().err
    assert not out.exists()


def test_a_file_named_outside_the_scenario_folder_is_refused(tmp_path: Path) -> None:
    (tmp_path / "delays.csv").write_text("0.001\n")
    (tmp_path / "s").mkdir()
    path = tmp_path / "s" / "team.toml"
    path.write_text(TEAM.replace("data/delays.csv", "../delays.csv"))
    with pytest.raises(ScenarioError, match="outside its folder"):
        compose.scenario_files(path)


def test_to_yaml_reads_back_as_the_document() -> None:
    doc = {"services": {"a": {"command": ["x", "on", "7447:7447", "# not a comment"], "n": 3,
                              "environment": {"K": "v: w"}, "deps": {"b": {"condition": "ok"}}}},
           "volumes": {"out": None}}  # fmt: skip
    assert parse_yaml(compose.to_yaml(doc)) == doc


def test_a_file_named_through_set_is_mounted_too(tmp_path: Path) -> None:
    # The agents get the --set items too, so a file they name must be in the folder mounted beside the scenario.
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "delays.csv").write_text("0.001\n")
    (tmp_path / "data" / "other.csv").write_text("0.002\n")
    path = tmp_path / "team.toml"
    path.write_text(TEAM)
    plain = {rel.as_posix() for _, rel in compose.scenario_files(path)}
    overridden = {
        rel.as_posix()
        for _, rel in compose.scenario_files(
            path, ["network.sensing.delay.kind=empirical", "network.sensing.delay.file=data/other.csv"]
        )
    }
    assert "data/other.csv" not in plain
    assert "data/other.csv" in overridden and "team.toml" in overridden
