"""A realtime run overloaded on purpose: every figure of its summary against the agents' own files.

Eight agent processes (the arm team on eleven edges, Algorithm 2, 5 ms of injected
delay) at 8 kHz on a machine of a few cores cannot keep their clocks: they run
late, their messages queue up, the recording falls behind. Whatever the machine
held (the test asserts no rate, no latency), the summary must say what was
measured: each figure equals the one recomputed from the agents' files, and the
figures agree with each other (the held rate with the steps and the stepping time,
misses with the steps taken and their lateness, outages within the stepping,
messages received with those the neighbours published). ``force=True`` runs it
past the realtime admission.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.wire.agentfile import load_agent_file
from sim.net.assemble import diverged_agents, merge_router_outages, outages_after_stepping
from sim.net.launch import launch
from sim.scenario.model import Scenario, load

ROOT = Path(__file__).resolve().parent.parent
TEAM = ROOT / "examples" / "own-arm-team.toml"
EDGES = "[[1,2],[2,3],[3,4],[4,5],[5,6],[6,7],[7,8],[1,4],[5,8],[2,7],[3,6]]"
OVERLOAD = [
    "algorithm.id=2",
    f"graph.edges={EDGES}",
    "network.comm.delay={kind='constant',value=0.005}",
    "run.mode=realtime",
    "run.T=1",
    "run.dt=1.25e-4",  # 8 kHz
    "run.tail_from=0.5",
    "run.timeout_s=20",
]

pytestmark = [pytest.mark.multiprocess, pytest.mark.usefixtures("no_process_left_behind")]


def quiet(_msg: str) -> None:
    pass


@pytest.fixture(scope="module")
def overloaded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Scenario, dict[str, Any], dict[int, Any], Path]:
    """The one overloaded run (with a recording): its scenario, summary, agent files and folder."""
    out = tmp_path_factory.mktemp("overload")
    summ = launch(TEAM, OVERLOAD, out=out, record=True, force=True, log=quiet)
    scn = load(TEAM, OVERLOAD)
    files = {a.id: load_agent_file(out / "agents", a.id) for a in scn.agents}
    assert all(f is not None for f in files.values()), "every agent wrote its file"
    return scn, summ, files, out


def dist(a: np.ndarray) -> dict[str, float | None]:
    a = a[np.isfinite(a)]
    if not a.size:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def cat(files: dict[int, Any], key: str) -> np.ndarray:
    return np.concatenate([np.asarray(f[key], dtype=float) for f in files.values()])


def test_the_realtime_block_is_what_the_agents_measured(overloaded: Any) -> None:
    scn, summ, files, _ = overloaded
    rt = summ["realtime"]
    tick = scn.run.dt
    assert rt["rate_hz"] == 1 / tick
    assert rt["steps"] == sum(len(f["lateness"]) for f in files.values())
    assert rt["steps_due"] == len(files) * scn.run.n_steps
    assert rt["deadline_misses"] == sum(int(f["deadline_misses"]) for f in files.values())
    assert rt["deadline_miss_fraction"] == rt["deadline_misses"] / rt["steps"]
    assert rt["data_age_s"] == dist(cat(files, "ages")) and rt["data_age_values"] == len(cat(files, "ages"))
    assert rt["step_lateness_s"] == dist(cat(files, "lateness"))
    assert "none is skipped" in rt["when_behind"]
    for i, f in files.items():
        a, key = rt["per_agent_steps"][str(i)], str(i)
        taken, wall, misses = len(f["lateness"]), float(f["wall_time_s"]), int(f["deadline_misses"])
        assert a == {
            "steps_due": scn.run.n_steps,
            "steps_taken": taken,
            "missed": misses,
            "stepping_s": wall,
            "steps_per_s": taken / wall,
            "behind_at_end_s": float(f["start_error"][-1]),
        }
        assert rt["per_agent_deadline_misses"][key] == misses
        # The held rate is the agent's updates over the time it spent stepping; every agent here updates at
        # every step, so it is its steps taken over that time: the figure the warning quotes.
        assert rt["per_agent_update_rate_hz"][key] == float(f["update_rate_hz"])
        assert int(f["updates_done"]) == taken and math.isclose(float(f["update_rate_hz"]), taken / wall)
        assert rt["per_agent_start_error_s"][key] == dist(np.asarray(f["start_error"], dtype=float))
        # It ran late and skipped nothing: every step due was taken, and it ended where the run ends.
        assert str(f["status"]) == "done" and taken == scn.run.n_steps == int(f["steps_done"])
        assert 0 <= misses <= taken and len(f["start_error"]) == taken
        # Every step waits until it is due: its stepping lasted at least until its last step was due, and
        # then as far behind as that step started (to the millisecond: wall and monotonic clocks).
        lead = float(f["epoch_wall"]) - float(f["wall_start"])
        assert wall >= lead + (taken - 1) * tick + a["behind_at_end_s"] - 1e-3
        # A step that ended after the next was due (a miss) makes the next one start late (no jitter here).
        late = np.asarray(f["lateness"], dtype=float)
        assert misses - 1 <= int(np.sum(late[1:] > 0))
        # Each step used at most one value per neighbour, and the ages are of values used at steps taken.
        assert len(f["ages"]) <= taken * len(scn.agents[scn.ids.index(i)].neighbours)


def test_the_network_block_counts_what_was_sent_expected_and_received(overloaded: Any) -> None:
    scn, summ, files, _ = overloaded
    net = summ["network"]
    for key, field in [("messages_sent", "sent"), ("messages_received", "received"), ("malformed", "malformed"),
                       ("messages_dropped", "dropped"), ("stale", "stale"), ("implausible", "implausible"),
                       ("duplicate", "duplicate"), ("bytes_sent", "bytes_sent")]:  # fmt: skip
        assert net[key] == sum(int(f[field]) for f in files.values()), key
    published = {i: int(f["updates_done"]) for i, f in files.items()}
    expected = sum(published[j] for a in scn.agents for j in a.neighbours)
    assert net["data_messages_sent"] == sum(published.values())
    assert net["deliveries_expected"] == expected
    assert net["latency_s"] == dist(cat(files, "latency"))
    assert net["messages_received"] <= expected  # never more than the neighbours published
    assert net["messages_sent"] >= net["data_messages_sent"]  # the rest is telemetry
    for f in files.values():
        assert len(f["latency"]) == int(f["received"])  # one latency per message received
        assert int(np.sum(f["link_offered"])) <= int(f["received"])  # the links' counts are of those received
        assert int(np.sum(f["link_delivered"])) <= int(np.sum(f["link_offered"]))
    m = summ["realtime"]["neighbour_messages"]
    assert m == {"expected": expected, "received": net["messages_received"], "sent": net["messages_sent"]}


def test_faults_lie_within_the_agents_stepping(overloaded: Any) -> None:
    _, summ, files, _ = overloaded
    faults, procs = summ["faults"], summ["processes"]
    assert faults["router_outages"] == merge_router_outages(files)
    assert faults["router_outages_after_stepping"] == outages_after_stepping(files)
    assert faults["diverged"] == diverged_agents(files) and faults["agents_lost"] == []
    t0 = min(float(f["wall_start"]) for f in files.values())
    for i, f in files.items():
        start = round(float(f["wall_start"]) - t0, 3)
        assert procs[str(i)]["stepping_s"] == [start, round(start + float(f["wall_time_s"]), 3)]
    for o in faults["router_outages"]:
        spans = [procs[str(i)]["stepping_s"] for i in o["agents"]]
        assert all(a - 1e-3 <= o["start_s"] <= b + 1e-3 for a, b in spans), (o, spans)
        if o["end_s"] is not None:
            assert o["start_s"] <= o["end_s"] <= max(b for _, b in spans) + 1e-3
        assert o["duration_s"] >= 0


def test_the_recording_block_is_what_the_recorder_counted(overloaded: Any) -> None:
    scn, summ, files, out = overloaded
    rec = summ["recording"]
    stats = json.loads((out / "recorder-stats.json").read_text())
    # Telemetry published: every agent's messages that were not its data (no state was non-finite).
    telemetry = sum(int(f["sent"]) - int(f["updates_done"]) for f in files.values())
    assert rec["expected"] == telemetry == len(files) * -(-scn.run.n_steps // scn.run.telemetry_every)
    assert rec["samples"] == int(stats["telemetry_samples"]) <= rec["expected"]
    assert rec["coverage"] == round(min(1.0, rec["samples"] / rec["expected"]), 4)
    assert rec["agents_stepped_until_s"] == max(p["stepping_s"][1] for p in summ["processes"].values())
    assert len(rec["router_outages"]) == len(stats["router_outages"])


def test_the_warnings_say_the_figures_without_contradiction(overloaded: Any) -> None:
    scn, summ, _, _ = overloaded
    rt, warnings = summ["realtime"], summ["warnings"]
    assert not any("held" in w for w in warnings), warnings  # a rate is never said to be held
    missed = [w for w in warnings if "of step deadlines missed" in w]
    over = rt["deadline_miss_fraction"] > scn.run.max_miss_fraction
    assert bool(missed) is over and (summ["degraded"] or not over)
    if over:
        (w,) = missed
        assert f"{100 * rt['deadline_miss_fraction']:.1f} % of step deadlines missed" in w
        assert f"({rt['deadline_misses']} of {rt['steps']} steps taken; {rt['steps_due']} due in T = 1 s)" in w
        per = rt["per_agent_steps"]
        slow = min(per, key=lambda i: per[i]["steps_per_s"])
        a = per[slow]
        assert (
            f"the slowest, agent {slow}, took {a['steps_taken']} of its {a['steps_due']} steps in "
            f"{a['stepping_s']:.3g} s of stepping ({a['steps_per_s']:.0f} steps/s), {a['missed']} of them missed"
        ) in w
        assert "skips no step, it runs late" in w
    m = rt["neighbour_messages"]
    short = [w for w in warnings if "messages the neighbours published" in w]
    assert bool(short) is (m["received"] < 0.99 * m["expected"])
    if short:
        assert f"{m['received']} of the {m['expected']} messages the neighbours published" in short[0]
    for o in summ["faults"]["router_outages"]:
        assert any(f"router outage from t = {o['start_s']:g} s" in w for w in warnings)
    rec = summ["recording"]
    cover = [w for w in warnings if w.startswith("the recording covers")]
    assert bool(cover) is (rec["coverage"] is not None and rec["coverage"] < 0.99)
    if cover:
        assert f"({rec['samples']} of the {rec['expected']} telemetry samples the agents published)" in cover[0]
