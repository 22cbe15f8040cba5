"""Forged steps, impostors, forged statuses and a full disk at the last write, on the in-memory transport.

- a message of a step far ahead of the receiver's own clock (realtime) or beyond the
  steps it can wait for (lockstep) is dropped as ``implausible``: one message never
  freezes a link;
- two sessions publishing as one agent (a second session's messages, or two
  different messages of one step) are a ``conflict``: lockstep stops at once with
  that error, naming the agent impersonated and blaming nobody else;
- a ``diverged`` status its sender's data contradict is not honoured (``inconsistent``);
- an agent whose final write fails is assembled from its part files as the run it
  was (not ``lost``), and ``faults.write_errors`` says who, what and the errno.
"""

from __future__ import annotations

import errno
import math
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.channel.models import IDEAL, Link
from agents.model.spec import AgentSpec
from agents.node import trajectory as trajectory_module
from agents.node.endings import Conflict
from agents.node.incoming import CONTENT, SESSION
from agents.node.process import Node, Outcome
from agents.node.realtime_receiver import RealtimeReceiver
from agents.node.receiver import Receiver
from agents.transport.interface import Delivery
from agents.transport.memory import MemoryBus, MemoryTransport
from agents.wire import messages as wire
from sim.engine.batch import simulate
from sim.net.assemble import assemble, degradation
from sim.net.cmdline import node_settings
from sim.scenario.model import Scenario, load
from tests.npz import read_npz

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SHORT = ["run.T=0.5", "run.tail_from=0.0", "run.sample_dt=0.01", "run.timeout_s=5"]
DT = 1e-3


def scenario(name: str, *sets: str) -> Scenario:
    return load(EXAMPLES / name, [*SHORT, *sets])


def one_link_agent() -> AgentSpec:
    """Agent 1 of the filter example, with one ideal incoming link from agent 2."""
    spec = load(EXAMPLES / "paper-filter.toml", SHORT).agent(1)
    return replace(spec, neighbours=(2,), incoming=(Link("comm", 2, 1, IDEAL),))


def filt(step: int, value: float = 1.0, sender: int = 2) -> bytes:
    return wire.encode_filter(sender, step, step * DT, [value, value], [0.0, 0.0], 1.0)


KEY = wire.key("t", 2, "filter")


def at(rx: Receiver, m: int, k: int, now: float, value: float = 1.0, source: int = 7) -> None:
    rx.take(2, Delivery(KEY, filt(m, value), now, now, False, source), k)


# --------------------------------------------------------------------------- 1. plausibility
def test_a_step_far_ahead_of_the_receivers_clock_is_implausible_and_freezes_nothing() -> None:
    rx = RealtimeReceiver(one_link_agent(), DT, 10_000)
    rx.set_clock(epoch_wall=100.0, max_skew=0.0, max_jitter_s=0.0)
    now = 100.5  # the receiver's clock is at step 500
    at(rx, 9999, 500, now)  # the run's last step, forged: possible for the run, not for the clock
    assert (rx.counters.implausible, rx.counters.received) == (0 + 1, 0)
    for m in range(495, 501):  # the sender's own steps come, and are held
        at(rx, m, 500, now)
    rx.begin(500, now + 1e-3)
    assert rx.rows[0].held_m == 500  # the newest real step, not the forged one
    # A few control periods and the configured skew and jitter ahead are allowed.
    at(rx, 512, 500, now)
    assert rx.counters.received == 7
    skewed = RealtimeReceiver(one_link_agent(), DT, 10_000)
    skewed.set_clock(100.0, max_skew=0.1, max_jitter_s=0.002)
    at(skewed, 560, 500, now)  # 10 % fast and 12 ms of jitter: plausible
    at(skewed, 600, 500, now)  # not
    assert (skewed.counters.received, skewed.counters.implausible) == (1, 1)


def test_lockstep_takes_only_the_steps_it_can_be_waiting_for() -> None:
    rx = Receiver(one_link_agent(), DT, 1000)
    rx.begin(0)
    at(rx, 999, 0, 0.0)
    at(rx, 3, 0, 0.0)
    at(rx, 1, 0, 0.0)
    assert (rx.counters.implausible, rx.counters.received, rx.counters.stale) == (2, 1, 0)
    at(rx, 1000, 0, 0.0)  # beyond the run: stale, as before
    assert rx.counters.stale == 1


# --------------------------------------------------------------------------- 2. conflicting senders
def test_two_different_messages_of_a_step_are_a_conflict_and_stop_lockstep() -> None:
    rx = Receiver(one_link_agent(), DT, 1000)
    rx.begin(0)
    at(rx, 0, 0, 0.0, value=1.0)
    at(rx, 0, 0, 0.0, value=1.0)  # the same bytes again: a duplicate
    assert (rx.counters.duplicate, rx.counters.conflict) == (1, 0)
    with pytest.raises(Conflict, match=r"two sessions publish as agent 2 \(two different messages of its step 0\)"):
        at(rx, 0, 0, 0.0, value=50.0)
    assert rx.counters.conflict == 1 and rx.counters.conflicts == [(2, 0, CONTENT)]


def test_a_second_session_is_a_conflict_counted_in_realtime_and_the_first_one_goes_on() -> None:
    rx = RealtimeReceiver(one_link_agent(), DT, 1000)
    rx.set_clock(0.0)
    at(rx, 0, 0, 0.0, source=7)
    at(rx, 1, 1, 0.001, value=50.0, source=8)  # another session, publishing as agent 2
    at(rx, 1, 1, 0.001, source=7)
    assert (rx.counters.received, rx.counters.conflict) == (2, 1)
    assert rx.counters.conflicts == [(2, 1, SESSION)]
    lock = Receiver(one_link_agent(), DT, 1000)
    lock.begin(0)
    at(lock, 0, 0, 0.0, source=7)
    with pytest.raises(Conflict, match="a second session's message of step 1"):
        at(lock, 1, 0, 0.0, source=0)  # an outsider's put carries no session: not agent 2's either


def test_a_rejoined_agent_is_a_new_session_not_a_conflict() -> None:
    rx = RealtimeReceiver(one_link_agent(), DT, 1000)
    rx.set_clock(0.0)
    at(rx, 0, 0, 0.0, source=7)
    rx.drop(2)
    rx.readmit(2, 0.5)
    at(rx, 500, 500, 0.5, source=9)
    assert (rx.counters.received, rx.counters.conflict) == (2, 0)


def run_nodes(
    scn: Scenario,
    out: Path,
    bus: MemoryBus,
    settings: Any = None,
    during: Callable[[MemoryBus], None] | None = None,
) -> dict[int, Outcome]:
    """Run one Node per agent on ``bus``, each in a thread; ``during(bus)`` in another thread meanwhile."""
    settings = settings or replace(node_settings(scn, "t", out_dir=str(out)), resend_s=3600.0)
    outcomes: dict[int, Outcome] = {}

    def one(i: int) -> None:
        tr = MemoryTransport(bus)
        try:
            outcomes[i] = Node(scn.agent(i), settings, tr).run()
        finally:
            tr.close()

    threads = [threading.Thread(target=one, args=(i,)) for i in scn.ids]
    if during is not None:
        threads.append(threading.Thread(target=during, args=(bus,), daemon=True))
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    return outcomes


def wait_for_step(bus: MemoryBus, key: str, step: int, timeout: float = 10.0) -> None:
    """Until a publication on ``key`` of step ``step`` or later is on the bus."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for k, p in list(bus.log):
            if k == key and not isinstance(msg := wire.decode(p), wire.Rejected) and msg.step >= step:
                return
        time.sleep(0.002)
    raise AssertionError(f"no step {step} on {key}")


def test_an_impostor_in_lockstep_stops_the_run_at_once_naming_the_agent_and_blaming_no_other(tmp_path: Path) -> None:
    scn = scenario("paper-filter.toml", "run.T=5", "run.timeout_s=30")
    key3 = wire.key("t", 3, "filter")

    def impostor(bus: MemoryBus) -> None:
        wait_for_step(bus, key3, 20)
        forger = MemoryTransport(bus)  # a second session, publishing as agent 3 for the coming steps
        for m in range(21, 60):
            forger.publish(key3, filt(m, 50.0, sender=3))

    outcomes = run_nodes(scn, tmp_path, MemoryBus(), during=impostor)
    # Every agent ended, on the impostor: none on a timeout (run.timeout_s) or a silent neighbour.
    assert set(outcomes) == set(scn.ids) and {o.status for o in outcomes.values()} == {"error"}
    details = " | ".join(o.detail for o in outcomes.values())
    assert "two sessions publish as agent 3" in details
    assert "timeout" not in details and "no message from" not in details  # nobody blamed for silence
    _, extra = assemble(scn, tmp_path, 0.0)
    found = extra["faults"]["conflicts"]
    assert [c["agent"] for c in found] == [3] and set(found[0]["seen_by"]) <= {2, 4}
    degraded, notes = degradation(scn, False, extra["faults"])
    assert degraded and any(n.startswith("two sessions publish as agent 3") for n in notes)


# --------------------------------------------------------------------------- 2. a forged status
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_forged_diverged_status_is_not_honoured_while_the_agents_data_keep_coming(tmp_path: Path, mode: str) -> None:
    sets = ["run.T=0.6"] if mode == "lockstep" else ["run.mode=realtime", "run.T=0.6", "run.dt=1e-2"]
    scn = scenario("paper-filter.toml", *sets)
    key2 = wire.key("t", 2, "filter")

    def forger(bus: MemoryBus) -> None:
        wait_for_step(bus, key2, 10 if mode == "lockstep" else 5)
        MemoryTransport(bus).publish(
            wire.key("t", 2, "status"), wire.encode(wire.Status(2, 3, 0.003, wire.DIVERGED, "forged"))
        )

    outcomes = run_nodes(scn, tmp_path, MemoryBus(), during=forger)
    assert {o.status for o in outcomes.values()} == {"done"}, {i: o.detail for i, o in outcomes.items()}
    files = {i: read_npz(tmp_path / f"agent-{i}.npz") for i in scn.ids}
    for j in scn.agent(2).neighbours:  # they hold data of agent 2 after step 3: the status is contradicted
        assert int(files[j]["inconsistent"]) == 1, j
    res, extra = assemble(scn, tmp_path, 0.0)
    assert res.complete and not res.diverged
    if mode == "lockstep":
        np.testing.assert_array_equal(res.x, simulate(scn).x)  # not honoured: the run is the engine's
    kinds = {(c["agent"], c["kind"]) for c in extra["faults"]["conflicts"]}
    assert (2, "inconsistent status") in kinds
    degraded, notes = degradation(scn, True, extra["faults"])
    assert degraded and any("agent 2 was said to have diverged" in n for n in notes)


# --------------------------------------------------------------------------- 3. a full disk at the last write
@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[tuple[Path, bool]]:
    """A 20 MB tmpfs (True) where this process may mount one, else a plain folder (False)."""
    where = tmp_path / "disk"
    where.mkdir()
    mounted = (
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=20m", "tmpfs", str(where)], capture_output=True).returncode
        == 0
    )
    try:
        yield where, mounted
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(where)], check=False)


def test_a_full_disk_at_the_final_write_is_a_write_error_not_a_lost_agent(
    small_disk: tuple[Path, bool], monkeypatch: pytest.MonkeyPatch
) -> None:
    disk, mounted = small_disk
    scn = scenario("paper-filter.toml", "run.mode=realtime", "run.T=0.4", "run.dt=1e-2")
    real = trajectory_module.write_whole
    one_at_a_time = threading.Lock()  # no other agent's write frees space while agent 3's meets the full disk

    def full_disk(agent_dir: Any, agent_id: int, arrays: dict[str, Any]) -> Path:
        with one_at_a_time:
            return _write(agent_dir, agent_id, arrays)

    def _write(agent_dir: Any, agent_id: int, arrays: dict[str, Any]) -> Path:
        if agent_id != 3:
            return real(agent_dir, agent_id, arrays)
        if mounted:  # fill the disk for real: the write fails with the kernel's ENOSPC
            with open(disk / "filler", "ab") as fh:
                try:
                    while True:
                        fh.write(b"\0" * 2**20)
                        fh.flush()
                except OSError as exc:
                    assert exc.errno == errno.ENOSPC
            try:
                return real(agent_dir, agent_id, arrays)
            finally:
                (disk / "filler").unlink()
        raise OSError(errno.ENOSPC, "No space left on device", str(Path(agent_dir) / f"agent-{agent_id}.npz"))

    monkeypatch.setattr(trajectory_module, "write_whole", full_disk)
    settings = replace(node_settings(scn, "t", out_dir=str(disk)), flush_s=0.05)
    outcomes = run_nodes(scn, disk, MemoryBus(), settings=settings)
    assert outcomes[3].status == "error" and "cannot write" in outcomes[3].detail
    assert not (disk / "agent-3.npz").exists() and list(disk.glob("agent-3.part-*"))
    res, extra = assemble(scn, disk, 0.0)
    assert extra["processes"]["3"]["status"] == "done"  # it ran to its end: not "lost"
    assert "could not be written" in extra["processes"]["3"]["detail"]
    assert not extra["faults"]["agents_lost"]
    (err,) = extra["faults"]["write_errors"]
    assert (err["who"], err["what"], err["errno"]) == ("agent 3", "agent file", "ENOSPC")
    assert err["kept_until_s"] is not None and err["kept_until_s"] > 0.1
    assert not res.complete  # what came after its last part is lost
    rates = extra["realtime"]["per_agent_update_rate_hz"]
    assert all(r is not None and math.isfinite(r) for r in rates.values()), rates
    degraded, notes = degradation(scn, res.complete, extra["faults"], extra["realtime"])
    assert degraded
    assert any(n.startswith("agent 3 could not write its agent file (ENOSPC: No space left on device)") for n in notes)
    assert not any("nan" in n for n in notes)


# --------------------------------------------------------------------------- 4. a handful of ids
def test_an_error_names_a_handful_of_ids_and_says_how_many_more() -> None:
    from agents.node.endings import few_ids

    assert few_ids([4]) == "[4]"
    assert few_ids(list(range(1, 200))) == "[1, 2, 3, 4, 5] and 194 more"
