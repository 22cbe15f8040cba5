"""Agent loss: an agent that dies mid-run is noticed from its liveliness token; the others go on or stop.

On the memory bus an agent "dies" by leaving its thread with an exception the
node does not catch (no status, no whole file: as SIGKILL leaves it) and its
transport closing (its token goes, as the router withdraws a dead session's).
Over Zenoh the agent process is SIGKILLed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.node.process import Node, Outcome
from agents.transport.memory import MemoryBus
from agents.wire.agentfile import LOST, load_agent_file
from sim.net.assemble import assemble, degradation
from sim.net.cmdline import node_settings
from sim.net.launch import launch
from sim.net.processes import RunHandle
from sim.results.summary import summary
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load
from tests.npz import read_npz

ROOT = Path(__file__).resolve().parent.parent
FILTER = ROOT / "examples" / "paper-filter.toml"
PAPER = ROOT / "examples" / "paper.toml"
SETS = ["run.T=0.6", "run.tail_from=0.2", "run.sample_dt=0.01"]
VICTIM, AT_STEP = 3, 200


class _Killed(BaseException):
    """Not an Exception: the node's handlers do not see it, as they would not see SIGKILL."""


def run_with_a_death(scn_path: Path, out: Path, on_loss: str, sets: list[str] = SETS) -> dict[int, Outcome]:
    """A memory-bus run in which agent VICTIM dies at step AT_STEP; the others' outcomes."""
    scn = load(scn_path, [*sets, f"run.on_agent_loss={on_loss}"])
    settings = dataclasses.replace(node_settings(scn, "loss", out_dir=str(out)), flush_s=0.05)
    assert settings.on_agent_loss == on_loss
    bus = MemoryBus()
    outcomes: dict[int, Outcome] = {}

    def one(i: int) -> None:
        tr = bus.transport()
        node = Node(scn.agent(i), settings, tr)
        if i == VICTIM:
            step = node.step

            def dying(vals: object) -> None:
                if node.stepper.k == AT_STEP:
                    raise _Killed
                step(vals)  # type: ignore[arg-type]

            node.step = dying  # type: ignore[method-assign]
        try:
            outcomes[i] = node.run()
        except _Killed:
            pass
        finally:
            tr.close()

    threads = [threading.Thread(target=one, args=(i,)) for i in scn.ids]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not any(th.is_alive() for th in threads)
    return outcomes


def test_the_others_go_on_without_a_lost_agent(tmp_path: Path) -> None:
    outcomes = run_with_a_death(FILTER, tmp_path, "continue")
    assert VICTIM not in outcomes
    assert {i: o.status for i, o in outcomes.items()} == dict.fromkeys((1, 2, 4, 5, 6), "done")
    scn = load(FILTER, SETS)
    files = {i: load_agent_file(tmp_path, i) for i in scn.ids}
    # Every agent noticed, at the step it was at. Its neighbours (2 and 4 on the ring) had its message of the
    # step it died in (published before the step's maths) and were waiting for the next one.
    for i in (1, 2, 4, 5, 6):
        lost = files[i]["lost"]  # type: ignore[index]
        assert lost.shape == (1, 4) and int(lost[0, 0]) == VICTIM
    for i in (2, 4):
        assert int(files[i]["lost"][0, 1]) == AT_STEP + 1  # type: ignore[index]
        assert np.isfinite(files[i]["lost"][0, 3])  # type: ignore[index]  # heard from it before
    victim = files[VICTIM]
    assert victim is not None and str(victim["status"]) == LOST
    res, extra = assemble(scn, tmp_path, 0.0)
    assert not res.complete
    assert extra["processes"][str(VICTIM)]["status"] == LOST
    # Its column keeps what it flushed; the others run to the end.
    n = len(victim["t"])
    assert 0 < n <= AT_STEP // 10 + 1
    assert np.isfinite(res.x[:n, 2]).all() and np.isnan(res.x[n:, 2]).all()
    others = [0, 1, 3, 4, 5]
    assert np.isfinite(res.x[:, others]).all()
    (entry,) = extra["faults"]["agents_lost"]
    assert entry["id"] == VICTIM and entry["noticed_by"] == [1, 2, 4, 5, 6]
    # The first to notice may be one a few steps behind (lockstep keeps neighbours within a step or two).
    assert (AT_STEP - 10) * scn.run.dt <= entry["t"] <= (AT_STEP + 1) * scn.run.dt
    # Noticed from its token, before the run's timeout could have ended anyone (every other agent is done).
    assert entry["detected_from"] == "last message" and 0 <= entry["detected_after_s"] < scn.run.timeout_s
    rem = extra["faults"]["remaining"]
    assert rem["agents"] == [1, 2, 4, 5, 6] and rem["connected"] is True
    assert [2, 3] not in rem["edges"] and [3, 4] not in rem["edges"]
    assert rem["metrics"]["tracking_error_max_tail"] is not None
    degraded, notes = degradation(scn, res.complete, extra["faults"])
    assert degraded and any(f"agent {VICTIM} lost at t = " in w for w in notes)
    summ = summary(scn, res, extra)
    assert summ["metrics_over"]["partial"] is True and summ["metrics_over"]["samples"] == n
    json.dumps(summ)  # every number a plain one


def test_on_agent_loss_stop_ends_every_agent_naming_the_lost_one(tmp_path: Path) -> None:
    outcomes = run_with_a_death(PAPER, tmp_path, "stop", [*SETS, "algorithm.mode=robust"])
    assert set(outcomes) == {1, 2, 4, 5, 6}
    for o in outcomes.values():
        assert o.status == "error" and f"agent {VICTIM} lost at step" in o.detail and "on_agent_loss" in o.detail


def test_on_agent_loss_is_checked() -> None:
    with pytest.raises(ScenarioError, match=r"run.on_agent_loss: got 'pause'; allowed: continue, stop"):
        load(FILTER, ["run.on_agent_loss=pause"])


def victim_once_it_flushed(h: RunHandle) -> Any:
    """Agent VICTIM's process, once it has flushed a part file (it has been stepping a second or so)."""
    agent = next(c for c in h.children if c.name == f"agent-{VICTIM}")
    deadline = time.monotonic() + 60
    while not list((h.out / "agents").glob(f"agent-{VICTIM}.part-*")) and time.monotonic() < deadline:
        time.sleep(0.02)
    return agent


@pytest.mark.multiprocess
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_sigkilled_agent_process_is_noticed_from_its_token_before_any_timeout(tmp_path: Path, mode: str) -> None:
    timeout = 10.0  # what would end the others if its loss went unnoticed: ten times the second it takes
    sets = ["run.T=4", "run.tail_from=2", f"run.mode={mode}", f"run.timeout_s={timeout:g}"]
    killed: dict[str, float] = {}

    def kill_after_a_while(h: RunHandle) -> None:
        def go() -> None:
            agent = victim_once_it_flushed(h)
            killed["at"] = time.time()
            os.kill(agent.proc.pid, signal.SIGKILL)

        threading.Thread(target=go, daemon=True).start()

    summ = launch(
        FILTER, sets, out=tmp_path, record=False, figure=False, log=lambda m: None, on_start=kill_after_a_while
    )
    assert "at" in killed
    assert summ["complete"] is False and summ["degraded"] is True
    assert summ["processes"][str(VICTIM)]["status"] == LOST
    assert summ["processes"][str(VICTIM)]["exit_code"] == -signal.SIGKILL
    for i in (1, 2, 4, 5, 6):
        assert summ["processes"][str(i)]["status"] == "done", summ["processes"]
    (entry,) = summ["faults"]["agents_lost"]
    assert entry["id"] == VICTIM and entry["detected_from"] == "process exit"
    assert entry["noticed_by"] == [1, 2, 4, 5, 6]  # every agent, including those that met it after its token
    # From the launcher seeing the process end (its reaper thread, late on a loaded machine) to the first
    # notice, and from the SIGKILL itself to each agent's: after it, and before the timeout could have fired
    # (the others are "done": none ended on a silent neighbour).
    assert entry["detected_after_s"] is not None and entry["detected_after_s"] < timeout
    for i in (1, 2, 4, 5, 6):
        noticed = load_agent_file(tmp_path / "agents", i)["lost"][0, 2]  # type: ignore[index]
        assert 0 < noticed - killed["at"] < timeout, (i, noticed - killed["at"])
    assert entry["samples_until_s"] is not None and entry["samples_until_s"] > 0
    assert summ["faults"]["remaining"]["connected"] is True
    x = read_npz(tmp_path / "trajectory.npz")["x"]
    col = np.isfinite(x[:, 2, 0])
    n = int(col.sum())
    assert col[:n].all() and n >= 1  # its samples up to its last flush, then nothing
    assert np.isfinite(x[:, [0, 1, 3, 4, 5]]).all()
    assert any("lost" in w for w in summ["warnings"])


@pytest.mark.multiprocess
def test_a_lost_agent_rejoins_a_realtime_run(tmp_path: Path) -> None:
    """SIGKILL agent 3, start it again with --rejoin (its own command line): it is back in the run to the end."""
    # Long enough for a fresh agent process to start (imports, a session) on a loaded machine.
    sets = ["run.T=12", "run.tail_from=8", "run.mode=realtime", "run.timeout_s=5"]
    procs: list[subprocess.Popen] = []
    logs: list[Any] = []

    def kill_and_rejoin(h: RunHandle) -> None:
        def go() -> None:
            agent = victim_once_it_flushed(h)
            time.sleep(0.5)
            os.kill(agent.proc.pid, signal.SIGKILL)
            agent.proc.wait()
            time.sleep(1.0)
            log = open(h.out / "logs" / "rejoin.log", "wb")
            logs.append(log)
            procs.append(subprocess.Popen([*agent.proc.args, "--rejoin"], stdout=log, stderr=subprocess.STDOUT))

        threading.Thread(target=go, daemon=True).start()

    try:
        summ = launch(
            FILTER, sets, out=tmp_path, record=False, figure=False, log=lambda m: None, on_start=kill_and_rejoin
        )
    finally:
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
    assert procs and procs[0].returncode == 0, (tmp_path / "logs" / "rejoin.log").read_text()
    assert summ["processes"][str(VICTIM)]["status"] == "done"
    (entry,) = summ["faults"]["agents_lost"]
    assert entry["id"] == VICTIM and entry["rejoined_t"] is not None and entry["rejoined_t"] > entry["t"]
    assert entry["resumed_t"] is not None and entry["resumed_t"] >= entry["rejoined_t"]  # token first, then steps
    for i in (2, 4):  # its neighbours took it back
        f = load_agent_file(tmp_path / "agents", i)
        assert f is not None and int(f["rejoined"][0, 0]) == VICTIM  # type: ignore[index]
    x = read_npz(tmp_path / "trajectory.npz")["x"][:, 2, 0]
    have = np.isfinite(x)
    first_gap = int(np.argmin(have))
    assert have[0] and not have[first_gap] and have[-1]  # before, a gap, and back to the end
    assert summ["complete"] is False and summ["degraded"] is True  # a run with a loss is not the scenario's


@pytest.mark.parametrize(
    ("sets", "needle"),
    [
        ([], "--rejoin: only a realtime run can be rejoined (run.mode is lockstep)"),
        (["run.mode=realtime"], "--rejoin: no earlier file of agent 3 in --out"),
    ],
)
def test_rejoin_without_what_it_needs_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], sets: list[str], needle: str
) -> None:
    from sim.cli import main

    argv = ["agent", str(FILTER), "--id", "3", "--out", str(tmp_path), "--rejoin"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


def test_a_rejoined_agent_and_its_neighbours_say_what_each_step_means(tmp_path: Path) -> None:
    """Its neighbours saw its token at a step of their own; it says the first step it took back; the summary: both."""
    from sim.net.faults import agents_lost, loss_warnings

    # it dies at step 200 of 500, noticed 0.5 s later: 3 s of margin, so a loaded machine still notices before the end
    sets = [*SETS, "run.mode=realtime", "run.dt=1e-2", "run.T=5"]
    outcomes = run_with_a_death(FILTER, tmp_path, "continue", sets)
    assert VICTIM not in outcomes and len(outcomes) == 5
    longer = load(FILTER, [*sets, "run.T=600"])  # the run's clock is still before its end when it rejoins
    settings = dataclasses.replace(node_settings(longer, "loss", out_dir=str(tmp_path)), rejoin=True)
    said: list[str] = []
    node = Node(longer.agent(VICTIM), settings, MemoryBus().transport(), say=said.append)
    node.trajectory.resume()
    k = node.stepper.k
    ((first, _),) = node.trajectory.resumed
    assert first == k and any(f"its first step back is {k} (t = {k * 1e-2:g} s" in m for m in said), said
    files = {i: load_agent_file(tmp_path, i) for i in longer.ids}
    files[VICTIM] = node.trajectory.arrays("running", "")
    seen_at = k - 36  # a neighbour saw its token back before it took its first step
    files[2] = {**files[2], "rejoined": np.array([[VICTIM, seen_at, time.time()]])}  # type: ignore[dict-item]
    (entry,) = agents_lost(longer, files)  # type: ignore[arg-type]
    assert entry["rejoined_t"] == pytest.approx(seen_at * 1e-2) and entry["resumed_t"] == pytest.approx(k * 1e-2)
    (note,) = loss_warnings([entry], None)
    assert f"stepped again from t = {k * 1e-2:g} s (its token seen again at t = {seen_at * 1e-2:g} s)" in note
