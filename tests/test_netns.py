"""Separate hosts: the router in one Linux network namespace, the agents in two others, joined by veth links.

Each namespace has its own address and sees the others only through its veth
link, as machines on a network do; the run must equal the single-host lockstep
result (and so ``hetdat sim``). Needs root and iproute2, which CI has.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim.engine.batch import simulate
from sim.net.assemble import assemble
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parent.parent
FILTER = ROOT / "examples" / "paper-filter.toml"
SETS = ["run.T=0.5", "run.tail_from=0.2", "run.timeout_s=20"]

pytestmark = [
    pytest.mark.multiprocess,
    pytest.mark.skipif(
        os.geteuid() != 0 or shutil.which("ip") is None, reason="network namespaces need root and iproute2"
    ),
]


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, timeout=20)


class Hosts:
    """Three namespaces: ``r`` (the router) linked to ``a`` and ``b`` by one veth pair each."""

    def __init__(self) -> None:
        tag = secrets.token_hex(3)
        self.ns = {h: f"hd{h}-{tag}" for h in ("r", "a", "b")}
        # Test hosts' own addresses, inside namespaces made here: nothing else is ever addressed.
        self.addr = {"a": ("10.231.1.1", "10.231.1.2"), "b": ("10.231.2.1", "10.231.2.2")}
        self.made: list[str] = []

    def __enter__(self) -> Hosts:
        try:
            for name in self.ns.values():
                sh("ip", "netns", "add", name)
                self.made.append(name)
                sh("ip", "-n", name, "link", "set", "lo", "up")
            for h in ("a", "b"):
                r_if, h_if = f"vr{h}{self.ns['r'][-6:]}", f"v{h}{self.ns['r'][-6:]}"
                sh("ip", "link", "add", r_if, "netns", self.ns["r"], "type", "veth", "peer", h_if, "netns", self.ns[h])
                r_ip, h_ip = self.addr[h]
                sh("ip", "-n", self.ns["r"], "addr", "add", f"{r_ip}/24", "dev", r_if)
                sh("ip", "-n", self.ns[h], "addr", "add", f"{h_ip}/24", "dev", h_if)
                sh("ip", "-n", self.ns["r"], "link", "set", r_if, "up")
                sh("ip", "-n", self.ns[h], "link", "set", h_if, "up")
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
            self.__exit__()
            pytest.skip(f"cannot make network namespaces here: {exc}")
        return self

    def __exit__(self, *exc: object) -> None:
        for name in self.made:  # deleting a namespace removes its veth ends too
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)

    def spawn(self, host: str, args: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as fh:
            return subprocess.Popen(
                ["ip", "netns", "exec", self.ns[host], sys.executable, "-m", "sim.cli", *args],
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                cwd=ROOT,
            )

    def wait_port(self, host: str, ip: str, port: int, timeout: float = 20.0) -> None:
        probe = (
            "import socket,sys,time\n"
            f"end=time.time()+{timeout}\n"
            "while time.time()<end:\n"
            "    try:\n"
            f"        socket.create_connection(('{ip}',{port}),timeout=0.3).close(); sys.exit(0)\n"
            "    except OSError: time.sleep(0.05)\n"
            "sys.exit(1)\n"
        )
        subprocess.run(
            ["ip", "netns", "exec", self.ns[host], sys.executable, "-c", probe], check=True, timeout=timeout + 5
        )


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    for p in procs:
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)


def test_router_and_agents_on_three_hosts_equal_the_single_host_run(tmp_path):
    scn = load(FILTER, SETS)
    port = 7447
    agent_dir = tmp_path / "agents"
    agent_dir.mkdir()
    run_id = f"ns-{secrets.token_hex(3)}"
    sets = [a for s in SETS for a in ("--set", s)]
    procs: list[subprocess.Popen] = []
    with Hosts() as hosts:
        try:
            listen = [f"tcp/{hosts.addr[h][0]}:{port}" for h in ("a", "b")]
            router = hosts.spawn(
                "r", ["router", *[a for ep in listen for a in ("--listen", ep)]], tmp_path / "router.log"
            )
            procs.append(router)
            for h in ("a", "b"):
                hosts.wait_port(h, hosts.addr[h][0], port)
            for n, i in enumerate(scn.ids):
                h = "a" if n % 2 == 0 else "b"
                args = ["agent", str(FILTER), *sets, "--id", str(i), "--run", run_id, "--out", str(agent_dir)]
                args += ["--connect", f"tcp/{hosts.addr[h][0]}:{port}"]
                procs.append(hosts.spawn(h, args, tmp_path / f"agent-{i}.log"))
            deadline = time.monotonic() + 90
            for p in procs[1:]:
                p.wait(timeout=max(1.0, deadline - time.monotonic()))
            codes = [p.returncode for p in procs[1:]]
            logs = {f.name: f.read_text(errors="replace")[-800:] for f in tmp_path.glob("*.log")}
            assert codes == [0] * len(scn.ids), (codes, logs)
        finally:
            stop(procs)
    res, _ = assemble(scn, agent_dir, 0.0)
    ref = simulate(scn)
    assert res.complete
    assert np.nanmax(np.abs(res.x - ref.x)) <= 1e-9
    assert np.array_equal(res.x, ref.x, equal_nan=True)  # measured: bit for bit
