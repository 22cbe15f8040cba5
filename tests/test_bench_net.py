"""hetdat bench net's figures from its runs (no process started here)."""

from __future__ import annotations

import pytest

from sim.bench.net import RUNS_OF, SERIES, figures, median_parts


def _runs() -> dict[str, list[float]]:
    runs = {k: [100.0, 200.0, 300.0] for k in SERIES}
    runs["raw_rtt_s"] = [1e-3, 2e-3, 3e-3]
    runs["cpu"] = [250.0, 270.0, 260.0]
    runs["p_cpu"] = [130.0, 140.0, 150.0]
    runs["p_router"] = [1000.0, 1000.0, 1000.0]
    return runs


def test_cpu_per_step_and_its_ratio_are_medians() -> None:
    parts = [{"laws": 30.0, "total": 300.0}, {"laws": 10.0, "total": 280.0}, {"laws": 20.0, "total": 290.0}]
    out = figures(_runs(), parts)
    assert out["agent_cpu_per_step_us"] == 260.0
    assert out["pattern_cpu_per_step_us"] == 140.0
    assert out["agent_cpu_over_pattern"] == pytest.approx(260.0 / 140.0)
    assert out["agent_cpu_per_step_parts_us"] == {"laws": 20.0, "total": 290.0}
    assert out["lockstep_over_pattern_router"] == pytest.approx(200.0 / 1000.0)
    assert out["agent_cpu_per_step_us_runs"] == [250.0, 270.0, 260.0]
    assert set(RUNS_OF.values()) == set(SERIES)


def test_no_profile_gives_none() -> None:
    assert median_parts([]) is None
    assert figures(_runs())["agent_cpu_per_step_parts_us"] is None
