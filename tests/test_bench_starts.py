"""``hetdat bench starts``: consecutive networked starts, each judged; the hang report; the peers' configuration."""

from __future__ import annotations

import json
import math
import re
import sys
import time
from pathlib import Path

import pytest

from agents.transport.session import PEER_RETRY, zenoh_config
from sim.bench import starts as bench_starts
from sim.bench.starts import StartWatch, innermost_frame, native_wait, rust_name
from sim.bench.starts import bench_starts as run_starts
from sim.cli import main as cli_main
from sim.net.processes import spawn, stop_children

# A py-spy dump of an agent hung in its first subscription (taken by this tool on zenoh 1.10.2), cut down.
HUNG = "\n".join(
    [
        "Process 15879: python3 -m sim.cli agent examples/paper-filter.toml --id 6 --mode peer",
        "Python v3.11.7 (/usr/bin/python3.11)",
        "",
        'Thread 15879 (idle): "MainThread"',
        "    syscall (libc.so.6)",
        "    _RNvMNtNtNtNtCs2AWtUsOyxgP_3std3sys4sync5mutex5futexNtB2_5Mutex14lock_contended (zenoh/zenoh.abi3.so)",
        "    _RNvXs9_NtNtNtNtCs29hzpuHqfp1_5zenoh3net7routing10dispatcher4faceNtB5_4FaceNtNtBb_10primitives"
        "10Primitives12send_declare (zenoh/zenoh.abi3.so)",
        "    ZenohTransport.subscribe (agents/transport.py:650)",
        "    Node._subscribe (agents/node.py:526)",
        "    Node.run (agents/node.py:416)",
        'Thread 16018 (idle): "hetdat-transport-watchdog"',
        "    Event.wait (threading.py:629)",
        "    ZenohTransport._watch (agents/transport.py:700)",
    ]
)
WAITING = """Thread 15874 (idle): "MainThread"
    syscall (libc.so.6)
    ZenohInbox.recv (agents/transport.py:580)
    Node._wait (agents/node.py:489)
    Node._barrier (agents/node.py:559)
"""


def test_a_dump_names_where_the_main_thread_hangs() -> None:
    assert innermost_frame(HUNG) == "ZenohTransport.subscribe (transport.py:650)"
    assert native_wait(HUNG) == "Mutex::lock_contended <- Primitives::send_declare"
    assert rust_name("not_mangled") == "not_mangled"
    assert not bench_starts.waiting_in_barrier(HUNG)
    assert bench_starts.waiting_in_barrier(WAITING)
    fh = 'Current thread 0x00007f (most recent call first):\n  File "/x/hang.py", line 4 in stuck\n\n'
    assert innermost_frame(fh) == "stuck (hang.py:4)"


def test_a_process_that_never_comes_up_is_named_with_its_stack(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_process_left_behind: None
) -> None:
    """No py-spy, no gdb: faulthandler on SIGABRT says where the process was (and ends it)."""
    monkeypatch.setattr(bench_starts.shutil, "which", lambda name: None)
    script = tmp_path / "hang.py"
    script.write_text("import time\n\n\ndef stuck():\n    time.sleep(60)\n\n\nstuck()\n")
    up = tmp_path / "up.py"
    up.write_text("import sys, time\nprint('agent 2: all 2 agents up; stepping', file=sys.stderr)\ntime.sleep(60)\n")
    kids = [
        spawn("agent-1", [sys.executable, str(script)], tmp_path, {"PYTHONFAULTHANDLER": "1"}),
        spawn("agent-2", [sys.executable, str(up)], tmp_path),
    ]
    watch = StartWatch(bench_starts._UP, hang_after=1.0, dump=True)
    try:
        watch.follow(kids)
        time.sleep(1.5)
        watch.close()
    finally:
        stop_children(kids, 1.0)
    assert watch.not_up == ["agent-1"] and watch.hung == ["agent-1"]
    assert watch.where["agent-1"].startswith("hung: stuck (hang.py:5)")
    assert "Fatal Python error" in (tmp_path / "agent-1.stack.txt").read_text()


def test_peers_connect_inside_open_and_gossip_nothing() -> None:
    """The configuration that keeps zenoh 1.10's peers out of their start-up deadlock (agents/transport.py)."""
    conf = zenoh_config("peer", ["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"])
    connect = json.loads(conf.get_json("connect"))
    assert connect["exit_on_failure"] is True and connect["timeout_ms"] > 0
    assert connect["retry"] == PEER_RETRY
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    client = zenoh_config("client", ["tcp/127.0.0.1:1"])
    assert json.loads(client.get_json("scouting/gossip/enabled")) is not False  # clients: zenoh's default


def test_bad_arguments_are_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["bench", "starts", "--runs", "0"]) == 2
    assert "--runs: must be >= 1" in capsys.readouterr().err
    assert cli_main(["bench", "starts", "--scenario", "/nonexistent.toml"]) == 2


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_two_peer_to_peer_starts_come_up_and_say_how_fast(tmp_path: Path) -> None:
    lines: list[str] = []
    res = run_starts(runs=2, topology="peer", T=0.2, out=tmp_path, log=lines.append)
    assert res["runs"] == 2 and res["failed"] == 0, res["starts"]
    assert res["came_up_first"] + res["failed_first"] == 2
    assert res["zenoh"] != "unknown"
    for s in res["starts"]:
        att = s.get("retry", s["first"])
        assert att["came_up"] and att["complete"]
        assert 0 < att["barrier_s"] < att["wall_s"]
    assert not res["failed_folders"] and not list(tmp_path.glob("start-*"))  # folders of good starts go
    assert all(re.match(r"\[\d/2\] up, barrier \d", line) or "retried: up" in line for line in lines)
    b = res["barrier_s"]
    assert b["median"] is None or (math.isfinite(b["median"]) and b["median"] <= b["max"])


def test_free_ports_are_distinct_within_a_run() -> None:
    from sim.net.ports import free_ports

    for _ in range(200):  # one free_port() after another drew a duplicate among six in 2 of 3,000 tries
        ports = free_ports(6)
        assert len(set(ports)) == 6 and all(1024 < p < 65536 for p in ports)
