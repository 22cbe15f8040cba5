"""The launcher's pure parts: endpoints, run ids, settings, assembling a run from the agents' files."""

from __future__ import annotations

import argparse
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agents.transport.session import zenoh_config
from sim.engine.batch import simulate
from sim.net.assemble import assemble, sample_times
from sim.net.cmdline import node_settings
from sim.net.commands import agent_command
from sim.net.options import check_run_id
from sim.net.ports import resolve_endpoint
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_port_zero_is_replaced_by_a_free_port() -> None:
    ep = resolve_endpoint("tcp/127.0.0.1:0")
    port = int(ep.rsplit(":", 1)[1])
    assert ep.startswith("tcp/127.0.0.1:") and 0 < port < 65536
    assert resolve_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    with pytest.raises(ScenarioError, match="expected an endpoint"):
        resolve_endpoint("127.0.0.1:7447")


@pytest.mark.parametrize("bad", ["", "a/b", "x*", "run id"])
def test_run_ids_are_one_key_chunk(bad: str) -> None:
    with pytest.raises(ScenarioError, match="--run-id"):
        check_run_id(bad)
    assert check_run_id("run-1.a_b") == "run-1.a_b"


@pytest.mark.parametrize("T", ["1.0", "1.05", "0.0123"])
def test_sample_times_are_the_engines(T: str) -> None:
    scn = load(EXAMPLES / "paper-filter.toml", [f"run.T={T}", "run.tail_from=0", "run.sample_dt=0.01"])
    np.testing.assert_array_equal(sample_times(scn), simulate(scn).t)


def test_settings_come_from_the_scenario() -> None:
    scn = load(EXAMPLES / "paper-filter.toml", ["run.mode=realtime", "run.timeout_s=3", "run.telemetry_every=7"])
    s = node_settings(scn, "r1", "/tmp/x", ["tcp/127.0.0.1:1"], [], "client")
    assert (s.time_mode, s.timeout_s, s.telemetry_every, s.all_ids) == ("realtime", 3.0, 7, scn.ids)
    assert s.n_steps == scn.run.n_steps and s.sample_every == scn.run.sample_every
    assert s.agent_file(4) == Path("/tmp/x/agent-4.npz")


def test_zenoh_config_is_explicit_and_quiet() -> None:
    conf = zenoh_config("peer", ["tcp/127.0.0.1:1"], [])
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/delay")) == 0  # open at once: nothing to scout
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True


def test_router_config_asks_for_the_agents_low_latency_links() -> None:
    from router.server import router_config

    conf = router_config(["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/delay")) == 0


def test_a_run_with_no_agent_files_is_incomplete_and_nan(tmp_path: Path) -> None:
    scn = load(EXAMPLES / "paper.toml", ["run.T=1", "run.tail_from=0"])
    res, extra = assemble(scn, tmp_path, 1.0)
    assert not res.complete and res.steps_done == 0
    assert np.isnan(res.x).all() and res.p is None
    assert {p["status"] for p in extra["processes"].values()} == {"missing"}
    assert extra["network"]["messages_sent"] == 0 and extra["network"]["latency_s"]["p50"] is None


def test_agent_command_names_an_unknown_id() -> None:
    args = argparse.Namespace(
        scenario=str(EXAMPLES / "paper.toml"),
        overrides=[],
        id=9,
        connect=None,
        listen=None,
        mode="client",
        run_id="r",
        out=None,
    )
    with pytest.raises(ScenarioError, match="no agent 9"):
        agent_command(args)


def test_spawn_env_defaults_yield_to_the_callers_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from sim.net.processes import ONE_WORKER_ENV, ONE_WORKER_ZENOH_RUNTIME, spawn

    cmd = [sys.executable, "-c", "import os; print(os.environ.get('ZENOH_RUNTIME'))"]
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    defaults = ONE_WORKER_ENV
    for name, env, want in (("a", defaults, ONE_WORKER_ZENOH_RUNTIME), ("b", None, "None")):
        child = spawn(name, cmd, tmp_path, env)
        assert child.proc.wait(timeout=30) == 0
        assert child.log.read_text().strip() == want
    monkeypatch.setenv("ZENOH_RUNTIME", "(rx: (worker_threads: 2))")
    child = spawn("c", cmd, tmp_path, defaults)
    assert child.proc.wait(timeout=30) == 0
    assert child.log.read_text().strip() == "(rx: (worker_threads: 2))"


@pytest.fixture
def taken_port() -> Iterator[int]:
    """A loopback port some other process listens on (as another run's router would)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield int(s.getsockname()[1])


@pytest.mark.multiprocess
def test_a_taken_router_port_is_one_line_and_exit_2(
    tmp_path: Path, taken_port: int, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim.cli import main

    ep = f"tcp/127.0.0.1:{taken_port}"
    argv = ["run", str(EXAMPLES / "paper-filter.toml"), "--set", "run.T=0.1", "--set", "run.tail_from=0"]
    rc = main([*argv, "--out", str(tmp_path), "--router-listen", ep, "--no-record", "--json"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(lines) == 1 and lines[0].startswith(f"hetdat run: --router-listen {ep}: the port is taken"), lines
    assert not list((tmp_path / "agents").glob("*.npz"))  # no agent was started to join someone else's router
    assert not list(tmp_path.iterdir())  # nothing of the refused run is left: no run.json, logs, agents or secrets


@pytest.mark.multiprocess
def test_port_zero_takes_another_port_when_the_chosen_one_is_taken(
    tmp_path: Path, taken_port: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sim.net.ports as ports_mod
    from sim.net.processes import stop_children
    from sim.net.router import start_router

    real = ports_mod.free_port
    first = iter([taken_port])  # the free port it picks is taken by the time the router binds it
    monkeypatch.setattr(ports_mod, "free_port", lambda host="127.0.0.1": next(first, None) or real(host))
    router, ep = start_router("tcp/127.0.0.1:0", tmp_path)
    try:
        assert router.alive and ep != f"tcp/127.0.0.1:{taken_port}"
        assert f"listening on {ep}" in router.log.read_text()
    finally:
        stop_children([router], 1.0)


def test_security_flags_reach_the_agents_settings(tmp_path: Path) -> None:
    from sim.cli import build_parser
    from sim.net.commands import security_of as _security_of
    from sim.net.credentials import write_secrets

    sec = write_secrets(load(EXAMPLES / "paper-filter.toml"), "r", tmp_path / "s", tls=False)
    args = build_parser().parse_args(["agent", "x.toml", "--id", "2", *sec.args("agent-2", admits=True)])
    security = _security_of(args)
    assert security is not None and security.user == "agent-2" and security.users_file == str(sec.users)
    conf = zenoh_config("peer", [], ["tcp/127.0.0.1:1"], security=security)
    auth = json.loads(conf.get_json("transport/auth/usrpwd"))
    assert auth["user"] == "agent-2" and auth["password"] == security.password
    assert auth["dictionary_file"] == str(sec.users)
    assert _security_of(build_parser().parse_args(["agent", "x.toml", "--id", "2"])) is None
    with pytest.raises(ScenarioError, match="go together"):
        _security_of(build_parser().parse_args(["agent", "x.toml", "--id", "2", "--tls-ca", str(sec.users)]))


def test_router_config_takes_the_users_file_the_acl_and_certificates(tmp_path: Path) -> None:
    from router.security import SecurityError
    from router.server import router_config, router_security
    from sim.cli import build_parser
    from sim.net.credentials import write_secrets

    sec = write_secrets(load(EXAMPLES / "paper-filter.toml"), "r", tmp_path / "s", tls=True)
    args = build_parser().parse_args(["router", *sec.router_args()])
    security, acl = router_security(args)
    conf = router_config(["tls/127.0.0.1:7447"], None, security, acl)
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(sec.users)
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["listen_certificate"].endswith("router.pem")
    assert tls["root_ca_certificate"].endswith("ca.pem")
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True  # as fast as a plain router
    with pytest.raises(SecurityError, match="--acl needs --users"):
        router_security(build_parser().parse_args(["router", "--acl", str(sec.acl)]))
    assert router_security(build_parser().parse_args(["router"])) == (None, None)


def test_the_holder_of_a_taken_port_is_named(taken_port: int) -> None:
    from sim.net.ports import free_port, port_holder

    holder = port_holder(taken_port)
    assert holder is not None and holder.startswith(f"pid {os.getpid()} (")
    assert port_holder(free_port()) is None  # nobody listens there
