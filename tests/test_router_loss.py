"""Router loss: clients reconnect to a restarted router, agents name a router that is gone, runs report outages.

The fast tests run agents on the in-memory bus, whose router can be taken away
(:meth:`agents.transport.memory.MemoryBus.set_link`), and the launcher's and recorder's
bookkeeping on made-up inputs. The multiprocess ones kill a real router with
SIGKILL once every agent is stepping, and let the launcher restart it on the
same loopback port (or not): they use three agents, one of each kind, to keep
the file within about a minute and a half on two busy cores.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.node.process import Outcome
from agents.node.settings import NodeSettings
from agents.transport.memory import MemoryBus
from agents.transport.session import CLIENT_RETRY, zenoh_config
from sim.engine.batch import simulate
from sim.net.assemble import assemble, degradation, merge_router_outages
from sim.net.cmdline import node_settings
from sim.net.launch import launch
from sim.net.processes import RunHandle
from sim.net.recording import recording_block, recording_warnings
from sim.scenario.model import Scenario, load
from tests.equivalence import run_memory_nodes

ROOT = Path(__file__).resolve().parent.parent
FILTER = ROOT / "examples" / "paper-filter.toml"
ROUTER_GONE = re.compile(r"router tcp/127\.0\.0\.1:\d+ unreachable since t = -?[\d.]+ s")


def quiet(_msg: str) -> None:
    pass


def three_agents(tmp_path: Path) -> Path:
    """The paper-filter example cut to agents 1, 3 and 5 (one of each kind) on the ring 1-3-5-1."""
    head, *blocks = FILTER.read_text().split("\n[[agents]]\n")
    keep = [b for b in blocks if re.match(r"id = [135]\n", b)]
    assert len(keep) == 3
    head = re.sub(r"(?m)^edges = .*$", "edges = [[1, 3], [3, 5], [5, 1]]", head)
    head = re.sub(r"(?m)^name = .*$", 'name = "router-loss"', head)
    path = tmp_path / "three.toml"
    path.write_text("\n[[agents]]\n".join([head, *keep]))
    return path


# --------------------------------------------------------------------------- configuration
def test_a_client_keeps_retrying_its_router_and_opens_with_one_attempt() -> None:
    conf = json.loads(zenoh_config("client", ["tcp/127.0.0.1:1"]).get_json("connect"))
    assert conf["retry"] == CLIENT_RETRY
    assert 100 <= CLIENT_RETRY["period_init_ms"] <= CLIENT_RETRY["period_max_ms"] <= 500
    assert conf["timeout_ms"] == 0 and conf["exit_on_failure"] is True
    peer = json.loads(zenoh_config("peer", ["tcp/127.0.0.1:1"]).get_json("connect"))
    assert peer["retry"] != CLIENT_RETRY  # peers connect inside zenoh.open (tests/test_bench_starts.py)


# --------------------------------------------------------------------------- agents on the memory bus
def run_on_bus(scn: Scenario, settings: NodeSettings, bus: MemoryBus, during: object = None) -> dict[int, Outcome]:
    """:func:`tests.equivalence.run_memory_nodes` with ``during`` (a fault) injected while the run goes."""
    return run_memory_nodes(scn, Path(), settings, bus, timeout=60, during=during if callable(during) else None)


def wait_stepping(bus: MemoryBus, n: int) -> None:
    deadline = time.monotonic() + 20
    while sum(1 for k, _ in bus.log if k.endswith("/filter")) < n:
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_a_short_outage_is_waited_out_and_the_lockstep_run_equals_the_engine(tmp_path: Path) -> None:
    """Everything published while the router is away is lost; the resend after ``resend_s`` goes on until answered."""
    scn = load(FILTER, ["run.T=0.4", "run.tail_from=0", "run.sample_dt=0.01", "run.timeout_s=5"])
    settings = replace(node_settings(scn, "t", out_dir=str(tmp_path)), resend_s=0.05)
    bus = MemoryBus()

    def outage() -> None:
        wait_stepping(bus, 6 * 50)
        bus.set_link(False)
        time.sleep(0.4)
        bus.set_link(True)

    outcomes = run_on_bus(scn, settings, bus, outage)
    assert {o.status for o in outcomes.values()} == {"done"}
    res, extra = assemble(scn, tmp_path, 0.0)
    ref = simulate(scn)
    for field in ("x", "v", "theta_hat", "p", "q"):
        np.testing.assert_allclose(getattr(res, field), getattr(ref, field), rtol=0, atol=1e-9, err_msg=field)
    assert extra["network"]["resent"] > 0
    (o,) = extra["faults"]["router_outages"]
    assert o["agents"] == list(scn.ids) and 0.35 < o["duration_s"] < 1.0 and o["end_s"] is not None
    with np.load(tmp_path / "agent-3.npz") as z:
        assert z["router_outages"].shape == (1, 2) and np.all(np.isfinite(z["router_outages"]))


def test_without_its_router_every_agent_names_the_router_not_its_neighbours(tmp_path: Path) -> None:
    scn = load(FILTER, ["run.T=100", "run.tail_from=0", "run.timeout_s=0.5"])
    settings = replace(node_settings(scn, "t", out_dir=str(tmp_path), connect=["tcp/127.0.0.1:7447"]))
    bus = MemoryBus()

    def outage() -> None:
        wait_stepping(bus, 6 * 20)
        bus.set_link(False)

    outcomes = run_on_bus(scn, settings, bus, outage)
    for i, o in outcomes.items():
        assert o.status == "error", (i, o)
        assert ROUTER_GONE.search(o.detail), o.detail
        assert "neighbour" not in o.detail
    _, extra = assemble(scn, tmp_path, 0.0)
    (o,) = extra["faults"]["router_outages"]
    assert o["end_s"] is None and o["agents"] == list(scn.ids)


# --------------------------------------------------------------------------- the launcher's bookkeeping
def test_outages_of_different_agents_merge_into_one_per_router_death() -> None:
    def f(start: float, ivs: list[tuple[float, float]], stepped: float = 20.0) -> dict[str, object]:
        outages = np.array(ivs).reshape(-1, 2)
        return {"wall_start": start, "wall_time_s": stepped, "router_outages_origin": start, "router_outages": outages}

    files = {
        1: f(100.0, [(2.0, 4.0), (10.0, math.nan)], stepped=15.0),  # the second lasted to its end, 115
        2: f(100.5, [(1.52, 3.6)]),  # 102.02 .. 104.1: the same death, seen 20 ms later
        3: f(101.0, []),
    }
    out = merge_router_outages(files)  # type: ignore[arg-type]
    assert out == [
        {"start_s": 2.0, "end_s": 4.1, "duration_s": 2.1, "agents": [1, 2]},
        {"start_s": 10.0, "end_s": None, "duration_s": 5.0, "agents": [1]},
    ]
    assert merge_router_outages({1: {"wall_start": 1.0}}) == []  # type: ignore[dict-item]


def test_a_realtime_outage_degrades_the_run_and_a_completed_lockstep_one_does_not() -> None:
    outage = {"start_s": 1.0, "end_s": 3.5, "duration_s": 2.5, "agents": [1, 3, 5]}
    faults = {"router_outages": [outage], "router_restarts": []}
    rt = load(FILTER, ["run.mode=realtime"])
    ls = load(FILTER, [])
    degraded, notes = degradation(rt, True, faults)
    assert degraded and "from t = 1 s to 3.5 s (2.5 s)" in notes[0] and "realtime" in notes[0]
    degraded, notes = degradation(ls, True, faults)
    assert not degraded and "unaffected" in notes[0]
    assert degradation(ls, False, faults)[0]
    assert degradation(rt, True, {"router_outages": [], "router_restarts": []}) == (False, [])


def test_a_realtime_run_that_missed_its_deadlines_is_degraded_and_says_by_how_much() -> None:
    none = {"router_outages": [], "router_restarts": []}
    rt = load(FILTER, ["run.mode=realtime", "run.max_miss_fraction=0.01"])

    def agent(taken: int, missed: int, wall: float, behind: float) -> dict[str, object]:
        rate = taken / wall
        return {"steps_due": 1000, "steps_taken": taken, "missed": missed, "stepping_s": wall,
                "steps_per_s": rate, "behind_at_end_s": behind}  # fmt: skip

    per = {"1": agent(1000, 90, 1.075, 0.07), "2": agent(1000, 108, 1.098, 0.093)}
    block = {"deadline_miss_fraction": 0.099, "deadline_misses": 198, "steps": 2000, "steps_due": 2000,
             "per_agent_steps": per}  # fmt: skip
    degraded, notes = degradation(rt, True, none, block)
    assert degraded
    assert notes == [
        "realtime: 9.9 % of step deadlines missed at 1000 Hz (198 of 2000 steps taken; 2000 due in T = 100 s), "
        "more than run.max_miss_fraction = 0.01; behind its clock an agent skips no step, it runs late (every "
        "step taken, back to back, until it is on time again): the slowest, agent 2, took 1000 of its 1000 "
        "steps in 1.1 s of stepping (911 steps/s), 108 of them missed, its last step 0.093 s behind its clock: "
        "the result is degraded"
    ]
    assert degradation(rt, True, none, {**block, "deadline_miss_fraction": 0.01}) == (False, [])
    loose = load(FILTER, ["run.mode=realtime", "run.max_miss_fraction=0.2"])
    assert degradation(loose, True, none, block) == (False, [])


def test_the_recording_coverage_counts_what_the_agents_published(tmp_path: Path) -> None:
    scn = load(FILTER, ["run.T=1", "run.tail_from=0", "run.telemetry_every=100"])  # 10 samples per agent
    procs = {str(i): {"status": "done", "steps_done": 1000} for i in scn.ids}
    procs["6"] = {"status": "error", "steps_done": 450}  # published at 0, 100, ..., 400
    stats = {"run": "r", "telemetry_samples": 44, "wall_start": 1000.0, "router_outages": [[1.0, 3.0]]}
    (tmp_path / "recorder-stats.json").write_text(json.dumps(stats))
    rec = recording_block(scn, tmp_path, "r", procs, origin=1000.5)
    assert rec["expected"] == 55 and rec["samples"] == 44 and rec["coverage"] == 0.8
    assert rec["router_outages"] == [[0.5, 2.5]]
    (w,) = recording_warnings(rec)
    assert "80 %" in w and "no router from t = 0.5 to 2.5 s" in w  # the wording of an outage
    assert recording_block(scn, tmp_path, "another-run", procs, 0.0)["samples"] is None


def test_the_recorder_does_not_take_a_router_outage_for_every_agent_gone(tmp_path: Path) -> None:
    from sim.record import live as record

    now = [0.0]
    rec = record.open_recording(tmp_path / "r.rrd", live=True)
    try:
        r = record.LiveRecorder(rec, "run", expected=2, clock=lambda: now[0])
        for i in (1, 2):
            r.on_liveliness(f"hetdat/run/alive/{i}", True)
        # The router dies: both tokens go, and the link with them.
        now[0] = 1.0
        for i in (1, 2):
            r.on_liveliness(f"hetdat/run/alive/{i}", False)
        r.on_link(False)
        now[0] = 5.0
        assert not r.finished()
        r.on_link(True)  # it is back; the tokens are declared again a moment later
        now[0] = 5.05
        assert not r.finished()
        r.on_liveliness("hetdat/run/alive/1", True)
        now[0] = 7.0
        assert not r.finished()  # agent 2 has not come back, but agent 1 has
        r.on_liveliness("hetdat/run/alive/1", False)
        assert not r.finished()  # gone for less than the grace
        now[0] = 8.5
        assert r.finished()
        stats = r.stats("all-done")
        assert stats["router_outages"] == [[1.0, 5.0]] and stats["lost"] == [1, 2]
    finally:
        record.close_recording(rec)


# --------------------------------------------------------------------------- real processes


def kill_router_once_stepping(delay: float, killed: list[float]) -> object:
    """An ``on_start`` that SIGKILLs the router ``delay`` s after every agent has said it is stepping."""

    def on_start(handle: RunHandle) -> None:
        router = next(c for c in handle.children if c.name == "router")
        logs = [c.log for c in handle.children if c.name.startswith("agent-")]

        def go() -> None:
            deadline = time.monotonic() + 60
            while not all("stepping" in log.read_text(errors="replace") for log in logs):
                if time.monotonic() > deadline:
                    return
                time.sleep(0.01)
            time.sleep(delay)
            os.killpg(router.proc.pid, signal.SIGKILL)
            killed.append(time.time())

        threading.Thread(target=go, daemon=True).start()

    return on_start


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_lockstep_over_a_restarted_router_equals_the_engine(tmp_path: Path) -> None:
    path = three_agents(tmp_path)
    overrides = ["run.T=4", "run.tail_from=1", "run.timeout_s=60"]
    killed: list[float] = []
    lines: list[str] = []
    out = tmp_path / "run"
    summ = launch(path, overrides, out=out, on_start=kill_router_once_stepping(0.1, killed), log=lines.append)
    assert killed, "the router was not killed"
    assert summ["complete"], summ["processes"]
    ref = simulate(load(path, overrides))
    with np.load(out / "trajectory.npz") as z:
        assert max(float(np.max(np.abs(z[f] - getattr(ref, f)))) for f in ("x", "v", "p", "q", "theta_hat")) <= 1e-9
    faults = summ["faults"]
    (restart,) = faults["router_restarts"]
    assert restart["exit_code"] == -signal.SIGKILL and restart["restarted_s"] > restart["died_s"]
    assert any("restarting it on the same endpoint" in m for m in lines)
    (outage,) = faults["router_outages"]
    assert outage["agents"] == [1, 3, 5] and outage["end_s"] is not None
    assert summ["degraded"] is False
    # The recorder lost the router too, came back to the new one and recorded on.
    rec = summ["recording"]
    assert len(rec["router_outages"]) == 1 and rec["router_outages"][0][1] is not None
    assert rec["coverage"] >= 0.9 and rec["stopped_by"] == "all-done"


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_realtime_over_a_restarted_router_completes_degraded(tmp_path: Path) -> None:
    path = three_agents(tmp_path)
    overrides = ["run.T=6", "run.tail_from=1", "run.timeout_s=30", "run.mode=realtime"]
    killed: list[float] = []
    summ = launch(path, overrides, out=tmp_path / "run", on_start=kill_router_once_stepping(1.0, killed), log=quiet)
    assert killed and summ["complete"], summ["processes"]
    (outage,) = summ["faults"]["router_outages"]
    assert outage["agents"] == [1, 3, 5] and outage["duration_s"] > 0.1
    assert summ["degraded"] is True
    assert any("router outage from t = " in w and "realtime" in w for w in summ["warnings"])
    rec = summ["recording"]
    assert rec["router_outages"] and 0.2 < rec["coverage"] < 1.0
    assert any("the recording covers" in w for w in summ["warnings"])


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_without_a_restart_every_agent_says_its_router_is_gone(tmp_path: Path) -> None:
    path = three_agents(tmp_path)
    overrides = ["run.T=1000", "run.tail_from=0", "run.timeout_s=2"]
    killed: list[float] = []
    summ = launch(
        path,
        overrides,
        out=tmp_path / "run",
        record=False,
        on_start=kill_router_once_stepping(0.2, killed),
        log=quiet,
        router_restarts=0,
    )
    assert killed and not summ["complete"]
    for i, p in summ["processes"].items():
        assert p["status"] == "error", (i, p)
        assert ROUTER_GONE.search(p["detail"]), p["detail"]
        assert "no message from neighbour" not in p["detail"]
    (restart,) = summ["faults"]["router_restarts"]
    assert restart["restarted_s"] is None and restart["why_not"] == "restarts are off"
    (outage,) = summ["faults"]["router_outages"]
    assert outage["end_s"] is None and outage["agents"] == [1, 3, 5] and outage["duration_s"] > 1.5
    assert summ["degraded"] is True


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_a_port_squatter_is_named_when_the_router_cannot_be_restarted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The router dies and another process takes its port: the summary says the port was taken, and by whom."""
    import socket
    import sys

    from sim.net.processes import spawn, stop_children
    from sim.net.router import RouterSupervisor

    monkeypatch.setattr(RouterSupervisor, "PORT_RETRY_S", 0.5)
    said: list[str] = []
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        ep = f"tcp/127.0.0.1:{squatter.getsockname()[1]}"
        dead = spawn("router", [sys.executable, "-c", "raise SystemExit(9)"], tmp_path)
        dead.proc.wait()
        handle = RunHandle("r", tmp_path, [dead])
        sup = RouterSupervisor(dead, ep, tmp_path, [], False, 1, handle, said.append)
        deadline = time.monotonic() + 60.0
        while not (sup.events and sup.events[0]["why_not"]) and time.monotonic() < deadline:
            time.sleep(0.05)
        sup.close()
        stop_children(handle.children, 0.5)
    (event,) = sup.report(0.0)
    assert event["restarted_s"] is None and event["exit_code"] == 9
    assert event["why_not"].startswith(f"its port was taken by pid {os.getpid()} (")
    assert "stayed taken for 0.5 s after it died" in event["why_not"]
    scn = load(FILTER)
    _, notes = degradation(scn, False, {"router_restarts": [event]})
    assert any(f"not restarted: its port was taken by pid {os.getpid()}" in n for n in notes), notes
    assert any("cannot restart the router" in m and "taken by pid" in m for m in said), said
