"""The step profile (agents.node.stepprofile): off by default, exact when on, and its parts add up."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from test_node_fake import run_nodes, scenario

from agents.node import stepprofile
from agents.node.stepprofile import PARTS, StepProfile, breakdown_us, enabled
from agents.wire.agentfile import load_agent_file
from sim.engine.batch import simulate
from sim.net.assemble import assemble


def test_enabled_only_for_one() -> None:
    assert not enabled({})
    assert not enabled({stepprofile.ENV: "0"})
    assert not enabled({stepprofile.ENV: "yes"})
    assert enabled({stepprofile.ENV: "1"})


def test_exclusive_time_of_nested_parts() -> None:
    prof = StepProfile()

    def inner() -> None:
        time.sleep(0.02)

    timed_inner = prof.timed("decode", inner)

    def outer() -> None:
        time.sleep(0.01)
        timed_inner()

    t0 = time.perf_counter_ns()
    prof.timed("receiver", outer)()
    total = time.perf_counter_ns() - t0
    assert prof.calls["decode"] == prof.calls["receiver"] == 1
    assert prof.wall_ns["decode"] >= 0.02e9 and prof.wall_ns["receiver"] >= 0.01e9  # a sleep is never shorter
    # The caller's own time only: its child's time is not counted twice (load may stretch either sleep).
    assert prof.wall_ns["receiver"] + prof.wall_ns["decode"] <= total


def test_unknown_part_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown step part 'laws2'"):
        StepProfile().timed("laws2", lambda: None)


def test_off_by_default_no_profile_in_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(stepprofile.ENV, raising=False)
    scn = scenario("paper-filter.toml")
    run_nodes(scn, tmp_path)
    f = load_agent_file(tmp_path, scn.ids[0])
    assert f is not None and "step_profile_parts" not in f
    assert breakdown_us(f) is None


def test_profiled_run_equals_the_engine_and_its_parts_add_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(stepprofile.ENV, "1")
    scn = scenario("paper-filter.toml")
    outcomes = run_nodes(scn, tmp_path)
    assert {o.status for o in outcomes.values()} == {"done"}
    res, _ = assemble(scn, tmp_path, 0.0)
    ref = simulate(scn)
    np.testing.assert_array_equal(res.x, ref.x)  # the wrappers change no arithmetic
    n = scn.run.n_steps
    for i in scn.ids:
        f = load_agent_file(tmp_path, i)
        assert f is not None
        assert [str(p) for p in f["step_profile_parts"]] == list(PARTS)
        calls = dict(zip(PARTS, f["step_profile_calls"].tolist(), strict=True))
        assert calls["laws"] == n and calls["plant"] == n  # one stepper call and one plant step per step
        assert calls["publish"] == n  # every agent of the example updates at every step
        # Every neighbour message of steps 1..n-1 is taken while stepping (step 0's may come during the barrier).
        assert calls["decode"] >= (n - 1) * len(scn.agent(i).neighbours)
        assert calls["put"] >= n
        cpu = f["step_profile_cpu_ns"]
        wall = f["step_profile_wall_ns"]
        assert (cpu >= 0).all() and (wall > 0).all()
        assert int(wall.sum()) <= int(f["step_profile_loop_wall_ns"])
        b = breakdown_us(f)
        assert b is not None
        assert b["total"] == pytest.approx(float(f["cpu_time_s"]) * 1e6 / n)
        assert sum(b[p] for p in PARTS) + b["other"] + b["threads"] == pytest.approx(b["total"])
