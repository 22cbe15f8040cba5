"""``hetdat bench sweep``'s figures: runs per minute with every cell simulated, against the naive reference."""

from __future__ import annotations

from typing import Any

import pytest

from sim.bench import sweep


def test_runs_over_naive_is_every_cell_runs_per_minute_over_the_naive_loops_on_the_same_cores(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    walls = {True: 12.0, False: 24.0}  # the deduplicated sweep, and the one with every cell simulated

    def one(T: float, jobs: int, dedup: bool) -> dict[str, Any]:
        cpu = 2 * walls[dedup]  # both cores busy
        return {"wall_s": walls[dedup], "cpu_s": cpu, "cells": 48, "simulated": 14 if dedup else 48, "batches": 4,
                "diverged": 0}  # fmt: skip

    monkeypatch.setattr(sweep, "_one", one)
    monkeypatch.setattr(sweep, "naive_run_s", lambda T, timed_T: (60.0, 50.0))
    monkeypatch.setattr(sweep.os, "cpu_count", lambda: 2)
    out = sweep.bench_sweep(repeats=1)
    assert out["cells_per_minute"] == pytest.approx(240.0)
    assert out["runs_per_minute"] == pytest.approx(120.0)  # 48 runs in 24 s
    assert out["naive_runs_per_minute"] == pytest.approx(2.0)  # one 60 s run per core
    assert out["runs_over_naive"] == pytest.approx(60.0)
    # In CPU time: the naive run's 50 s over the sweep's 48 s for 48 runs, what the target judges.
    assert out["runs_over_naive_cpu"] == pytest.approx(50.0)
    assert out["targets"]["runs_over_naive_cpu"]["met"] is False


def test_naive_run_is_timed_on_a_shorter_run_and_scaled_to_the_sweeps_T(monkeypatch: pytest.MonkeyPatch) -> None:
    timed: list[float] = []
    monkeypatch.setattr(sweep, "naive_alg1", lambda scn: timed.append(scn.run.T))
    assert min(sweep.naive_run_s(100.0, 0.05)) >= 0.0
    assert timed == [0.05]
    real = sweep.naive_run_s(0.05, 1.0)  # never longer than the sweep's own T
    assert timed == [0.05, 0.05] and min(real) >= 0.0
