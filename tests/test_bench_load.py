"""``hetdat bench load`` on a tiny configuration, and its capacity search and loss accounting on made-up runs.

Only the tiny run starts processes (4 agents for 2 s at 100 Hz, one capacity
probe per search: three short networked runs); it judges no figure, since how
many deadlines a loaded machine misses is its own business, only that the JSON
says it in the agreed keys and ranges, and that a reliable transport lost nothing.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from sim.bench.load import (
    MISS_LIMIT,
    bench_load,
    capacity_search,
    load_toml,
    loss_accounting,
    next_rate,
    passed,
)
from sim.cli import build_parser
from sim.scenario.model import load


def _run(rate: float, frac: float, ok: bool = True) -> dict:
    return {"rate_hz": rate, "deadline_miss_fraction": frac, "complete": ok, "diverged": False,
            "update_rate_hz_min": rate, "messages_lost_unexplained": 0, "wall_s": 1.0}  # fmt: skip


def test_the_capacity_search_doubles_then_bisects_to_the_resolution() -> None:
    true_capacity = 730.0
    seen: list[float] = []

    def probe(r: float) -> dict:
        seen.append(r)
        return _run(r, 0.0 if r <= true_capacity else 0.05)

    cap, probes = capacity_search(probe, 100.0, 20, known=(100.0, True))
    assert seen[:3] == [200.0, 400.0, 800.0]
    assert cap is not None and cap <= true_capacity < cap * 1.25
    assert [p["passed"] for p in probes] == [r <= true_capacity for r in seen]
    # A budget of probes is kept; none at all searches nothing.
    assert len(capacity_search(probe, 100.0, 2)[1]) == 2
    assert capacity_search(probe, 100.0, 0) == (None, [])


def test_the_capacity_search_halves_when_the_start_fails_and_gives_none_below_the_floor() -> None:
    cap, probes = capacity_search(lambda r: _run(r, 0.0 if r <= 30 else 0.5), 100.0, 10)
    assert [p["rate_hz"] for p in probes][:3] == [100.0, 50.0, 25.0] and cap is not None and 25 <= cap <= 30
    assert capacity_search(lambda r: _run(r, 0.5), 40.0, 10)[0] is None
    assert next_rate(100.0, 120.0, 1.25) is None and next_rate(None, 15.0, 1.25) is None


def test_a_probe_passes_only_complete_undiverged_and_under_the_miss_limit() -> None:
    assert passed(_run(100, 0.0)) and not passed(_run(100, MISS_LIMIT))
    assert not passed(_run(100, 0.0, ok=False)) and not passed({**_run(100, 0.0), "diverged": True})
    assert not passed({**_run(100, 0.0), "deadline_miss_fraction": None})


def _files(scn, steps: int, dt: float, received: dict[tuple[int, int], int], late: dict[int, float]) -> dict:
    """Agent files as the bench reads them: every agent on time (start_error 0, or ``late[i]`` from step 10 on)."""
    files = {}
    for a in scn.agents:
        se = np.zeros(steps, dtype=np.float32)
        se[10:] = late.get(a.id, 0.0)
        nb = list(a.neighbours)
        files[a.id] = {
            "start_error": se,
            "latency": np.full(5, 2e-3, dtype=np.float32),
            "link_src": np.array(nb),
            "link_offered": np.array([received.get((j, a.id), steps) for j in nb]),
            "link_lost": np.zeros(len(nb), dtype=np.int64),
        }
    return files


def test_the_loss_accounting_counts_what_was_sent_before_the_receivers_intake_closed(tmp_path) -> None:
    dt, steps = 0.01, 100
    (tmp_path / "load-4.toml").write_text(load_toml(4))
    scn = load(tmp_path / "load-4.toml", [f"run.dt={dt}", "run.T=1.0", "run.tail_from=0"])
    a = scn.agents[0]
    j = a.neighbours[0]
    grace = max(2e-3, dt) + 1e-3
    # Messages sent within the grace of the receiver's last step (step 99 at 0.99 s) may still be on their
    # way: of 100, steps 0..97 (sent by 0.97 s <= 0.99 - 0.011) are owed.
    owed = sum(1 for m in range(steps) if m * dt <= (steps - 1) * dt - grace)
    acc = loss_accounting(scn, _files(scn, steps, dt, {(j, a.id): owed - 3}, {}))
    assert acc["messages_lost_unexplained"] == 3 and acc["links_with_loss"] == [[j, a.id, 3]]
    assert acc["messages_unaccounted_at_end"] == steps - owed and math.isclose(acc["loss_grace_s"], grace)
    # Everything that came: nothing lost. A late sender owes less (it sent its last steps later).
    assert loss_accounting(scn, _files(scn, steps, dt, {}, {}))["messages_lost_unexplained"] == 0
    acc = loss_accounting(scn, _files(scn, steps, dt, {(j, a.id): owed - 20}, {j: 0.2}))
    assert acc["messages_lost_unexplained"] == 0


def test_the_bench_subcommand_takes_the_load_flags() -> None:
    args = build_parser().parse_args(["bench", "load", "--json", "--agents", "8", "--seconds", "5", "--probes", "2"])
    got = (args.what, args.agents, args.seconds, args.rate, args.probes, args.probe_seconds)
    assert got == ("load", 8, 5.0, 100.0, 2, 5.0)


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_a_tiny_load_benchmark_reports_every_key_in_range() -> None:
    ns = argparse.Namespace(json=True, quick=False, agents=4, seconds=2.0, rate=100.0, probe_seconds=1.0, probes=1)
    res = bench_load(ns)
    json.dumps(res)  # plain JSON
    assert res["complete"] and not res["diverged"] and res["agents"] == 4
    assert res["steps"] == 4 * 200
    assert 0.0 <= res["deadline_miss_fraction"] <= 1.0
    assert res["deadline_misses"] == round(res["deadline_miss_fraction"] * res["steps"])
    assert 0.0 < res["data_age_p50_s"] <= res["data_age_p99_s"] <= res["data_age_max_s"]
    # A reliable transport on an ideal network: whatever was owed came.
    assert res["messages_lost_unexplained"] == 0 and res["messages_lost_injected"] == 0
    assert res["messages_expected"] > 0 and res["messages_received"] >= res["messages_expected"]
    assert res["loss_grace_s"] >= 0.01
    for key in ("capacity_hz", "capacity_hz_6"):
        assert res[key] is None or res[key] >= 10.0
    for key in ("capacity_probes", "capacity_probes_6"):
        assert len(res[key]) == 1
        (p,) = res[key]
        assert isinstance(p["passed"], bool) and p["rate_hz"] > 0 and p["messages_lost_unexplained"] == 0
    # The main run counts as a verdict at 100 Hz: the search went on from there.
    assert res["capacity_probes"][0]["rate_hz"] == (200.0 if res["deadline_miss_fraction"] < MISS_LIMIT else 50.0)
    assert res["capacity_probes_6"][0]["rate_hz"] == 100.0
    # The bare pattern's capacity, searched in the same invocation from the same rate, and the ratio.
    (p,) = res["pattern_capacity_probes"]
    assert p["rate_hz"] == 100.0 and 0.0 <= p["deadline_miss_fraction"] <= 1.0 and p["complete"]
    assert res["pattern_capacity_hz"] in (None, 100.0)
    cap, pat = res["capacity_hz"], res["pattern_capacity_hz"]
    assert res["capacity_over_pattern"] == (cap / pat if cap is not None and pat else None)
    assert set(res["targets"]) == {"deadline_miss_fraction", "messages_lost_unexplained", "capacity_over_pattern"}
    assert res["targets"]["messages_lost_unexplained"]["met"] is True
