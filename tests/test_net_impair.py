"""Impairments across processes over Zenoh: lockstep equals the engine, counts included; realtime delays.

Each case runs one OS process per agent through :func:`equivalence.check_equivalent`
(the same check as the in-memory tests), for both algorithms, every kind of agent,
through the router and peer to peer.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from equivalence import check_equivalent

from sim.net.launch import launch

ROOT = Path(__file__).resolve().parent.parent
IMPAIRED = ROOT / "examples" / "impaired.toml"
SHORT = ["run.T=0.5", "run.tail_from=0.2"]
# Algorithm 1 on the sensing channel: delay, occlusion bursts, noise, a fresh measurement every 3 steps;
# a wide boundary layer, since the adaptation drifts under sensing noise at the automatic width.
SENSING = [
    "algorithm.id=1",
    "algorithm.eps=0.5",
    "network.sensing.delay.kind=uniform",
    "network.sensing.delay.low=0.0",
    "network.sensing.delay.high=0.004",
    "network.sensing.loss.kind=gilbert-elliott",
    "network.sensing.loss.p=0.05",
    "network.sensing.loss.r=0.3",
    "network.sensing.every=3",
    "network.sensing.stale_after=0.01",
]
COMM_EXTRA = ["network.comm.duplicate=0.1", "network.comm.reorder=true", "network.comm.stale_after=0.03"]
PERIODS = [f"agents.{i}.period={p}" for i, p in zip(range(1, 7), (2, 2, 3, 3, 2, 2), strict=True)]
# The digital time model: every controller at 1 kHz (run.control_period_s) on plants integrated at
# dt = 0.25 ms, sub-stepped four times between updates, measuring every 2 ms (network.sensing.every_s).
DIGITAL = [
    "run.T=0.25",
    "run.tail_from=0.1",
    "run.dt=2.5e-4",
    "run.control_period_s=0.001",
    "algorithm.id=1",
    "algorithm.eps=0.5",
    "network.sensing.every_s=0.002",
    "network.sensing.loss.p=0.1",
    "network.sensing.noise.std=0.001",
]

pytestmark = pytest.mark.multiprocess


@pytest.mark.parametrize(
    ("sets", "topology"),
    [
        (SHORT, "router"),
        (SHORT + COMM_EXTRA, "peer"),
        (SHORT + SENSING, "router"),
        (SHORT + PERIODS + ["agents.1.offset=1", "agents.4.offset=2"], "router"),
        (DIGITAL, "router"),
    ],
    ids=["comm-router", "comm-dup-reorder-stale-peer", "sensing-router", "periods-router", "digital-substeps-router"],
)
def test_impaired_lockstep_across_processes_equals_the_engine_with_equal_counts(sets, topology):
    eq = check_equivalent((IMPAIRED, sets), transport=topology)
    assert eq.result.complete
    assert eq.max_diff == 0.0  # bit for bit (the requirement is 1e-9)
    assert eq.counts_equal, eq.counts_diff()
    assert eq.reference.link_counts.lost.sum() > 0


def test_every_agent_at_period_k_reports_its_rate_and_equals_the_engine(tmp_path):
    sets = SHORT + [f"agents.{i}.period=4" for i in range(1, 7)]
    summ = launch(IMPAIRED, sets, out=tmp_path, record=False, figure=False, log=lambda m: None)
    assert summ["complete"]
    assert all(c["period"] == 4 and c["update_rate_hz"] == pytest.approx(250.0) for c in summ["control"].values())
    eq = check_equivalent((IMPAIRED, sets), transport="router")
    assert eq.max_diff == 0.0 and eq.counts_equal


def test_a_realtime_run_holds_messages_for_the_injected_delay(tmp_path):
    delay = 0.02
    sets = [
        "run.T=1.0",
        "run.tail_from=0.5",
        "run.mode=realtime",
        "network.comm.delay.kind=constant",
        f"network.comm.delay.value={delay}",
        "network.comm.loss.p=0.0",
        "network.comm.loss.kind=bernoulli",
        "network.comm.stale_after=1.0",
        "network.links=[]",
    ]
    summ = launch(IMPAIRED, sets, out=tmp_path, record=False, figure=False, log=lambda m: None)
    assert summ["complete"]
    age = summ["realtime"]["data_age_s"]
    latency = summ["network"]["latency_s"]
    late = summ["realtime"]["step_lateness_s"]["p99"]
    # The data an agent uses is at least the injected delay old, plus what the transport took and up to
    # a step of waiting for the next step to start, and how late the steps started (this machine's, measured:
    # at least 10 ms of it allowed, as much as a loaded machine's steps took).
    assert age["p50"] >= delay
    assert age["p50"] <= delay + latency["p99"] + 2 * 1e-3 + max(0.01, late)
    # The applied delays' median, from the summary's log histogram: the upper edge of its bin (50 a decade).
    assert delay <= summ["impairments"]["comm"]["delay_s"]["p50"] <= delay * 10 ** (1 / 50)
