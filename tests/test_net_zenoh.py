"""Every agent its own process over Zenoh: router, agents, recorder, launcher, signals (marked multiprocess).

Short runs (T = 1-2 s at dt = 1e-3) keep the suite well under a minute on two
cores, except the realtime run, which lasts its 20 s of wall time by design.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import psutil
import pytest

from sim.engine.batch import simulate
from sim.net.launch import launch
from sim.net.ports import free_port
from sim.net.processes import ONE_WORKER_ZENOH_RUNTIME, RunHandle, wait_listening
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
FILTER = ROOT / "examples" / "paper-filter.toml"
SHORT = ["run.T=2", "run.tail_from=1", "run.timeout_s=20"]

pytestmark = [pytest.mark.multiprocess, pytest.mark.usefixtures("no_process_left_behind")]


def quiet(_msg: str) -> None:
    pass


def zenoh_runtimes(into: dict[str, str | None], monkeypatch: pytest.MonkeyPatch) -> Callable[[RunHandle], None]:
    """An ``on_start`` hook noting the ``ZENOH_RUNTIME`` the launcher gave each child (None: unset), by child name.

    The environment passed to ``Popen`` is recorded by pid: a child's ``/proc/PID/environ``
    is its parent's until it has exec'd, so it cannot be read at once.
    """
    given: dict[int, dict[str, str] | None] = {}

    class Recorded(subprocess.Popen):
        def __init__(self, *args: object, env: dict[str, str] | None = None, **kwargs: object) -> None:
            super().__init__(*args, env=env, **kwargs)  # type: ignore[call-overload]
            given[self.pid] = env

    monkeypatch.setattr(subprocess, "Popen", Recorded)  # sim.net.processes.spawn calls subprocess.Popen

    def on_start(handle: RunHandle) -> None:
        for c in handle.children:
            env = given[c.proc.pid]
            into[c.name] = (os.environ if env is None else env).get("ZENOH_RUNTIME")

    return on_start


def max_abs_diff(out: Path, ref: object, fields: tuple[str, ...]) -> float:
    with np.load(out / "trajectory.npz") as z:
        return max(float(np.max(np.abs(z[f] - getattr(ref, f)))) for f in fields)


@pytest.mark.parametrize(
    ("path", "sets", "channel", "other"),
    [(PAPER, ["algorithm.mode=robust"], "pos", "filter"), (FILTER, [], "filter", "pos")],
    ids=["alg1-robust", "alg2-robust"],
)
def test_lockstep_over_the_router_reproduces_the_engine(
    tmp_path: Path, path: Path, sets: list[str], channel: str, other: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Router, six agents (two of each kind) and the recorder; the trajectories equal ``hetdat sim`` to 1e-9."""
    overrides = [*sets, *SHORT]
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    runtimes: dict[str, str | None] = {}
    summ = launch(
        path,
        overrides,
        out=tmp_path,
        topology="router",
        record=True,
        log=quiet,
        on_start=zenoh_runtimes(runtimes, monkeypatch),
    )
    # Router, agents and recorder each run zenoh on one worker thread (sim.net.processes.ONE_WORKER_ZENOH_RUNTIME).
    assert set(runtimes) == {"router", "recorder", *(f"agent-{i}" for i in range(1, 7))}
    assert set(runtimes.values()) == {ONE_WORKER_ZENOH_RUNTIME}
    scn = load(path, overrides)
    ref = simulate(scn)
    assert summ["complete"] and summ["steps_done"] == scn.run.n_steps
    assert {p["status"] for p in summ["processes"].values()} == {"done"}
    fields = ("x", "v", "theta_hat") + (("p", "q") if scn.algorithm == 2 else ())
    assert max_abs_diff(tmp_path, ref, fields) <= 1e-9
    net = summ["network"]
    n_edges = sum(len(a.neighbours) for a in scn.agents)
    assert net["messages_received"] == n_edges * scn.run.n_steps
    assert net["messages_dropped"] == net["malformed"] == 0
    assert net["topology"] == "router" and net["mode"] == "lockstep"
    assert set(net["latency_s"]) == {"p50", "p99", "max"}
    # On the wire, as the recorder (subscribed to hetdat/<run>/**) saw it: each algorithm its own channel only.
    stats = json.loads((tmp_path / "recorder-stats.json").read_text())
    assert stats["by_type"].get(channel) == len(scn.agents) * scn.run.n_steps
    assert other not in stats["by_type"]
    assert not any(k.endswith(f"/{other}") for k in stats["by_key"])
    assert (tmp_path / "recording.rrd").stat().st_size > 0
    for name in ("summary.json", "trajectory.npz", "trajectories.png"):
        assert (tmp_path / name).exists()


def test_lockstep_peer_to_peer_reproduces_the_engine(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    overrides = ["run.T=1", "run.tail_from=0.5", "run.timeout_s=20"]
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    runtimes: dict[str, str | None] = {}
    summ = launch(
        FILTER,
        overrides,
        out=tmp_path,
        topology="peer",
        record=False,
        log=quiet,
        on_start=zenoh_runtimes(runtimes, monkeypatch),
    )
    # Peers too run zenoh on one worker (sim.net.processes.ONE_WORKER_ZENOH_RUNTIME).
    assert set(runtimes) == {f"agent-{i}" for i in range(1, 7)}
    assert set(runtimes.values()) == {ONE_WORKER_ZENOH_RUNTIME}
    ref = simulate(load(FILTER, overrides))
    assert summ["complete"]
    assert summ["network"]["topology"] == "peer"
    assert max_abs_diff(tmp_path, ref, ("x", "v", "p", "q", "theta_hat")) <= 1e-9


def test_a_killed_agent_is_named_by_every_agent_and_the_run_ends(tmp_path: Path) -> None:
    """With ``run.on_agent_loss = "stop"`` a SIGKILLed agent stops the others at once, each naming it.

    (With the default, ``continue``, they go on without it: ``tests/test_agent_loss.py``.)
    """
    overrides = ["run.T=1000", "run.tail_from=0", "run.timeout_s=4", "run.on_agent_loss=stop"]

    def kill_agent_4(handle: RunHandle) -> None:
        victim = next(c for c in handle.children if c.name == "agent-4")

        # Once every agent is stepping (a fixed delay raced the 1.5 s start barrier on a loaded machine).
        def kill_when_stepping() -> None:
            deadline = time.monotonic() + 60
            while not _stepping(handle.out) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
            os.killpg(victim.proc.pid, signal.SIGKILL)

        threading.Thread(target=kill_when_stepping, daemon=True).start()

    summ = launch(FILTER, overrides, out=tmp_path, record=False, on_start=kill_agent_4, log=quiet)
    procs = summ["processes"]
    assert not summ["complete"]
    # Its file: the parts it flushed ("lost"), or none if it was killed before its first flush.
    assert procs["4"]["status"] in ("lost", "missing") and procs["4"]["exit_code"] == -signal.SIGKILL
    for i in ("1", "2", "3", "5", "6"):
        assert procs[i]["status"] == "error"
        assert "agent 4 lost at step" in procs[i]["detail"], procs[i]["detail"]
    assert summ["steps_done"] > 0
    (entry,) = summ["faults"]["agents_lost"]
    # The first to notice stops with an error; the others may stop on its error before they notice themselves.
    assert entry["id"] == 4 and entry["noticed_by"] and set(entry["noticed_by"]) <= {1, 2, 3, 5, 6}


def test_sigterm_to_the_launcher_stops_every_child_and_writes_an_incomplete_run(tmp_path: Path) -> None:
    cmd = [
        sys.executable,
        "-m",
        "sim.cli",
        "run",
        str(FILTER),
        "--set",
        "run.T=1000",
        "--set",
        "run.tail_from=0",
        "--out",
        str(tmp_path),
        "--no-record",
    ]
    launcher = subprocess.Popen(
        cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 60
        while len(list((tmp_path / "logs").glob("agent-*.log"))) < 6 or not _stepping(tmp_path):
            assert launcher.poll() is None, launcher.communicate()
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.2)
        tree = psutil.Process(launcher.pid).children(recursive=True)
        assert len(tree) >= 7  # router and six agents
        launcher.send_signal(signal.SIGTERM)
        out, err = launcher.communicate(timeout=30)
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
            launcher.wait()
    assert launcher.returncode == 130, err
    assert not [p for p in tree if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["complete"] is False
    assert summ["steps_done"] > 0
    assert {p["status"] for p in summ["processes"].values()} == {"stopped"}
    with np.load(tmp_path / "trajectory.npz") as z:
        assert np.isfinite(z["x"][0]).all()


def test_children_die_with_a_killed_launcher(tmp_path: Path) -> None:
    # SIGKILL cannot be caught: only the children's parent-death signal (PR_SET_PDEATHSIG) ends them.
    cmd = [
        sys.executable,
        "-m",
        "sim.cli",
        "run",
        str(FILTER),
        "--set",
        "run.T=1000",
        "--set",
        "run.tail_from=0",
        "--out",
        str(tmp_path),
        "--no-record",
    ]
    launcher = subprocess.Popen(
        cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    tree: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 60
        while not _stepping(tmp_path):
            assert launcher.poll() is None, "the launcher exited early"
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.2)
        tree = psutil.Process(launcher.pid).children(recursive=True)
        assert len(tree) >= 7  # router and six agents
        launcher.kill()
        launcher.wait()
        gone, alive = psutil.wait_procs(tree, timeout=10)
        assert not alive, [(p.pid, _cmdline(p), _stack(p)) for p in alive]
    finally:
        for p in tree:
            if p.is_running():
                p.kill()


def _cmdline(p: psutil.Process) -> str:
    try:
        return " ".join(p.cmdline()[2:5])
    except psutil.Error:
        return "?"


def _stack(p: psutil.Process) -> str:
    """A survivor's Python stack (py-spy, if installed), so a failure says where it hung."""
    spy = Path(sys.executable).with_name("py-spy")
    if not spy.exists():
        return ""
    out = subprocess.run([str(spy), "dump", "-p", str(p.pid)], capture_output=True, text=True, timeout=20)
    return out.stdout[-1500:]


def _stepping(out: Path) -> bool:
    """Whether all six agents have passed the start barrier (each says so on its log)."""
    logs = list((out / "logs").glob("agent-*.log"))
    return len(logs) == 6 and all("agents up; stepping" in log.read_text() for log in logs)


_THREADS_UNDER_ONE_WORKER = """
import json, os, sys, time, zenoh
def conf(mode, key, ep):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5(key, json.dumps([ep]))
    return c
ep = sys.argv[1]
with zenoh.open(conf("router", "listen/endpoints", ep)) as r, zenoh.open(conf("client", "connect/endpoints", ep)) as c:
    sub = r.declare_subscriber("t/k", zenoh.handlers.FifoChannel(8))
    time.sleep(0.3)
    c.put("t/k", b"x")
    assert sub.recv().payload.to_bytes() == b"x"
    names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
    print(json.dumps(names))
"""


def test_the_one_worker_zenoh_runtime_parses_and_hands_every_pool_to_one(tmp_path: Path) -> None:
    """A router and a client session exchange a message with every zenoh pool handed over to one worker.

    zenoh panics at the first session on a ZENOH_RUNTIME it cannot parse, so a
    typo would stop every process of every run.
    """
    env = {**os.environ, "ZENOH_RUNTIME": ONE_WORKER_ZENOH_RUNTIME}
    ep = f"tcp/127.0.0.1:{free_port()}"
    done = subprocess.run(
        [sys.executable, "-c", _THREADS_UNDER_ONE_WORKER, ep], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr[-2000:]
    names = json.loads(done.stdout.strip().splitlines()[-1])
    # The app pool's worker, and the threads tokio starts for its blocking sections (also named app-N).
    pools = {n.split("-")[0] for n in names if n.split("-")[0] in {"app", "rx", "tx", "acc", "net"}}
    assert pools == {"app"}, names


def test_router_command_logs_sessions_and_stops_on_sigterm(tmp_path: Path) -> None:
    import zenoh

    from agents.transport.session import zenoh_config
    from sim.net.processes import Child

    ep = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "router", "--listen", ep],
            cwd=ROOT,
            start_new_session=True,
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_listening(ep, Child("router", proc, log), timeout=20)
        deadline = time.monotonic() + 10
        while "listening on" not in log.read_text():  # printed once it logs sessions
            assert time.monotonic() < deadline
            time.sleep(0.02)
        with zenoh.open(zenoh_config("client", [ep])) as session:
            zid = str(session.info.zid())
            deadline = time.monotonic() + 10
            while f"connected: client {zid}" not in log.read_text():
                assert time.monotonic() < deadline
                time.sleep(0.05)
        deadline = time.monotonic() + 10
        while f"disconnected: client {zid}" not in log.read_text():
            assert time.monotonic() < deadline
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert "stopping" in log.read_text()


def test_a_router_whose_close_hangs_still_exits_after_the_grace(tmp_path: Path) -> None:
    # zenoh 1.10's session close hung in about one stop in ten when every client went at once (a SIGKILLed
    # launcher): the router must end anyway. Here the close never returns at all.
    hang = """
import sys, threading
import router.server as rs
def serve(conf, stop, log=None):
    print("serving", file=sys.stderr, flush=True)
    stop.wait()
    print(rs.LISTENING, "no more: closing", file=sys.stderr, flush=True)
    threading.Event().wait()  # a close that never returns
rs.serve = serve
from sim.cli import main
sys.exit(main(["router", "--listen", sys.argv[1]]))
"""
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-c", hang, ep], cwd=ROOT, start_new_session=True, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stderr is not None
        assert proc.stderr.readline().strip() == "serving"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        took = time.monotonic() - t0
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
    from agents.transport.closing import CLOSE_GRACE_S

    assert took >= CLOSE_GRACE_S, took
    assert f"hetdat router: the Zenoh session did not close within {CLOSE_GRACE_S:g} s; exiting" in err


def test_an_agent_whose_close_hangs_exits_with_its_outcome_after_the_grace(tmp_path: Path) -> None:
    # The agent's file is written before the close: a close that hangs must not keep the process.
    hang = """
import sys, threading
from pathlib import Path
import agents.node.process as nm
import agents.transport.zenoh_transport as tr
tr.ZenohTransport.close = lambda self: threading.Event().wait()
nm.Node.run = lambda self: nm.Outcome("stopped", 3, "", None)
from sim.net.cmdline import node_settings
from sim.scenario.model import load
scn = load(Path(sys.argv[1]))
print("opening", file=sys.stderr, flush=True)
sys.exit(nm.main(scn.agent(1), node_settings(scn, "t", connect=[sys.argv[2]])))
"""
    ep = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    with open(log, "wb") as fh:
        router = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "router", "--listen", ep], cwd=ROOT, start_new_session=True, stderr=fh
        )
    try:
        from sim.net.processes import Child

        wait_listening(ep, Child("router", router, log), timeout=20)
        t0 = time.monotonic()
        res = subprocess.run(
            [sys.executable, "-c", hang, str(FILTER), ep], cwd=ROOT, capture_output=True, text=True, timeout=30
        )
        took = time.monotonic() - t0
    finally:
        os.killpg(router.pid, signal.SIGKILL)
        router.wait()
    from agents.node.process import Outcome
    from agents.transport.closing import CLOSE_GRACE_S

    assert res.returncode == Outcome("stopped", 3, "", None).exit_code == 130, res.stderr
    assert "agent 1: the Zenoh session did not close within" in res.stderr
    assert took >= CLOSE_GRACE_S


def test_router_command_rejects_a_bad_endpoint(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "sim.cli", "router", "--listen", "tcp/127.0.0.1:notaport"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert res.returncode == 2
    assert res.stderr.startswith("hetdat router: ") and len(res.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_realtime_run_of_the_paper_filter_example_tracks_the_average(tmp_path: Path) -> None:
    """20 s at 1 kHz per agent, zero-order hold over the router.

    The bound: the in-process run's tail (t >= 12 s) tracking error is 0.06. In
    realtime every agent uses neighbour data 1-6 ms old (p50-p99 on this
    machine), so the two ends of an edge evaluate its edge-wise term from values
    of different ages and the terms no longer cancel: the team's mean picks up a
    bias of order |sum_i coupling_i| / (N kappa), measured at 0.3-0.4. We assert
    a tail tracking error below 1.0, 6 % of the size of the average of the
    references (about 17.5), a margin for a busier machine; an untracked average
    would be off by the reference's own swing, tens of units.
    """
    overrides = ["run.T=20", "run.tail_from=12", "run.mode=realtime"]
    summ = launch(FILTER, overrides, out=tmp_path, record=False, log=quiet)
    assert summ["complete"]
    m = summ["metrics"]
    assert not m["diverged"]
    rt = summ["realtime"]
    assert rt["steps"] == 6 * 20_000
    assert rt["data_age_s"]["p50"] > 0 and rt["step_lateness_s"]["max"] is not None
    assert summ["network"]["mode"] == "realtime"
    # Whether this machine held 1 kHz is its business; that the summary says so is ours. A run that
    # missed more than run.max_miss_fraction of its deadlines is degraded and names the figure; one
    # that did not must track the average within the bound above.
    missed = rt["deadline_miss_fraction"] > 0.01
    assert summ["degraded"] is missed
    named = [w for w in summ["warnings"] if "of step deadlines missed" in w]
    assert bool(named) is missed
    if missed:
        assert f"{100 * rt['deadline_miss_fraction']:.1f} %" in named[0]
    else:
        assert m["tracking_error_max_tail"] < 1.0


@pytest.mark.parametrize("topology", ["router", "peer"])
def test_the_bare_message_pattern_benchmark_runs_and_leaves_nothing(tmp_path: Path, topology: str) -> None:
    from sim.bench.net import pattern_rate

    before = {p.pid for p in psutil.Process().children(recursive=True)}
    rate = pattern_rate(3, topology, 300, tmp_path)
    assert rate > 0
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before and p.is_running()]
    assert not left, left


@pytest.mark.parametrize(("mode", "lowlatency"), [("lockstep", True), ("realtime", False)])
def test_agents_ask_for_low_latency_links_in_lockstep_only(mode: str, lowlatency: bool) -> None:
    # Realtime agents missed several times fewer deadlines over the ordinary, batching transport.
    from agents.node.process import agent_zenoh_config
    from sim.net.cmdline import node_settings

    scn = load(FILTER, [f"run.mode={mode}"])
    conf = agent_zenoh_config(node_settings(scn, "t", connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is lowlatency


def test_a_blocking_recv_still_times_out_after_the_watchdog_went_idle() -> None:
    # The watchdog that ends a blocking recv sleeps after a second with nothing armed; an arm must wake it.
    import zenoh

    from agents.transport.session import zenoh_config
    from agents.transport.zenoh_transport import IDLE_TICKS, WATCH_PERIOD, ZenohTransport

    with zenoh.open(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{free_port()}"])) as session:
        tr = ZenohTransport(session)
        try:
            box = tr.subscribe("hetdat/t/agent/1/filter")
            took: list[float] = []

            def waits() -> None:
                for pause in (0.0, IDLE_TICKS * WATCH_PERIOD + 0.5, 0.0):
                    time.sleep(pause)
                    t0 = time.monotonic()
                    assert box.recv(0.1) is None
                    took.append(time.monotonic() - t0)

            th = threading.Thread(target=waits, daemon=True)
            th.start()
            th.join(timeout=30)
            # each recv ended on its own timeout (None, never before it): the watchdog woke for every one
            assert not th.is_alive(), f"a recv never timed out (after {took})"
            assert len(took) == 3 and all(t >= 0.1 for t in took), took
        finally:
            tr.close()
