"""A three-host ``hetdat compose`` deployment run as local processes: its collected run equals ``hetdat sim``.

No docker here: every generated host's services are started as processes, each host in its own
folder, with the command lines, entrypoints and environments its ``docker-compose.yml`` holds
(read with the YAML subset parser of ``tests/test_compose.py``); ``/scenario``, ``/secrets`` and
``/out`` are the host's folders (its bind mounts) and the router's address is ``127.0.0.1`` on a
free port. The router's host runs no agent, so every agent file in its ``out/agents/`` came over the
run's own Zenoh session: nothing is copied between the folders.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim.cli import main
from sim.engine.batch import simulate
from sim.net.assemble import assemble
from sim.net.ports import free_port
from sim.scenario.model import load
from tests.equivalence import STATES, max_state_diff
from tests.test_compose import on_host, parse_yaml

ROOT = Path(__file__).resolve().parents[1]
TEAM = ROOT / "tests" / "data" / "arm-team.toml"
# A start window long enough for a loaded machine: the agents wait in it for the recorder and collect.
SETS = ["run.dt=2.5e-4", "run.T=0.05", "run.tail_from=0.025", "run.mode=lockstep", "run.timeout_s=60"]
ADDRESS, PORT = "10.9.8.7", 7447  # what the files say; the test's router is 127.0.0.1 on a free port
HOSTS = f"""
router = "hub"
address = "{ADDRESS}"
port = {PORT}
[hosts]
hub = []
east = [1, 2, 3, 4]
west = [5, 6, 7, 8]
"""


@pytest.fixture()
def procs() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Every process the test starts; each in its own group, killed with it at the end."""
    started: list[subprocess.Popen[bytes]] = []
    yield started
    for p in started:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


def argv_of(svc: dict[str, Any], folder: Path, port: int) -> list[str]:
    """The service's command line as this machine runs it: the image's ``hetdat`` is ``python -m sim.cli``."""
    entry = svc.get("entrypoint", ["hetdat"])
    head = {"hetdat": [sys.executable, "-m", "sim.cli"], "python": [sys.executable]}[entry[0]] + entry[1:]
    ours = f"tcp/127.0.0.1:{port}"
    swap = {f"tcp/router:{PORT}": ours, f"tcp/{ADDRESS}:{PORT}": ours, f"tcp/0.0.0.0:{PORT}": ours}
    return head + [swap.get(a, on_host(a, svc, folder)) for a in svc["command"]]


def start(procs: list[subprocess.Popen[bytes]], name: str, svc: dict[str, Any], folder: Path, port: int) -> Any:
    env = {**os.environ, **svc.get("environment", {})}
    log = open(folder / f"{name}.log", "wb")  # closed once the process has it
    try:
        p = subprocess.Popen(
            argv_of(svc, folder, port), cwd=folder, env=env, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
    finally:
        log.close()
    procs.append(p)
    return p


def wait_for(what: str, check: Any, timeout: float, logs: list[Path]) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            tails = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-1500:]}" for p in logs if p.exists())
            pytest.fail(f"{what} not within {timeout:g} s\n{tails}")
        time.sleep(0.05)


def test_three_hosts_as_local_processes_collect_the_run_that_hetdat_sim_computes(
    tmp_path: Path, procs: list[subprocess.Popen[bytes]], capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "hosts.toml").write_text(HOSTS)
    deploy = tmp_path / "deploy"
    sets = [a for s in SETS for a in ("--set", s)]
    assert main(["compose", str(TEAM), *sets, "--hosts", str(tmp_path / "hosts.toml"), "--out", str(deploy)]) == 0
    capsys.readouterr()
    port = free_port()
    hosts = {
        h: parse_yaml((deploy / h / "docker-compose.yml").read_text())["services"] for h in ("hub", "east", "west")
    }
    hub = deploy / "hub"
    logs = [deploy / h / f"{n}.log" for h, svcs in hosts.items() for n in svcs]
    # The router first (the others depend on its health); then the agents, and only once they are all
    # connected the recorder and collect (compose orders nothing among them): the agents must wait for both.
    router = start(procs, "router", hosts["hub"]["router"], hub, port)
    wait_for("the router", lambda: "listening on" in (hub / "router.log").read_text(), 30, logs)
    started = {}
    for host, services in hosts.items():
        for name, svc in services.items():
            if name.startswith("agent-"):
                started[(host, name)] = start(procs, name, svc, deploy / host, port)
    connected = lambda: (hub / "router.log").read_text().count("] connected: client") >= 8  # noqa: E731
    wait_for("the agents' sessions", connected, 120, logs)
    for name in ("recorder", "collect"):
        started[("hub", name)] = start(procs, name, hosts["hub"][name], hub, port)
    collect = started[("hub", "collect")]
    wait_for("collect", lambda: collect.poll() is not None, 240, logs)
    for (host, name), p in started.items():
        wait_for(f"{host}/{name} to end", lambda p=p: p.poll() is not None, 60, logs)
        assert p.returncode == 0, (host, name, (deploy / host / f"{name}.log").read_text()[-2000:])
    router.send_signal(signal.SIGTERM)
    router.wait(timeout=30)

    said = (hub / "collect.log").read_text()
    assert "every agent has finished or been lost: 8 collected" in said and "; lost:" not in said
    scn = load(TEAM, SETS)
    out = hub / "out"
    # Every agent's file reached the router's host (which runs none) over the run's session, byte for byte.
    assert sorted(p.name for p in (out / "agents").iterdir()) == sorted(f"agent-{i}.npz" for i in scn.ids)
    for host, ids in (("east", (1, 2, 3, 4)), ("west", (5, 6, 7, 8))):
        own = deploy / host / "out" / "agents"
        assert sorted(p.name for p in own.iterdir()) == [f"agent-{i}.npz" for i in ids]
        for i in ids:
            assert (own / f"agent-{i}.npz").read_bytes() == (out / "agents" / f"agent-{i}.npz").read_bytes()
    # The collected run is hetdat sim's, exactly.
    ref = simulate(scn)
    res, _ = assemble(scn, out / "agents", 0.0)
    assert max_state_diff(res, ref) == 0.0
    with np.load(out / "trajectory.npz") as z:
        for f in STATES:
            if getattr(ref, f) is not None:
                assert np.array_equal(z[f], getattr(ref, f), equal_nan=True), f
    summ = json.loads((out / "summary.json").read_text())
    assert summ["complete"] and summ["steps_done"] == scn.run.n_steps and not summ["metrics"]["diverged"]
    assert {p["status"] for p in summ["processes"].values()} == {"done"}
    channel = summ["faults"]["results_channel"]
    assert channel["collected"] == list(scn.ids) and channel["rejected_total"] == 0 and not channel["lost"]
    assert channel["stopped_by"] == "all-done" and json.loads((out / "collect.json").read_text()) == channel
    assert summ["assembled"]["agent_files"] == len(scn.agents)
    # The agents took step 0 only once the recorder was subscribed: it heard every position of every step.
    stats = json.loads((out / "recording" / "recorder-stats.json").read_text())
    assert stats["by_type"]["pos"] == len(scn.agents) * scn.run.n_steps
    assert not any("/results" in k for k in stats["by_key"])  # the files went to the collector only
