"""Lockstep lookahead: several steps' states in one message where every link has a positive smallest delay.

A sender whose outgoing links all take at least D >= 1 steps sends its states in
batches of up to D (:mod:`agents.node.lockstep`); the run must stay exactly the
engine's, with loss, duplicates and a link of D = 0 mixed in, over the in-memory
bus and over a Zenoh router; the receiver must take a batch's future steps up to
the lookahead and refuse hostile batches by reason (too long, misaligned, out of
its sender's bounds, non-finite inside, of another dimension, beyond the
lookahead, over the size, of the old schema); a batch the transport lost is
resent from the sender's last messages.
"""

from __future__ import annotations

import math
import threading
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agents.channel.models import ChannelModel, Delay, Link
from agents.node.endings import Conflict
from agents.node.lockstep import batch_cap, batch_sizes, min_delay_steps, resend_depth
from agents.node.process import Node
from agents.node.realtime_receiver import receiver_for
from agents.node.receiver import Receiver
from agents.transport.interface import Delivery
from agents.transport.memory import MemoryBus, MemoryTransport
from agents.wire import messages as wire
from router.server import MAX_PUT_BYTES
from sim.engine.batch import simulate
from sim.net.assemble import assemble
from sim.net.cmdline import node_settings
from sim.scenario.model import Scenario, load
from tests.equivalence import check_equivalent, max_state_diff

ARM = Path(__file__).resolve().parent / "data" / "arm-team.toml"
# Algorithm 2 (filter states are the messages), 1 ms comm delay at dt = 0.25 ms: D = 4 steps on every link
# but 2 -> 3, whose delay is 0 (agent 2 then sends one state per message); loss and duplicates on.
SETS = [
    "algorithm.id=2",
    "run.T=0.3",
    "run.dt=2.5e-4",
    "run.tail_from=0",
    "run.timeout_s=20",
    "network.comm.delay.value=0.001",
    'network.comm.loss={kind="bernoulli",p=0.1}',
    "network.comm.duplicate=0.1",
    'network.links=[{from=2,to=3,channel="comm",delay={kind="constant",value=0.0}}]',
]
# A delay with jitter above a floor (uniform on [1.2, 4] ms: D = 5) and an agent that updates every other step.
JITTER = [*SETS[:5], 'network.comm.delay={kind="uniform",low=0.0012,high=0.004}', *SETS[6:8], "agents.3.period=2"]


def arm(sets: list[str]) -> Scenario:
    return load(ARM, sets)


def expected_batches(scn: Scenario) -> dict[int, int]:
    return dict(node_settings(scn, "t").batch)


# --------------------------------------------------------------------------- the sizes
def link(delay: Delay, src: int = 1, dst: int = 2, period: int = 1) -> Link:
    return Link("comm", src, dst, ChannelModel(delay=delay), src_period=period)


@pytest.mark.parametrize(
    ("delay", "steps"),
    [
        (Delay("constant", value=0.0), 0),
        (Delay("constant", value=0.001), 4),
        (Delay("constant", value=0.0011), 5),
        (Delay("uniform", low=0.0005, high=0.003), 2),
        (Delay("uniform", low=0.0, high=0.003), 0),
        (Delay("normal", mean=0.02, std=0.005), 0),  # truncated at 0: any delay down to 0 can be drawn
        (Delay("normal", mean=0.002, std=0.0), 8),
        (Delay("pareto", scale=0.001, shape=2.0), 4),  # a draw ulps below the scale still rounds to 4 steps
        (Delay("pareto", scale=0.002, shape=2.0, cap=0.0005), 2),
        (Delay("empirical", samples=(0.003, 0.0015, 0.01)), 6),
    ],
)
def test_the_smallest_delay_in_steps_is_the_distributions_floor(delay: Delay, steps: int) -> None:
    assert min_delay_steps(link(delay), 2.5e-4) == steps


def test_a_sender_batches_by_its_smallest_outgoing_delay_its_period_and_the_size_bound() -> None:
    d4, d8 = Delay("constant", value=0.001), Delay("constant", value=0.002)
    links = [link(d4, 1, 2), link(d8, 1, 3), link(d8, 2, 1), link(Delay(), 3, 1), link(d8, 4, 1, period=3)]
    periods = {1: 1, 2: 1, 3: 1, 4: 3, 5: 1}
    # 1: min(4, 8); 2: 8; 3: a link of D = 0 keeps one state per message; 4: 8 // 3; 5: no outgoing link.
    assert batch_sizes(links, 2.5e-4, periods) == {1: 4, 2: 8, 3: 1, 4: 2, 5: 1}
    assert batch_sizes(links, 2.5e-4, periods, cap=3) == {1: 3, 2: 3, 3: 1, 4: 2, 5: 1}
    # The largest batch of the largest numbers fits the wire's bound, itself well under the router's.
    assert wire.BATCH_MAX_BYTES * 4 < MAX_PUT_BYTES
    for alg, dim in ((2, 2), (1, 2), (2, 40), (1, 300)):
        n = batch_cap(alg, dim)
        enc = wire.encode_filters if alg == 2 else wire.encode_positions
        x = [-1e300] * dim
        state = [x, x, 1e300] if alg == 2 else x
        assert len(enc(2**62, 2**62, 1e300, [state] * n)) <= wire.BATCH_MAX_BYTES
        assert n == wire.BATCH_MAX_STEPS or len(enc(2**62, 2**62, 1e300, [state] * (n + 1))) > wire.BATCH_MAX_BYTES
    assert resend_depth(1, 1, [(1, 1), (1, 1)]) == 2  # without batches: the last two messages, as before
    assert resend_depth(4, 1, [(4, 1), (1, 1)]) == 2
    assert resend_depth(1, 1, [(4, 1)]) == 5  # a neighbour four steps ahead of its need: five of ours back


def test_lookahead_is_lockstep_only_and_can_be_turned_off() -> None:
    assert expected_batches(arm(SETS)) == {1: 4, 3: 4, 4: 4, 5: 4, 6: 4, 7: 4, 8: 4}
    assert expected_batches(arm([*SETS, "run.lookahead=false"])) == {}
    assert expected_batches(arm([*SETS, "run.mode=realtime"])) == {}
    assert expected_batches(arm(JITTER)) == {i: 2 if i == 3 else 5 for i in range(1, 9)}


# --------------------------------------------------------------------------- exactness
def assert_exact(eq, scn: Scenario, batches: dict[int, int]) -> None:
    assert eq.max_diff == 0.0
    assert eq.counts_equal, eq.counts_diff()
    net = eq.extra["network"]
    n = scn.run.n_steps
    pubs = {a.id: len(range(a.offset, n, a.period)) for a in scn.agents}
    assert net["states_per_message"] == {str(i): b for i, b in batches.items()}
    assert net["states_sent"] == sum(pubs.values())  # every state, however many messages carried them
    # Every neighbour's every state accepted, once: a batch counts each of its steps.
    assert net["messages_received"] == sum(pubs[j] for a in scn.agents for j in a.neighbours)
    telemetry = len(scn.agents) * len(range(0, n, scn.run.telemetry_every))
    data = sum(-(-pubs[i] // batches.get(i, 1)) for i in pubs)
    assert net["messages_sent"] == data + telemetry
    assert net["messages_dropped"] == net["resend_copies"] + net["duplicate"] == net["resend_copies"]


@pytest.mark.parametrize("sets", [SETS, JITTER], ids=["constant-with-a-zero-link", "uniform-with-a-period"])
def test_a_batched_run_on_the_memory_bus_equals_the_engine(sets: list[str]) -> None:
    scn = arm(sets)
    batches = expected_batches(scn)
    assert batches and max(batches.values()) > 1
    assert_exact(check_equivalent(scn, "memory"), scn, batches)


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_a_batched_run_over_a_zenoh_router_equals_the_engine(tmp_path: Path) -> None:
    scn = arm(SETS)
    eq = check_equivalent((ARM, SETS), "router", out=tmp_path)
    assert {f["status"].item() for f in eq.files.values()} == {"done"}
    assert_exact(eq, scn, expected_batches(scn))


# --------------------------------------------------------------------------- a lost batch
class LosesABatch(MemoryTransport):
    """Drops agent 4's first batch holding step 50, the first time it is sent."""

    def __init__(self, bus: MemoryBus) -> None:
        super().__init__(bus)
        self.dropped = False

    def publish(self, key: str, payload: bytes, resend: bool = False) -> None:
        msg = wire.decode(payload)
        if not self.dropped and key.endswith("/4/filter") and isinstance(msg, wire.FilterStates) and msg.step == 48:
            self.dropped = True
            return
        super().publish(key, payload, resend)


def test_a_batch_the_transport_lost_is_resent_and_the_run_is_unchanged(tmp_path: Path) -> None:
    scn = arm([*SETS, "run.T=0.05"])
    settings = replace(node_settings(scn, "t", out_dir=str(tmp_path)), resend_s=0.05)
    assert settings.batch_of(4) == 4
    bus, outcomes = MemoryBus(), {}
    lossy = LosesABatch(bus)

    def one(i: int) -> None:
        tr = lossy if i == 4 else bus.transport()
        try:
            outcomes[i] = Node(scn.agent(i), settings, tr).run()
        finally:
            tr.close()

    threads = [threading.Thread(target=one, args=(i,)) for i in scn.ids]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert lossy.dropped
    assert {o.status for o in outcomes.values()} == {"done"}, {i: o.detail for i, o in outcomes.items()}
    res, extra = assemble(scn, tmp_path, 0.0)
    assert max_state_diff(res, simulate(scn)) == 0.0
    with np.load(tmp_path / "agent-4.npz") as f:
        assert int(f["resent"]) >= 1
    for i in scn.agent(4).neighbours:
        with np.load(tmp_path / f"agent-{i}.npz") as f:
            assert int(f["received"]) == sum(scn.run.n_steps for _ in scn.agent(i).neighbours)
            assert int(f["duplicate"]) == 0 and int(f["stale"]) == 0


# --------------------------------------------------------------------------- hostile batches
SENDER, B = 2, 4


@pytest.fixture
def rx() -> Receiver:
    """Agent 1's lockstep receiver (neighbours 2 and 4), told that every agent sends 4 states per message."""
    scn = arm(SETS)
    spec = scn.agent(1)
    assert SENDER in spec.neighbours
    r = receiver_for(spec, scn.run.dt, scn.run.n_steps, "lockstep")
    r.lookahead(B, dict.fromkeys(spec.neighbours, B))
    r.begin(0)
    return r


def states(n: int, value: float = 1.0, dim: int = 2) -> list[list]:
    return [[[value] * dim, [0.5] * dim, 3.0] for _ in range(n)]


def batch(m0: int, sts: list, sender: int = SENDER, dt: float = 2.5e-4) -> bytes:
    return wire.encode_filters(sender, m0, m0 * dt, sts)


def give(r: Receiver, payload: bytes, k: int, resend: bool = False) -> None:
    r.take(SENDER, Delivery(wire.key("t", SENDER, "filter"), payload, math.nan, 0.0, resend=resend), k)


def counts(r: Receiver) -> dict[str, int]:
    c = r.counters
    names = ("received", "malformed", "stale", "implausible", "foreign", "duplicate", "resend_copies")
    return {n: getattr(c, n) for n in names if getattr(c, n)}


def test_a_batch_is_taken_step_by_step_and_the_wait_trails_by_the_batch(rx: Receiver) -> None:
    # Without lookahead step 0 waits for the sender's step 0; with batches of 4 for its step -3: nothing yet.
    assert SENDER not in rx.missing(0)
    assert SENDER in rx.missing(3)  # the sender's first batch, sent at its step 3
    give(rx, batch(0, states(4)), 0)
    assert counts(rx) == {"received": 4}
    assert SENDER not in rx.missing(6) and SENDER in rx.missing(7)


def test_batches_out_of_order_are_both_taken(rx: Receiver) -> None:
    for k in range(5):
        rx.begin(k)
    give(rx, batch(4, states(4)), 4)
    give(rx, batch(0, states(4)), 4)
    assert counts(rx) == {"received": 8}
    assert rx.newest(SENDER) == 7 and SENDER not in rx.missing(10)


def test_a_batchs_future_steps_are_taken_up_to_the_lookahead_and_refused_beyond(rx: Receiver) -> None:
    for k in range(5):
        rx.begin(k)
    # At step 4 a neighbour can be at most at step 4 + 1 + 1 + 3 = 9 (our batch of 4 lets it run 3 further).
    give(rx, batch(8, states(4)), 4)  # steps 8..11
    assert counts(rx) == {"implausible": 1}
    give(rx, batch(4, states(4)), 4)  # steps 4..7: ahead of our step, within the lookahead
    assert counts(rx) == {"implausible": 1, "received": 4}
    for k in range(5, 9):
        rx.begin(k)
    give(rx, batch(8, states(4)), 8)  # at step 8 the same batch is plausible
    assert counts(rx) == {"implausible": 1, "received": 8}


def test_hostile_batches_are_dropped_and_counted_by_reason(rx: Receiver) -> None:
    nan = float("nan")
    hostile = {
        "malformed": [
            batch(0, states(wire.BATCH_MAX_STEPS + 1)),  # too long for any batch
            batch(0, states(5)),  # longer than its sender's batches
            batch(0, states(4, dim=3)),  # another dimension
            batch(0, [*states(3), [[1.0, 1.0], [0.5], 3.0]]),  # one state of the wrong length
            batch(0, [*states(3), [[1.0, 1.0], [0.5, 0.5]]]),  # a state without its beta
            batch(0, states(64, dim=100)),  # over the size (about 100 kB)
            msgpack.packb([wire.SCHEMA_VERSION, "filters", SENDER, 0, 0.0, []]),  # no state
            msgpack.packb([wire.SCHEMA_VERSION, "filters", SENDER, 0, 0.0, states(4), "extra"]),
            msgpack.packb([2, "filter", SENDER, 0, 0.0, [1.0, 1.0], [0.5, 0.5], 3.0]),  # the old schema
            batch(0, [*states(3), [[1.0, nan], [0.5, 0.5], 3.0]]),  # non-finite inside (counted malformed)
            batch(0, [*states(3), [[1.0, 1.0], [0.5, 0.5], math.inf]]),
        ],
        "foreign": [batch(2, states(2)), batch(1, states(4)), batch(0, states(4), sender=4)],  # misaligned; not its own
        "stale": [batch(-4, states(4)), batch(rx.n_steps - 2, states(4))],  # before the run; past its end
        "implausible": [batch(12, states(4))],
    }
    assert len(batch(0, states(64, dim=100))) > MAX_PUT_BYTES  # the router would not even forward it
    assert wire.decode(batch(0, states(64, dim=100))).detail.startswith("filters: ")
    assert wire.decode(batch(0, [*states(3), [[1.0, nan], [0.5, 0.5], 3.0]])).reason == "non-finite"
    for reason, payloads in hostile.items():
        for p in payloads:
            before = counts(rx)
            give(rx, p, 0)
            after = counts(rx)
            assert after.get(reason, 0) == before.get(reason, 0) + 1, (reason, p[:40])
    assert SENDER in rx.missing(3)  # none of it fed the step
    give(rx, batch(0, states(4)), 0)
    give(rx, batch(0, states(4)), 0)  # the same bytes again: a duplicate
    give(rx, batch(0, states(4)), 0, resend=True)
    assert counts(rx)["received"] == 4 and counts(rx)["duplicate"] == 1 and counts(rx)["resend_copies"] == 1
    with pytest.raises(Conflict):  # another batch of the same steps: two sessions publish as the sender
        give(rx, batch(0, states(4, value=2.0)), 0)


def test_a_batch_cut_short_is_taken_and_a_realtime_receiver_refuses_batches() -> None:
    scn = arm(SETS)
    spec = scn.agent(1)
    r = receiver_for(spec, scn.run.dt, scn.run.n_steps, "lockstep")
    r.lookahead(B, dict.fromkeys(spec.neighbours, B))
    r.begin(0)
    give(r, batch(0, states(2)), 0)  # its sender stopped after two (it diverged at step 2)
    give(r, wire.encode_filter(SENDER, 4, 4 * scn.run.dt, [1.0, 1.0], [0.5, 0.5], 3.0), 0)  # a lone state: a batch
    assert counts(r) == {"received": 3}
    # The run's last batch holds what is left of the run: no more.
    last = (scn.run.n_steps - 1) // B * B
    give(r, batch(last, states(scn.run.n_steps - last + 1)), 0)
    assert counts(r) == {"received": 3, "stale": 1}
    rt = receiver_for(spec, scn.run.dt, scn.run.n_steps, "realtime")
    give(rt, batch(0, states(4)), 0)
    assert counts(rt) == {"foreign": 1}


def test_the_wire_round_trips_batches_of_both_algorithms() -> None:
    f = wire.FilterStates(3, 8, 0.002, (((1.0, 2.0), (3.0, 4.0), 5.0), ((6.0, 7.0), (8.0, 9.0), 1.5)))
    p = wire.Positions(3, 8, 0.002, ((1.0, 2.0), (3.0, 4.0), (5.0, 6.0)))
    for msg in (f, p):
        assert wire.decode(wire.encode(msg)) == msg
        assert wire.decode_record(wire.encode(msg), wire.FilterState if msg is f else wire.Position) == msg
    assert wire.channel_of(f) == "filter" and wire.channel_of(p) == "pos"
    assert wire.channel_of(wire.FilterState(1, 0, 0.0, (1.0,), (1.0,), 1.0)) == "filter"


def test_a_node_publishes_its_batches_with_what_they_carried(tmp_path: Path) -> None:
    """Agent 1 alone for its first steps: its messages on the wire are batches of 4, counted as sent."""
    scn = arm(SETS)
    settings = node_settings(scn, "t", out_dir=str(tmp_path))
    bus = MemoryBus()
    tr = bus.transport()
    node = Node(scn.agent(1), settings, tr)
    for k in range(8):
        node.publish_step(k)
    msgs = [wire.decode(p) for key, p in bus.log if key.endswith("/1/filter")]
    assert [(type(m), m.step, len(m.states)) for m in msgs] == [(wire.FilterStates, 0, 4), (wire.FilterStates, 4, 4)]
    c = node.counters
    assert (c.sent, c.states_sent) == (2, 8)
    tr.close()
