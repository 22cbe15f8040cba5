"""The agent node on the in-memory transport: equivalence with the engine, wire discipline, bad input, failures.

Equivalence covers ideal links, impaired ones (delay, loss, bursts, duplicates, reordering, noise,
sampling, staleness) and control periods and offsets, through :func:`equivalence.check_equivalent`;
counters are asserted exactly where they do not depend on timing (resends are off unless tested).
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from equivalence import STATES, check_equivalent

from agents.channel.models import ChannelModel, Delay, Link, Loss
from agents.node import incoming as receiver
from agents.node.endings import NodeError
from agents.node.process import Node, Outcome
from agents.node.settings import NodeSettings
from agents.transport.interface import key_matches
from agents.transport.memory import MemoryBus, MemoryTransport
from agents.wire import messages as wire
from sim.engine.batch import simulate
from sim.net.assemble import assemble
from sim.net.cmdline import node_settings
from sim.scenario.model import Scenario, load, with_options
from tests.npz import read_npz

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SHORT = ["run.T=0.5", "run.tail_from=0.0", "run.sample_dt=0.01", "run.timeout_s=5"]


def scenario(name: str, *sets: str) -> Scenario:
    return load(EXAMPLES / name, [*SHORT, *sets])


def settings_for(scn: Scenario, out: Path, **changes: object) -> NodeSettings:
    """The run's node settings; by default no resends, so that every counter is exact."""
    return replace(node_settings(scn, "t", out_dir=str(out)), **{"resend_s": 3600.0, **changes})


def run_nodes(
    scn: Scenario,
    out: Path,
    bus: MemoryBus | None = None,
    settings: NodeSettings | None = None,
    only: list[int] | None = None,
    stop: threading.Event | None = None,
    before: dict[int, list[tuple[str, bytes]] | list[tuple[str, bytes, int]]] | None = None,
    transport: dict[int, Callable[[MemoryBus], MemoryTransport]] | None = None,
) -> dict[int, Outcome]:
    """Run one Node per agent (or per id in ``only``), each in a thread, on one bus."""
    bus = bus or MemoryBus()
    settings = settings or settings_for(scn, out)
    outcomes: dict[int, Outcome] = {}
    errors: list[BaseException] = []

    def one(i: int) -> None:
        tr = (transport or {}).get(i, MemoryTransport)(bus)
        for key, payload, *source in (before or {}).get(i, []):
            tr.inject(key, payload, source=source[0] if source else 0)
        try:
            outcomes[i] = Node(scn.agent(i), settings, tr, stop.is_set if stop else None).run()
        except BaseException as exc:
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
    assert net["malformed"] == net["stale"] == 0
    assert net["messages_dropped"] == 0  # without resends (timing) every counter is exact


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
    Node(spec, node_settings(scn, "t"), tr)._subscribe()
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
        assert int(f["duplicate"]) == 0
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


def test_a_duplicate_message_is_dropped_as_duplicate_and_changes_nothing(tmp_path: Path) -> None:
    from agents.model.stepper import AgentStepper, NeighbourFilter

    scn = scenario("paper-filter.toml")
    st = {i: AgentStepper(scn.agent(i), scn.run.dt) for i in scn.ids}
    at0 = {i: NeighbourFilter(list(a.p), list(a.q), a.filter_gain()) for i, a in st.items()}
    two = st[2]
    two.step_alg2([at0[j] for j in scn.agent(2).neighbours])
    step1 = wire.encode_filter(2, 1, two.t, two.p, two.q, two.filter_gain())  # what agent 2 will send at step 1
    # Agent 1 finds two copies of agent 2's step-1 message queued before anything else. While it
    # waits for step 0 it buffers the first and drops the second (that step has arrived already); the
    # one agent 2 then really sends is a third arrival of step 1, and is dropped too.
    k12 = wire.key("t", 2, "filter")
    sid = 12345  # the copies carry agent 2's session identity, as a copy of its own publication does
    outcomes = run_nodes(
        scn,
        tmp_path,
        before={1: [(k12, step1, sid), (k12, step1, sid)]},
        transport={2: lambda bus: MemoryTransport(bus, session_id=sid)},
    )
    assert {o.status for o in outcomes.values()} == {"done"}
    res, _ = assemble(scn, tmp_path, 0.0)
    np.testing.assert_array_equal(res.x, simulate(scn).x)  # the copies were the real message: no change
    with np.load(tmp_path / "agent-1.npz") as f:
        assert int(f["duplicate"]) == 2
        assert int(f["stale"]) == int(f["malformed"]) == int(f["foreign"]) == 0
        assert int(f["received"]) == 2 * scn.run.n_steps  # each step of each neighbour once
    with np.load(tmp_path / "agent-3.npz") as f:
        assert int(f["stale"]) == 0  # nobody else saw a copy
        assert int(f["received"]) == 2 * scn.run.n_steps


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


# --------------------------------------------------------------------------- impairments and control periods
def impaired(
    scn: Scenario,
    model: ChannelModel,
    period: dict[int, int],
    offset: dict[int, int],
    own: dict[tuple[int, int], ChannelModel] | None = None,
    seed: int = 7,
) -> Scenario:
    """``scn`` with every incoming link under ``model`` (``own``: per (from, to)) and control periods, by hand.

    The boundary layer is widened by the slowest period: an update every P steps is a step of P dt.
    """
    scn = with_options(scn, eps=scn.options.eps * max(period.values(), default=1))
    agents = []
    for a in scn.agents:
        links = tuple(
            Link(a.channel, j, a.id, (own or {}).get((j, a.id), model), seed, period.get(j, 1), offset.get(j, 0))
            for j in a.neighbours
        )
        agents.append(replace(a, incoming=links, period=period.get(a.id, 1), offset=offset.get(a.id, 0)))
    return replace(scn, agents=tuple(agents))


PERIOD, OFFSET = {2: 2, 3: 2, 6: 3}, {2: 1, 3: 4, 6: 2}
IMPAIRED = {
    "alg2-edge": (
        "paper-filter.toml",
        [],
        ChannelModel(
            delay=Delay("uniform", low=0.0, high=0.01),
            loss=Loss("gilbert-elliott", p=0.05, r=0.3),
            duplicate=0.2,
            reorder=True,
            stale_after=0.008,
        ),
    ),
    "alg2-node": (
        "paper-filter.toml",
        ["algorithm.coupling=node"],
        ChannelModel(delay=Delay("normal", mean=0.003, std=0.002), loss=Loss("bernoulli", p=0.1), duplicate=0.1),
    ),
    "alg1": (
        "paper.toml",
        ["algorithm.mode=robust"],
        ChannelModel(
            delay=Delay("constant", value=0.004),
            loss=Loss("bernoulli", p=0.1),
            noise_std=0.05,
            every=5,  # coprime to the senders' periods: every link measures
            stale_after=0.01,
        ),
    ),
}


@pytest.mark.parametrize("case", list(IMPAIRED))
def test_impaired_lockstep_nodes_reproduce_the_engine(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    name, sets, model = IMPAIRED[case]
    half = replace(model, loss=Loss("bernoulli", p=0.5), stale_after=math.inf)
    scn = impaired(scenario(name, *sets, "run.T=2", "run.timeout_s=20"), model, PERIOD, OFFSET, {(3, 4): half})
    if case == "alg2-edge":
        monkeypatch.setattr(receiver, "CHUNK", 333)  # schedule chunks of their own, unlike the engine's
    eq = check_equivalent(scn)
    assert eq.result.complete and not eq.reference.diverged
    for field in STATES:
        a, b = getattr(eq.result, field), getattr(eq.reference, field)
        if b is not None:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=field)
    assert eq.max_diff <= 1e-9
    assert eq.counts_equal, eq.counts_diff()
    c = eq.counts
    assert c.lost.sum() > 0 and (c.offered > 0).all()  # the impairments did something, on every link
    if case != "alg1":  # random delays: copies overtake each other
        assert c.discarded_old.sum() > 0
    if case != "alg2-node":
        assert c.stale_steps.sum() > 0
    assert all(int(f["malformed"]) == int(f["stale"]) == int(f["foreign"]) == 0 for f in eq.files.values())


@pytest.mark.parametrize(("name", "sets"), [("paper.toml", ["algorithm.mode=robust"]), ("paper-filter.toml", [])])
def test_every_impairment_at_zero_is_todays_run_bit_for_bit(tmp_path: Path, name: str, sets: list[str]) -> None:
    zero = ChannelModel(
        delay=Delay("uniform", low=0.0, high=0.0),
        loss=Loss("gilbert-elliott", p=0.0, r=1.0, loss_bad=1.0, loss_good=0.0),
        duplicate=0.0,
        reorder=True,
        stale_after=1e9,  # finite: not the ideal model, so both sides take their impaired paths
    )
    assert not zero.ideal
    plain = scenario(name, *sets)
    scn = impaired(plain, zero, {}, {})
    assert not any(lk.ideal for lk in scn.links())
    outcomes = run_nodes(scn, tmp_path)
    assert {o.status for o in outcomes.values()} == {"done"}
    res, _ = assemble(scn, tmp_path, 0.0)
    today = simulate(plain)  # the engine's ideal path, untouched by impairments
    for field in STATES:
        if getattr(today, field) is not None:
            np.testing.assert_array_equal(getattr(res, field), getattr(today, field), err_msg=field)
    n = scn.run.n_steps
    for i in scn.ids:
        with np.load(tmp_path / f"agent-{i}.npz") as f:
            assert (f["link_offered"] == n).all() and (f["link_delivered"] == n).all()
            assert (f["link_lost"] == 0).all() and (f["link_stale_steps"] == 0).all()
            assert (f["link_delay_hist"][:, 0] == n).all()


def test_the_agent_file_holds_the_links_and_the_timing(tmp_path: Path) -> None:
    from agents.channel.counts import HIST_BINS

    scn = impaired(scenario("paper-filter.toml", "run.T=0.1"), IMPAIRED["alg2-edge"][2], PERIOD, OFFSET)
    run_nodes(scn, tmp_path)
    for a in scn.agents:
        with np.load(tmp_path / f"agent-{a.id}.npz") as f:
            deg = len(a.neighbours)
            assert f["link_src"].dtype == f["link_dst"].dtype == np.int64
            assert f["link_src"].tolist() == list(a.neighbours) and f["link_dst"].tolist() == [a.id] * deg
            for name in ("offered", "lost", "delivered", "duplicated", "discarded_old", "stale_intervals"):
                assert f[f"link_{name}"].shape == (deg,) and f[f"link_{name}"].dtype == np.int64
            assert f["link_stale_steps"].dtype == f["link_delay_sum_ns"].dtype == np.int64
            assert f["link_delay_max"].shape == (deg,) and f["link_delay_max"].dtype == np.float64
            assert f["link_delay_hist"].shape == (deg, HIST_BINS)
            assert f["duplicate"].dtype == f["period"].dtype == f["offset"].dtype == np.int64
            assert (int(f["period"]), int(f["offset"])) == (a.period, a.offset)
            assert f["update_rate_hz"].dtype == np.float64 and float(f["update_rate_hz"]) > 0
            assert f["start_error"].dtype == np.float32 and f["start_error"].shape == (0,)  # lockstep
            assert f["link_stale_log"].dtype == np.int64 and f["link_stale_log"].shape[1:] == (3,)


class LossyTransport(MemoryTransport):
    """Drops one publication: agent 4's filter message of step 50, the first time it is sent."""

    def __init__(self, bus: MemoryBus) -> None:
        super().__init__(bus)
        self.dropped = False

    def publish(self, key: str, payload: bytes, resend: bool = False) -> None:
        if not self.dropped and key.endswith("/4/filter") and wire.decode(payload).step == 50:
            self.dropped = True
            return
        super().publish(key, payload, resend)


def test_a_message_the_transport_lost_is_resent_and_the_run_is_unchanged(tmp_path: Path) -> None:
    scn = scenario("paper-filter.toml", "run.T=0.2")
    settings = settings_for(scn, tmp_path, resend_s=0.05)
    outcomes = run_nodes(scn, tmp_path, settings=settings, transport={4: LossyTransport})
    assert {o.status for o in outcomes.values()} == {"done"}
    res, _ = assemble(scn, tmp_path, 0.0)
    np.testing.assert_array_equal(res.x, simulate(scn).x)
    files = {i: read_npz(tmp_path / f"agent-{i}.npz") for i in scn.ids}
    assert int(files[4]["resent"]) >= 2  # its last two: steps 50 and 51
    for i in (3, 5):  # the neighbours that waited for step 50
        assert int(files[i]["received"]) == 2 * scn.run.n_steps
        # The resent step 51 had come already: a resent copy, counted apart; duplicate stays exact.
        assert int(files[i]["resend_copies"]) >= 1
        assert int(files[i]["duplicate"]) == 0
        assert int(files[i]["stale"]) == 0


def test_realtime_nodes_apply_delays_loss_periods_skew_and_jitter(tmp_path: Path) -> None:
    scn = scenario("paper-filter.toml", "run.mode=realtime", "run.T=0.4", "run.dt=1e-2", "run.sample_dt=1e-2")
    model = ChannelModel(delay=Delay("constant", value=0.02), loss=Loss("bernoulli", p=0.2), stale_after=0.2)
    scn = impaired(scn, model, {2: 2}, {})
    scn = replace(
        scn,
        agents=tuple(
            replace(a, clock_skew={3: 0.5}.get(a.id, 0.0), jitter={4: 0.002}.get(a.id, 0.0)) for a in scn.agents
        ),
    )
    outcomes = run_nodes(scn, tmp_path)
    assert {o.status for o in outcomes.values()} == {"done"}
    res, extra = assemble(scn, tmp_path, 0.0)
    assert res.complete and np.isfinite(res.x).all()
    n = scn.run.n_steps
    files = {i: read_npz(tmp_path / f"agent-{i}.npz") for i in scn.ids}
    for f in files.values():
        assert f["start_error"].shape == (n,) and f["start_error"].dtype == np.float32
        assert len(f["lateness"]) == n
        offered, lost = f["link_offered"], f["link_lost"]
        delivered = f["link_delivered"]
        assert (lost + delivered <= offered).all()
        # every copy used was held back by its 20 ms, on top of the transport's latency
        copies = delivered + f["link_duplicated"]
        assert (f["link_delay_sum_ns"] == copies * 20_000_000).all()
        assert np.isclose(f["link_delay_max"][copies > 0], 0.02).all()
        assert (f["ages"] >= 0.02 - 1e-6).all()
        for src, off in zip(f["link_src"].tolist(), offered.tolist(), strict=True):
            # a neighbour's messages arrive up to the end of this agent's run: about n / period of them
            assert off <= -(-n // (2 if src == 2 else 1))
    offered = sum(int(f["link_offered"].sum()) for f in files.values())
    lost = sum(int(f["link_lost"].sum()) for f in files.values())
    assert offered > 100 and 0.05 < lost / offered < 0.4  # p = 0.2
    assert files[2]["period"] == 2
    # Agent 2 updates every other step (half the updates of the others in as much time, whatever the
    # load); how fast agent 3's and how jittered agent 4's clock run depends on the load of the machine,
    # so StepClock is tested on its own.
    assert int(files[2]["steps_done"]) == n
    assert all(math.isfinite(float(f["update_rate_hz"])) and float(f["update_rate_hz"]) > 0 for f in files.values())


def test_the_realtime_clock_runs_skewed_and_jittered_but_never_backwards() -> None:
    from agents.node.realtime import ClockJitter, StepClock

    plain = StepClock(100.0, 0.01)
    assert [plain.target(k) for k in range(3)] == [100.0, 100.01, 100.02]
    fast = StepClock(100.0, 0.01, skew=0.25)
    assert fast.due(10) == 100.0 + 10 * (0.01 / 1.25)  # its clock runs 1.25 times as fast as real time
    jit = ClockJitter(3, 4, 0.004)
    shaky = StepClock(100.0, 0.01, jitter=jit)
    targets = [shaky.target(k) for k in range(2000)]
    assert all(b >= a for a, b in zip(targets, targets[1:], strict=False))  # never before the previous step
    late = np.array(targets) - np.array([shaky.due(k) for k in range(2000)])
    drawn = np.array([jit(k) for k in range(2000)])
    assert np.mean(np.isclose(late, drawn, rtol=0, atol=1e-12)) > 0.9  # but a step drawn before the previous one
    assert 0.0035 < drawn.std() < 0.0045


class _Declaring(MemoryTransport):
    """Notes, in order, every publisher declared and every publication."""

    def __init__(self, bus: MemoryBus) -> None:
        super().__init__(bus)
        self.calls: list[tuple[str, str]] = []

    def declare_publisher(self, key: str) -> None:
        self.calls.append(("declare", key))

    def publish(self, key: str, payload: bytes, resend: bool = False) -> None:
        self.calls.append(("publish", key))
        super().publish(key, payload, resend)


def test_publishers_are_declared_before_the_first_publication_and_flushes_are_spread(tmp_path: Path) -> None:
    # A publisher declared at its first publication cost a realtime run's first steps tens of milliseconds
    # each, and agents that flush in the same step each second make a burst: neither may come back.
    scn = scenario("paper-filter.toml")
    made: dict[int, _Declaring] = {}

    def transport(i: int) -> Callable[[MemoryBus], MemoryTransport]:
        def make(bus: MemoryBus) -> MemoryTransport:
            made[i] = _Declaring(bus)
            return made[i]

        return make

    outcomes = run_nodes(scn, tmp_path, transport={i: transport(i) for i in scn.ids})
    assert {o.status for o in outcomes.values()} == {"done"}
    for i, tr in made.items():
        declared = [k for what, k in tr.calls if what == "declare"]
        assert set(declared) == {wire.key("t", i, "filter"), wire.key("t", i, "telemetry"), wire.key("t", i, "status")}
        first_pub = next(n for n, (what, _) in enumerate(tr.calls) if what == "publish")
        assert all(what == "declare" for what, _ in tr.calls[: len(declared)]) and first_pub >= len(declared)
    settings = settings_for(scn, tmp_path)
    firsts = [Node(scn.agent(i), settings, MemoryBus().transport()).trajectory.first_flush_s() for i in scn.ids]
    assert len(set(firsts)) == len(firsts)
    assert all(0.5 * settings.flush_s <= f <= settings.flush_s for f in firsts)


class _Slow(MemoryTransport):
    """An agent that sees the others' tokens only ``after`` seconds after its first look: it is ready that late."""

    after = 1.0

    def __init__(self, bus: MemoryBus) -> None:
        super().__init__(bus)
        self._first: float | None = None

    def alive(self, key_expr: str) -> set[str]:
        self._first = self._first or time.monotonic()
        return super().alive(key_expr) if time.monotonic() - self._first >= self.after else set()


def test_realtime_readies_are_repeated_at_growing_intervals_while_an_agent_is_late(tmp_path: Path) -> None:
    # Repeated every 50 ms, n agents' readies were n^2 deliveries 20 times a second until the last agent
    # was ready: with 32 agents a router backlog that held up the run's first data by up to 0.2 s.
    scn = scenario("paper-filter.toml", "run.mode=realtime", "run.T=0.05", "run.dt=1e-2", "run.sample_dt=1e-2")
    bus = MemoryBus()
    readies: dict[int, int] = {}
    lock = threading.Lock()
    real = bus.deliver

    def count(key: str, payload: bytes, sent: float, resend: bool = False, source: int = 0) -> None:
        msg = wire.decode(payload)
        if isinstance(msg, wire.Status) and msg.state == "ready":
            with lock:
                readies[msg.sender] = readies.get(msg.sender, 0) + 1
        real(key, payload, sent, resend, source)

    bus.deliver = count  # type: ignore[method-assign]
    late = scn.ids[-1]
    outcomes = run_nodes(scn, tmp_path, bus=bus, transport={late: _Slow})
    assert {o.status for o in outcomes.values()} == {"done"}
    # The early agents waited about 1.25 s for the late one's ready and the margin: 0, 0.05, 0.15, 0.35
    # and 0.75 s, then 1.55 s if the wait ran long; 25 times at a fixed 50 ms.
    early = [readies[i] for i in scn.ids if i != late]
    assert all(3 <= n <= 7 for n in early), readies
