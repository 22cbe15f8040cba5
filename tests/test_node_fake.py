"""The agent node's step loop on the in-memory transport: equivalence, wire discipline, bad input, failures."""

from __future__ import annotations

import math
import re
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents import messages as wire
from agents.node import Node, NodeError, NodeSettings, Outcome
from agents.transport import MemoryBus, MemoryTransport, key_matches
from sim.engine import simulate
from sim.launch import assemble, node_settings
from sim.scenario import Scenario, load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SHORT = ["run.T=0.5", "run.tail_from=0.0", "run.sample_dt=0.01", "run.timeout_s=5"]


def scenario(name: str, *sets: str) -> Scenario:
    return load(EXAMPLES / name, [*SHORT, *sets])


def run_nodes(
    scn: Scenario,
    out: Path,
    bus: MemoryBus | None = None,
    settings: NodeSettings | None = None,
    only: list[int] | None = None,
    stop: threading.Event | None = None,
    before: dict[int, list[tuple[str, bytes]]] | None = None,
) -> dict[int, Outcome]:
    """Run one Node per agent (or per id in ``only``), each in a thread, on one bus."""
    bus = bus or MemoryBus()
    settings = settings or node_settings(scn, "t", out_dir=str(out))
    outcomes: dict[int, Outcome] = {}
    errors: list[BaseException] = []

    def one(i: int) -> None:
        tr = bus.transport()
        for key, payload in (before or {}).get(i, []):
            tr.inject(key, payload)
        try:
            outcomes[i] = Node(scn.agent(i), settings, tr, stop.is_set if stop else None).run()
        except BaseException as exc:  # noqa: BLE001 - surfaced below
            errors.append(exc)
        finally:
            tr.close()

    threads = [threading.Thread(target=one, args=(i,)) for i in (only or scn.ids)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert not errors, errors
    return outcomes


@pytest.mark.parametrize(
    ("name", "sets"),
    [
        ("paper.toml", ["algorithm.mode=robust"]),
        ("paper-filter.toml", []),
        ("paper-filter.toml", ["algorithm.coupling=node"]),
    ],
)
def test_lockstep_nodes_reproduce_the_engine(tmp_path: Path, name: str, sets: list[str]) -> None:
    scn = scenario(name, *sets)
    outcomes = run_nodes(scn, tmp_path)
    assert {o.status for o in outcomes.values()} == {"done"}
    res, extra = assemble(scn, tmp_path, 0.0)
    ref = simulate(scn)
    assert res.complete and res.steps_done == scn.run.n_steps
    np.testing.assert_array_equal(res.t, ref.t)
    for field in ("x", "v", "theta_hat", "p", "q", "r", "r_avg"):
        a, b = getattr(res, field), getattr(ref, field)
        if b is None:
            assert a is None
            continue
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=field)
    net = extra["network"]
    deg = sum(len(a.neighbours) for a in scn.agents)
    assert net["messages_received"] == deg * scn.run.n_steps
    assert net["messages_dropped"] == net["malformed"] == 0


@pytest.mark.parametrize(
    ("name", "channel", "other"), [("paper.toml", "pos", "filter"), ("paper-filter.toml", "filter", "pos")]
)
def test_each_algorithm_uses_only_its_own_channel(tmp_path: Path, name: str, channel: str, other: str) -> None:
    scn = scenario(name, "algorithm.mode=robust", "run.T=0.05")
    bus = MemoryBus()
    run_nodes(scn, tmp_path, bus)
    keys = {k for k, _ in bus.log}
    assert any(k.endswith(f"/{channel}") for k in keys)
    assert not any(k.endswith(f"/{other}") for k in keys), "an agent published the other algorithm's channel"
    assert not bus.subscriptions  # every transport closed and withdrew its subscriptions
    # what an agent subscribes to: its neighbours' channel and the statuses, nothing else
    tr = MemoryTransport(MemoryBus())
    spec = scn.agent(3)
    Node(spec, node_settings(scn, "t"), tr)._subscribe()  # noqa: SLF001
    assert sorted(tr.subscriptions) == sorted(
        [wire.key("t", j, channel) for j in spec.neighbours] + [wire.key("t", "*", "status")]
    )
    for key, payload in bus.log:
        if key.endswith(f"/{channel}"):
            msg = wire.decode(payload)
            assert type(msg) is (wire.Position if channel == "pos" else wire.FilterState)
            assert key == wire.key("t", msg.sender, channel)


def test_bad_messages_are_dropped_counted_and_harmless(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scn = scenario("paper-filter.toml")
    k12 = wire.key("t", 2, "filter")  # agent 1 hears agent 2
    with monkeypatch.context() as m:
        m.setattr(wire, "SCHEMA_VERSION", 7)
        future = wire.encode(wire.FilterState(2, 0, 0.0, (9.0, 9.0), (9.0, 9.0), 1.0))
    junk = [
        (k12, b"\xc1not msgpack"),
        (k12, future),  # schema version 7
        (k12, wire.encode(wire.FilterState(2, 0, 0.0, (math.nan, 1.0), (0.0, 0.0), 1.0))),
        (k12, wire.encode(wire.FilterState(2, 0, math.inf, (1.0, 1.0), (0.0, 0.0), 1.0))),
        (k12, wire.encode(wire.FilterState(5, 0, 0.0, (1.0, 1.0), (0.0, 0.0), 1.0))),  # wrong sender for the key
        (k12, wire.encode(wire.Position(2, 0, 0.0, (1.0, 1.0)))),  # the other algorithm's message
        (k12, wire.encode(wire.FilterState(2, 10_000, 0.0, (1.0, 1.0), (0.0, 0.0), 1.0))),  # far future
        (wire.key("t", 2, "status"), b"\x93\x01\x02"),
        (k12, wire.encode(wire.FilterState(2, 0, 0.0, (1.0,), (0.0,), 1.0))),  # another dimension
        (k12, wire.encode(wire.FilterState(2, 0, 0.0, (1.0, 1.0, 1.0), (0.0, 0.0), 1.0))),
        (wire.key("t", 2, "status"), wire.encode(wire.Status(2, 0, 0.0, "ready", "nan"))),  # an unreachable epoch
        (wire.key("t", 2, "status"), wire.encode(wire.Status(2, 0, 0.0, "ready", "1e30"))),
    ]
    assert wire.decode(future).reason == "version"
    outcomes = run_nodes(scn, tmp_path, before={1: junk})
    assert {o.status for o in outcomes.values()} == {"done"}
    res, extra = assemble(scn, tmp_path, 0.0)
    np.testing.assert_allclose(res.x, simulate(scn).x, rtol=0, atol=1e-12)
    with np.load(tmp_path / "agent-1.npz") as f:
        assert int(f["malformed"]) == 9
        assert int(f["foreign"]) == 2
        assert int(f["stale"]) == 1
        assert int(f["dropped"]) == 12
    assert extra["network"]["malformed"] == 9
    assert extra["network"]["messages_dropped"] == 12


def test_missing_agent_fails_the_barrier_naming_it(tmp_path: Path) -> None:
    scn = scenario("paper-filter.toml", "run.timeout_s=0.3")
    outcomes = run_nodes(scn, tmp_path, only=[1, 2, 3, 4, 6])
    for o in outcomes.values():
        assert o.status == "error"
        named = re.search(r"agent\(s\) \[([\d, ]*)\] did not come up", o.detail)
        assert named and named.group(1) == "5", o.detail
    assert (tmp_path / "agent-1.npz").exists()


def test_silent_neighbour_is_a_timeout_naming_it(tmp_path: Path) -> None:
    scn = scenario("paper.toml", "algorithm.mode=robust", "run.timeout_s=0.4")
    bus = MemoryBus()
    ghost = bus.transport()  # agent 4: alive (its token is there) but never publishes
    ghost.declare_token(wire.alive_key("t", 4))
    outcomes = run_nodes(scn, tmp_path, bus, only=[1, 2, 3, 5, 6])
    ghost.close()
    # The agents next to the silent one name it; the others, blocked in turn, name their own silent neighbour.
    assert "no message from neighbour(s) [4] for step 0" in outcomes[3].detail
    assert "no message from neighbour(s) [4] for step 0" in outcomes[5].detail
    assert "no message from neighbour(s) [3] for step 1" in outcomes[2].detail
    assert "no message from neighbour(s) [5] for step 1" in outcomes[6].detail
    assert "lockstep timeout" in outcomes[1].detail
    assert {o.status for o in outcomes.values()} == {"error"}
    states = {wire.decode(p).state for k, p in bus.log if k.endswith("/status")}
    assert states == {"timeout"}
    res, _ = assemble(scn, tmp_path, 0.0)
    assert not res.complete


def test_stop_flag_ends_the_run_and_still_writes_the_files(tmp_path: Path) -> None:
    scn = scenario("paper-filter.toml", "run.T=1000", "run.sample_dt=0.1")
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    outcomes = run_nodes(scn, tmp_path, stop=stop)
    assert {o.status for o in outcomes.values()} <= {"stopped", "error"}
    assert "stopped" in {o.status for o in outcomes.values()}
    res, _ = assemble(scn, tmp_path, 0.0, interrupted=True)
    assert not res.complete
    assert np.isfinite(res.x[0]).all()  # what was run is there
    assert np.isnan(res.x[-1]).all()


def test_divergence_is_reported_like_the_engine(tmp_path: Path) -> None:
    # dt = 0.5 makes forward Euler of the double integrators unstable: they blow past 1e8 quickly.
    scn = scenario("paper-filter.toml", "run.dt=0.5", "run.T=200", "run.sample_dt=1.0")
    ref = simulate(scn)
    assert ref.diverged
    outcomes = run_nodes(scn, tmp_path)
    assert {o.status for o in outcomes.values()} == {"diverged"}
    res, _ = assemble(scn, tmp_path, 0.0)
    assert res.diverged and res.diverged_at == ref.diverged_at
    assert res.steps_done == ref.steps_done
    np.testing.assert_allclose(res.x, ref.x, rtol=0, atol=1e-9)


def test_realtime_nodes_step_on_their_clocks_with_zero_order_hold(tmp_path: Path) -> None:
    scn = scenario("paper-filter.toml", "run.mode=realtime", "run.T=0.3", "run.dt=1e-2", "run.sample_dt=1e-2")
    outcomes = run_nodes(scn, tmp_path)
    assert {o.status for o in outcomes.values()} == {"done"}
    res, extra = assemble(scn, tmp_path, 0.0)
    assert res.complete and np.isfinite(res.x).all()
    rt = extra["realtime"]
    assert rt["steps"] == 6 * scn.run.n_steps
    # zero-order hold: a neighbour's value is always older than the step that uses it
    assert rt["data_age_s"]["p50"] > 0 and rt["data_age_s"]["max"] >= rt["data_age_s"]["p50"]


def test_settings_reject_bad_values() -> None:
    base = NodeSettings("r", 1e-3, 10, 1, (1, 2))
    for change in ({"time_mode": "fast"}, {"session_mode": "router"}, {"dt": 0.0}, {"run_id": "a/b"}, {"timeout_s": 0}):
        with pytest.raises(ValueError):
            replace(base, **change)
    with pytest.raises(ValueError, match="not among"):
        Node(load(EXAMPLES / "paper.toml").agent(1), base.__class__("r", 1e-3, 10, 1, (2, 3)), MemoryBus().transport())


def test_key_matching() -> None:
    assert key_matches("hetdat/r/agent/*/status", "hetdat/r/agent/3/status")
    assert not key_matches("hetdat/r/agent/*/status", "hetdat/r/agent/3/pos")
    assert key_matches("hetdat/r/**", "hetdat/r/agent/3/pos")
    assert key_matches("hetdat/r/alive/*", "hetdat/r/alive/12")
    assert not key_matches("hetdat/r/alive/*", "hetdat/r/alive")


def test_a_duplicate_message_is_dropped_as_stale_and_changes_nothing(tmp_path: Path) -> None:
    from agents.agent import AgentStepper, NeighbourFilter

    scn = scenario("paper-filter.toml")
    st = {i: AgentStepper(scn.agent(i), scn.run.dt) for i in scn.ids}
    at0 = {i: NeighbourFilter(list(a.p), list(a.q), a.filter_gain()) for i, a in st.items()}
    two = st[2]
    two.step_alg2([at0[j] for j in scn.agent(2).neighbours])
    step1 = wire.encode_filter(2, 1, two.t, two.p, two.q, two.filter_gain())  # what agent 2 will send at step 1
    # Agent 1 finds two copies of agent 2's step-1 message queued before anything else. While it
    # waits for step 0 it buffers the first and drops the second (that step is already held); the
    # one agent 2 then really sends comes after step 1 was used, and is dropped too.
    k12 = wire.key("t", 2, "filter")
    outcomes = run_nodes(scn, tmp_path, before={1: [(k12, step1), (k12, step1)]})
    assert {o.status for o in outcomes.values()} == {"done"}
    res, _ = assemble(scn, tmp_path, 0.0)
    np.testing.assert_array_equal(res.x, simulate(scn).x)  # the copies were the real message: no change
    with np.load(tmp_path / "agent-1.npz") as f:
        assert int(f["stale"]) == 2
        assert int(f["malformed"]) == int(f["foreign"]) == 0
    with np.load(tmp_path / "agent-3.npz") as f:
        assert int(f["stale"]) == 0  # nobody else saw a copy


def test_node_error_is_a_runtime_error() -> None:
    assert issubclass(NodeError, RuntimeError)


def test_fast_encoders_write_the_bytes_of_encode() -> None:
    pos = wire.Position(3, 7, 0.007, (1.5, -2.25))
    filt = wire.FilterState(3, 7, 0.007, (1.5, -2.25), (0.125, 4.0), 9.5)
    assert wire.encode_position(3, 7, 0.007, [1.5, -2.25]) == wire.encode(pos)
    assert wire.encode_filter(3, 7, 0.007, [1.5, -2.25], [0.125, 4.0], 9.5) == wire.encode(filt)


def test_decode_record_decides_as_decode() -> None:
    import msgpack

    filt = wire.FilterState(2, 5, 0.005, (1.0, 2.0), (0.5, 0.25), 3.0)
    rec = wire.decode_record(wire.encode(filt), wire.FilterState)
    assert type(rec) is wire.FilterRecord and tuple(rec) == (2, 5, 0.005, (1.0, 2.0), (0.5, 0.25), 3.0)
    pos = wire.decode_record(wire.encode(wire.Position(2, 5, 0.005, (1.0, 2.0))), wire.Position)
    assert type(pos) is wire.PositionRecord and pos.x == (1.0, 2.0)
    # integers where floats belong: valid for decode, so a record with floats
    body = [wire.SCHEMA_VERSION, "filter", 2, 5, 0, [1, 2], [0.5, 0.25], 3]
    rec = wire.decode_record(msgpack.packb(body), wire.FilterState)
    assert type(rec) is wire.FilterRecord and rec.p == (1.0, 2.0) and type(rec.t) is float
    # everything decode rejects is rejected the same way; another type is returned as decoded
    bad = [
        b"\xc1not msgpack",
        wire.encode(wire.FilterState(2, 0, 0.0, (math.nan, 1.0), (0.0, 0.0), 1.0)),
        wire.encode(wire.FilterState(2, 0, 0.0, (1.0, 1.0), (0.0, -math.inf), 1.0)),
        wire.encode(wire.FilterState(2, 0, 0.0, (1.0, 1.0), (0.0, 0.0), math.inf)),
        msgpack.packb([*body[:5], [True, 2.0], *body[6:]]),
        msgpack.packb([7, *body[1:]]),
        msgpack.packb(body[:-1]),  # no beta
        msgpack.packb([*body, 1.0]),  # a value too many
        msgpack.packb(dict(zip(("schema", "type", "sender", "step", "t", "p", "q", "beta"), body, strict=True))),
    ]
    for payload in bad:
        assert wire.decode_record(payload, wire.FilterState) == wire.decode(payload)
        assert isinstance(wire.decode(payload), wire.Rejected)
    other = wire.encode(wire.Position(2, 0, 0.0, (1.0, 1.0)))
    assert wire.decode_record(other, wire.FilterState) == wire.decode(other)
    # finite components whose sum overflows are still valid
    huge = wire.FilterState(2, 0, 0.0, (1e308, 1e308), (0.0, 0.0), 1.0)
    assert wire.decode_record(wire.encode(huge), wire.FilterState).p == (1e308, 1e308)
