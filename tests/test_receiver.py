"""The agent's receiver against the channel schedule: what it holds of each neighbour, what it keeps and counts.

Deliveries are synthetic: every message a neighbour publishes (at its own update
steps) is injected, in shuffled order, as early as lockstep allows it to arrive
(up to the receiving agent's next update step), sometimes twice. The receiver
must then hold, at every step, exactly the message the :class:`Schedule` of its
incoming links names, and count on each link what the schedule counts.
"""

from __future__ import annotations

import math
import random
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.channel.counts import LinkCounts
from agents.channel.draws import draw_noise
from agents.channel.fates import message_fates
from agents.channel.models import IDEAL, ChannelModel, Delay, Link, Loss
from agents.channel.schedule import Schedule
from agents.channel.table import link_table
from agents.model.spec import AgentSpec
from agents.node.realtime import ClockJitter
from agents.node.realtime_receiver import RealtimeReceiver
from agents.node.receiver import Receiver
from agents.transport.interface import Delivery
from agents.wire import messages as wire
from sim.scenario.model import load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
DT = 1e-3
N_STEPS = 1200


def agent(algorithm: int, links: tuple[Link, ...], period: int = 1, offset: int = 0) -> AgentSpec:
    """Agent 1 of the paper's example, receiving on ``links`` (their senders become its neighbours)."""
    name = "paper.toml" if algorithm == 1 else "paper-filter.toml"
    spec = load(EXAMPLES / name, ["algorithm.mode=robust", "run.T=1.0", "run.tail_from=0.5"]).agent(1)
    return replace(spec, neighbours=tuple(lk.src for lk in links), incoming=links, period=period, offset=offset)


def payload(algorithm: int, j: int, m: int) -> bytes:
    """Neighbour j's message of step m, carrying (j, m) so the test can tell which one is held."""
    if algorithm == 1:
        return wire.encode_position(j, m, m * DT, [float(j), float(m)])
    return wire.encode_filter(j, m, m * DT, [float(j), float(m)], [0.5, 0.25], 1.0 + j)


def deliver(rx: Receiver, algorithm: int, j: int, m: int, k: int, sent: float = math.nan) -> None:
    """Neighbour j's message of step m arrives while the agent is at step k (sent at m dt unless given)."""
    key = wire.key("t", j, "pos" if algorithm == 1 else "filter")
    sent = m * DT if math.isnan(sent) else sent
    rx.take(j, Delivery(key, payload(algorithm, j, m), sent, sent), k)


def which(val: object, algorithm: int) -> tuple[int, int]:
    """The (sender, step) a held value carries (before noise)."""
    v = val.x if algorithm == 1 and hasattr(val, "x") else (val if algorithm == 1 else val.p)  # type: ignore[union-attr]
    return round(v[0]), round(v[1])


def publications(lk: Link, n: int) -> list[int]:
    return [m for m in range(lk.src_offset, n, lk.src_period)]


def own_next(spec: AgentSpec, k: int) -> int:
    off, per = spec.offset, spec.period
    return off if k < off else k + per - (k - off) % per


MODELS = {
    "constant-delay": ChannelModel(delay=Delay("constant", value=0.0035)),
    "uniform-delay-loss": ChannelModel(delay=Delay("uniform", low=0.0, high=0.008), loss=Loss("bernoulli", p=0.2)),
    "bursts-duplicates": ChannelModel(
        delay=Delay("uniform", low=0.0, high=0.006),
        loss=Loss("gilbert-elliott", p=0.05, r=0.3, loss_bad=0.9, loss_good=0.02),
        duplicate=0.3,
    ),
    "reorder": ChannelModel(delay=Delay("normal", mean=0.004, std=0.003), duplicate=0.2, reorder=True),
    "stale": ChannelModel(
        delay=Delay("pareto", scale=0.001, shape=1.5, cap=0.02), loss=Loss("bernoulli", p=0.1), stale_after=0.0045
    ),
    "ideal": IDEAL,
}


def links_for(model: ChannelModel, algorithm: int = 2, period: int = 1, offset: int = 0) -> tuple[Link, ...]:
    ch = "sensing" if algorithm == 1 else "comm"
    return (
        Link(ch, 2, 1, model, seed=11, src_period=period, src_offset=offset),
        Link(ch, 6, 1, model, seed=11, src_period=2, src_offset=1),
        Link(ch, 9, 1, IDEAL, seed=11),
    )


def run_lockstep(spec: AgentSpec, seed: int, chunk: int = 97, twice: float = 0.0) -> tuple[Receiver, dict]:
    """Feed ``spec``'s receiver as lockstep would, step by step; check every step against the schedule."""
    rng = random.Random(seed)
    links = spec.links()
    rx = Receiver(spec, DT, N_STEPS, chunk=chunk)
    for lk in links:
        rx.attach(lk.src, f"inbox of {lk.src}")  # what pending_inbox names for the neighbour waiting_for names

    def awaited(k: int) -> int | None:
        j = rx.waiting_for(k)
        assert rx.pending_inbox() == (None if j is None else f"inbox of {j}"), (k, j)
        return j

    sched = Schedule(link_table(links, DT), DT, N_STEPS)
    ref = sched.advance(N_STEPS)  # one chunk: the receiver's small chunks must not matter
    pubs = {lk.src: publications(lk, N_STEPS) for lk in links}
    sent_upto = {lk.src: 0 for lk in links}  # index into pubs
    alg = spec.algorithm
    act_r, act_k = np.nonzero(ref.active)
    noise = draw_noise(link_table(links, DT), act_r, ref.held[act_r, act_k], 2).tolist()
    noise_at = dict(zip(zip(act_r.tolist(), act_k.tolist(), strict=True), noise, strict=True))
    stats = {"dups": 0, "max_buf": 0, "waited": 0}
    for k in range(N_STEPS):
        rx.begin(k)
        batch = []
        horizon = min(own_next(spec, k), N_STEPS - 1)
        for lk in links:
            j, ps = lk.src, pubs[lk.src]
            last = max((m for m in ps if m <= k), default=-1)
            # anything from the neighbour's latest publication at or before k up to what it can have sent
            upto = rng.randint(last, max(last, horizon))
            while sent_upto[j] < len(ps) and ps[sent_upto[j]] <= upto:
                batch.append((j, ps[sent_upto[j]]))
                sent_upto[j] += 1
            if twice and sent_upto[j] and rng.random() < twice:
                batch.append((j, ps[rng.randrange(sent_upto[j])]))  # a resend of something already sent
                stats["dups"] += 1
        rng.shuffle(batch)
        for n, (j, m) in enumerate(batch):
            if n == len(batch) // 2 and awaited(k) is not None:
                stats["waited"] += 1
            deliver(rx, alg, j, m, k)
        assert awaited(k) is None, (k, rx.missing(k))
        vals = rx.values(k)
        for r, (lk, val) in enumerate(zip(links, vals, strict=True)):
            if not ref.active[r, k]:
                assert val is None, (k, r)
                continue
            m = int(ref.held[r, k])
            assert which(val, alg) == (lk.src, m), (k, r)
            if alg == 1:  # the position plus the noise of that message on that link
                assert list(val) == [a + n for a, n in zip((float(lk.src), float(m)), noise_at[r, k], strict=True)]
        stats["max_buf"] = max(stats["max_buf"], *(len(row.buf) for row in rx.rows))
    rc, sc = rx.counts, sched.counts
    assert (sc.offered > 0).all()  # every link has messages to hold
    for f in LinkCounts.FIELDS:
        np.testing.assert_array_equal(getattr(rc, f), getattr(sc, f), err_msg=f)
    return rx, stats


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("algorithm", [1, 2])
def test_the_receiver_holds_what_the_schedule_says(name: str, algorithm: int) -> None:
    model = MODELS[name]
    if algorithm == 1:
        # sensing has no copies; a measurement every 5 steps, coprime to the senders' periods
        model = replace(model, duplicate=0.0, reorder=False, noise_std=0.05, every=5)
    spec = agent(algorithm, links_for(model, algorithm, period=3, offset=2), period=2, offset=1)
    rx, stats = run_lockstep(spec, seed=zlib.crc32(name.encode()))
    c = rx.counters
    assert c.malformed == c.stale == c.foreign == c.duplicate == 0
    assert c.received == sum(len(publications(lk, N_STEPS)) for lk in spec.links())
    assert stats["waited"] > 0  # the check ran while a needed message was still out
    # only messages that can still become held are kept: about the longest delay in steps
    assert stats["max_buf"] <= 26


def test_a_lost_message_that_arrives_anyway_is_never_used() -> None:
    model = ChannelModel(loss=Loss("bernoulli", p=0.5))
    spec = agent(2, links_for(model))
    f = message_fates(link_table(spec.links(), DT), 0, N_STEPS, DT)
    lost_steps = set(np.nonzero(f.lost[0])[0].tolist())
    assert len(lost_steps) > 100
    rx = Receiver(spec, DT, N_STEPS)
    for k in range(N_STEPS):
        rx.begin(k)
        for lk in spec.links():
            if lk.src_offset <= k and (k - lk.src_offset) % lk.src_period == 0:
                deliver(rx, 2, lk.src, k, k)  # every message arrives, lost or not
        assert rx.waiting_for(k) is None
        val = rx.values(k)[0]
        if val is not None:
            assert which(val, 2)[1] not in lost_steps
        assert not (set(rx.rows[0].buf) & lost_steps)  # not even kept
    assert int(rx.counts.lost[0]) == len(lost_steps)


def test_a_resend_is_a_duplicate_not_stale_and_changes_nothing() -> None:
    model = MODELS["bursts-duplicates"]
    spec = agent(2, links_for(model, period=2), period=3)
    rx, stats = run_lockstep(spec, seed=5, twice=0.3)
    c = rx.counters
    assert stats["dups"] > 100
    assert c.duplicate == stats["dups"]
    assert c.stale == c.malformed == c.foreign == 0
    assert c.dropped == c.duplicate
    assert c.received == sum(len(publications(lk, N_STEPS)) for lk in spec.links())


def test_the_receiver_waits_for_the_held_message_and_the_latest_publication() -> None:
    spec = agent(2, (Link("comm", 2, 1, ChannelModel(delay=Delay("constant", value=0.003)), seed=1),))
    rx = Receiver(spec, DT, 100)
    for k in range(10):
        rx.begin(k)
        assert rx.waiting_for(k) == 2 and rx.missing(k) == [2]  # its step-k message has not come yet
        deliver(rx, 2, 2, k, k)
        assert rx.waiting_for(k) is None
        held = rx.values(k)[0]
        assert (held is None) if k < 3 else which(held, 2) == (2, k - 3)  # three steps late
    rx.begin(10)
    deliver(rx, 2, 2, 11, 10)  # the neighbour is a step ahead; its step-10 message is still out
    assert rx.waiting_for(10) == 2
    deliver(rx, 2, 2, 10, 10)
    assert rx.waiting_for(10) is None and which(rx.values(10)[0], 2) == (2, 7)


def test_bad_deliveries_are_counted_by_kind() -> None:
    spec = agent(2, (Link("comm", 2, 1, IDEAL, src_period=2, src_offset=1),))
    rx = Receiver(spec, DT, 100)
    rx.begin(0)
    key = wire.key("t", 2, "filter")
    now = 0.0
    bad = {
        "malformed": [b"\xc1", wire.encode_filter(2, 1, 0.0, [1.0], [0.0], 1.0)],  # not msgpack; one component
        "foreign": [
            wire.encode_filter(3, 1, 0.0, [1.0, 1.0], [0.0, 0.0], 1.0),  # not the key's sender
            wire.encode_position(2, 1, 0.0, [1.0, 1.0]),  # the other algorithm's message
            wire.encode_filter(2, 2, 0.0, [1.0, 1.0], [0.0, 0.0], 1.0),  # a step at which 2 does not publish
        ],
        "implausible": [wire.encode_filter(2, 5, 0.0, [1.0, 1.0], [0.0, 0.0], 1.0)],  # beyond what 2 can have sent
        "stale": [
            wire.encode_filter(2, -1, 0.0, [1.0, 1.0], [0.0, 0.0], 1.0),
            wire.encode_filter(2, 101, 0.0, [1.0, 1.0], [0.0, 0.0], 1.0),  # beyond the run
        ],
    }
    for payloads in bad.values():
        for p in payloads:
            rx.take(2, Delivery(key, p, now, now), 0)
    rx.take(2, Delivery(key, payload(2, 2, 1), now, now), 0)
    rx.take(2, Delivery(key, payload(2, 2, 1), now, now), 0)
    c = rx.counters
    assert (c.malformed, c.foreign, c.implausible, c.stale, c.duplicate, c.received) == (2, 3, 1, 2, 1, 1)
    assert c.dropped == 9


# --------------------------------------------------------------------------- realtime
@pytest.mark.parametrize("name", ["constant-delay", "uniform-delay-loss", "bursts-duplicates", "reorder", "stale"])
def test_realtime_holds_what_the_schedule_says_when_its_clock_ticks_in_steps(name: str) -> None:
    """On a clock whose step k starts at k dt, messages sent at m dt: the schedule's holds and counts exactly."""
    links = links_for(MODELS[name], period=3, offset=2)
    spec = agent(2, links)
    rx = RealtimeReceiver(spec, DT, N_STEPS, chunk=101)
    rx.set_clock(0.0)  # the run's epoch: this clock's step k starts at k dt
    sched = Schedule(link_table(links, DT), DT, N_STEPS)
    ref = sched.advance(N_STEPS)
    rng = random.Random(3)
    for k in range(N_STEPS):
        batch = [(lk.src, k) for lk in links if k >= lk.src_offset and (k - lk.src_offset) % lk.src_period == 0]
        rng.shuffle(batch)
        for j, m in batch:
            deliver(rx, 2, j, m, k)
        now = k * DT
        rx.begin(k, now)
        vals = rx.values(k, now)
        for r, (lk, val) in enumerate(zip(links, vals, strict=True)):
            if ref.active[r, k]:
                assert val is not None and which(val, 2) == (lk.src, int(ref.held[r, k])), (k, r)
            else:
                assert val is None, (k, r)
    # the age of every value used, step by step and neighbour by neighbour: now - sent
    expect = [k * DT - int(ref.held[r, k]) * DT for k in range(N_STEPS) for r in range(len(links)) if ref.active[r, k]]
    np.testing.assert_allclose(np.frombuffer(rx.ages, dtype=float), expect, rtol=0, atol=1e-15)
    for f in LinkCounts.FIELDS:
        np.testing.assert_array_equal(getattr(rx.counts, f), getattr(sched.counts, f), err_msg=f)
    np.testing.assert_array_equal(rx.stale_log(), sched.stale_log_array())


def test_realtime_unheard_and_silent_neighbours() -> None:
    links = (Link("comm", 2, 1, IDEAL), Link("comm", 6, 1, IDEAL, src_offset=5))
    rx = RealtimeReceiver(agent(2, links), DT, 100)
    assert rx.unheard(0) == [2]  # 6 publishes from step 5 on
    assert rx.unheard(5) == [2, 6]
    deliver(rx, 2, 2, 0, 0, sent=100.0)
    assert rx.unheard(5) == [6]
    assert rx.silent(100.5, 1.0) is None
    assert rx.silent(102.0, 1.0) == (2, 2.0, 0)


# --------------------------------------------------------------------------- draws
def test_message_fates_are_the_schedule_draws_in_any_chunking() -> None:
    links = [lk for name in MODELS for lk in links_for(MODELS[name], period=3, offset=2)]
    links = [replace(lk, dst=1 + n) for n, lk in enumerate(links)]  # distinct keys per row
    tab = link_table(links, DT)
    whole = message_fates(tab, 0, N_STEPS, DT)
    bad = None
    parts = []
    for m0 in range(0, N_STEPS, 173):
        f = message_fates(tab, m0, min(173, N_STEPS - m0), DT, bad)
        bad = f.bad
        parts.append(f)
    for name in ("offered", "lost", "delay", "usable", "duplicate", "dup_delay", "dup_usable"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for p in parts], axis=1), getattr(whole, name))
    # rebuild the hold from the fates, by hand, and compare with the schedule
    sched = Schedule(tab, DT, N_STEPS)
    ref = sched.advance(N_STEPS)
    R = tab.n
    counts = LinkCounts.zeros(R)
    for r in range(R):
        at: dict[int, list[int]] = {}
        for m in range(N_STEPS):
            for a in (whole.usable[r, m], whole.dup_usable[r, m]):
                if 0 <= a < N_STEPS:
                    at.setdefault(int(a), []).append(m)
        held = -1
        for k in range(N_STEPS):
            copies = at.get(k, [])
            if copies:
                best = max(copies)
                used = int(bool(tab.reorder[r]) or best > held)
                held = best if used else held
                counts.discarded_old[r] += len(copies) - used
            assert held == ref.held[r, k], (r, k)
        counts.offered[r] = whole.offered[r].sum()
        counts.lost[r] = whole.lost[r].sum()
        counts.delivered[r] = ((whole.usable[r] >= 0) & (whole.usable[r] < N_STEPS)).sum()
        counts.duplicated[r] = ((whole.dup_usable[r] >= 0) & (whole.dup_usable[r] < N_STEPS)).sum()
    for f in ("offered", "lost", "delivered", "duplicated", "discarded_old"):
        np.testing.assert_array_equal(getattr(counts, f), getattr(sched.counts, f), err_msg=f)


def test_clock_jitter_is_seeded_normal_and_per_agent() -> None:
    a, b = ClockJitter(0, 1, 0.002), ClockJitter(0, 1, 0.002, chunk=7)
    va = [a(k) for k in range(5000)]
    assert va == [b(k) for k in range(5000)]  # chunking does not matter
    other_agent, other_seed = ClockJitter(0, 2, 0.002), ClockJitter(1, 1, 0.002)
    assert va != [other_agent(k) for k in range(5000)]
    assert va != [other_seed(k) for k in range(5000)]
    z = np.array(va)
    assert abs(z.mean()) < 3 * 0.002 / math.sqrt(len(z))
    assert 0.0019 < z.std() < 0.0021
    assert ClockJitter(0, 1, 0.0)(3) == 0.0


def test_an_awaited_neighbour_without_an_inbox_is_a_wiring_error_not_nothing_awaited() -> None:
    spec = agent(2, links_for(IDEAL))
    rx = Receiver(spec, DT, N_STEPS, chunk=16)
    rx.attach(2, "inbox of 2")  # 6 and 9 left unattached
    rx.begin(0)
    assert rx.waiting_for(0) == 2 and rx.pending_inbox() == "inbox of 2"
    rx2 = Receiver(spec, DT, N_STEPS, chunk=16)
    rx2.begin(0)
    with pytest.raises(RuntimeError, match="neighbour 2: awaited, but no inbox was attached"):
        rx2.pending_inbox()
