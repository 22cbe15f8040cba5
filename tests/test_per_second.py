"""Impairments defined per second in the continuous-time model: a comm interval in seconds, OU sensing noise.

A filter message every step makes a per-message loss a rate that grows as dt shrinks,
and white noise drawn every step a power that grows as dt shrinks. ``network.comm.every_s``
(a sender's state carried at a fixed interval, the receiver holding the last one) and
``noise = { kind = "ou", std, tau_s }`` (band-limited) are the forms defined per second;
the per-step forms keep working and are named in ``accuracy``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from equivalence import check_equivalent

from agents.channel.draws import draw_noise
from agents.channel.models import ChannelModel, Delay, Link, Loss
from agents.channel.ou import OUState
from agents.channel.schedule import Schedule
from agents.channel.streams import ordinals
from agents.channel.table import link_table
from agents.node.realtime_receiver import RealtimeReceiver
from sim.engine import compiled
from sim.engine.batch import simulate, simulate_batch
from sim.results.convergence import metrics_of, rescale
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parent.parent
IMPAIRED = ROOT / "examples" / "impaired.toml"
STUDY = ROOT / "examples" / "study-sensing-vs-comm.toml"
SHORT = ["run.T=0.3", "run.tail_from=0.1"]
# Algorithm 2's filter state carried every 3 ms (3 steps at dt = 1 ms), link 3 -> 4 every 2 steps, lossy.
COMM_EVERY = [*SHORT, "network.comm.every_s=0.003", "network.links.0.every=2"]
# Algorithm 1 with OU sensing noise, delays, loss and one link sampled every 3 steps.
OU = '{kind="ou", std=0.01, tau_s=0.01}'
SENSING_OU = [
    *SHORT,
    "algorithm.id=1",
    "algorithm.eps=0.5",
    f"network.sensing.noise={OU}",
    'network.sensing.delay={kind="uniform", low=0.0, high=0.004}',
    "network.sensing.loss.p=0.2",
    'network.links=[{from=3, to=4, channel="sensing", every=3}]',
]


# --------------------------------------------------------------------------- the comm interval
def test_a_comm_link_with_an_interval_holds_its_last_message_until_the_next() -> None:
    scn = load(IMPAIRED, [*SHORT, "network.comm.every_s=0.003", 'network.comm.loss={kind="bernoulli", p=0.3}',
                          "network.comm.delay.mean=0.0", "network.comm.delay.std=0.0"])  # fmt: skip
    lk = next(lk for lk in scn.links() if (lk.src, lk.dst) == (2, 1))
    assert lk.channel == "comm" and lk.model.every == 3
    n = 300
    sched = Schedule(link_table([lk], scn.run.dt), scn.run.dt, n)
    ch = sched.advance(n)
    k = np.arange(n)
    held = ch.held[0]
    # only steps that are multiples of 3 are carried; each is held until the next one that is not lost
    assert set(np.unique(held[held >= 0]) % 3) == {0}
    assert np.all(held <= k) and np.all(np.diff(held) >= 0)
    assert np.all((held == k - k % 3) | (held < k - k % 3))
    assert sched.counts.offered[0] == n // 3 and 0 < sched.counts.lost[0] < n // 3
    # the held message changes only at a carried step: it is the last one, held between
    changes = np.flatnonzero(np.diff(held)) + 1
    assert np.all(changes % 3 == 0)


def test_the_comm_interval_in_seconds_keeps_its_length_when_the_step_is_refined() -> None:
    scn = load(IMPAIRED, COMM_EVERY)
    fine = rescale(scn, 4)
    assert scn.network.comm.every == 3 and fine.network.comm.every == 12
    by_link = {(lk.src, lk.dst): lk.model.every for lk in fine.links()}
    assert by_link[3, 4] == 8 and by_link[2, 1] == 12  # the link given in steps keeps its duration too


@pytest.mark.parametrize(
    "transport", ["memory", pytest.param("router", marks=pytest.mark.multiprocess)], ids=["memory", "router"]
)
def test_comm_every_s_lockstep_agents_equal_the_engine_with_equal_counts(transport) -> None:
    eq = check_equivalent((IMPAIRED, COMM_EVERY), transport=transport)
    assert eq.result.complete
    assert eq.max_diff == 0.0 and eq.counts_equal, eq.counts_diff()
    ref = eq.reference.link_counts
    # 300 steps: a message every 3 steps on every link, every 2 on 3 -> 4
    want = [150 if (lk.src, lk.dst) == (3, 4) else 100 for lk in eq.links]
    assert ref.offered.tolist() == want
    assert ref.lost.sum() > 0
    every_step = simulate(load(IMPAIRED, SHORT))
    assert not np.array_equal(every_step.p, eq.reference.p)  # the interval changes the run


# --------------------------------------------------------------------------- OU noise
def ou_table(tau: float, std: float = 0.002, dt: float = 1e-3, every: int = 1):
    lk = Link("sensing", 1, 2, ChannelModel(noise_std=std, noise_tau=tau, every=every), seed=7)
    return link_table([lk], dt)


def ou_values(tab, m: np.ndarray, dim: int = 2, state: OUState | None = None) -> np.ndarray:
    state = state or OUState(tab.n, dim)
    rows = np.zeros(len(m), dtype=np.int64)
    return state.noise(
        tab.key, tab.noise_std, tab.ou_a, tab.ou_c, rows, ordinals(tab.first[rows], tab.spacing[rows], m)
    )


def test_ou_noise_has_its_stationary_std_and_lag_one_correlation() -> None:
    # a = exp(-h / tau) = 0.9 at h = dt = 1 ms; 2e5 samples of each of two components.
    dt, std, a = 1e-3, 0.002, 0.9
    tab = ou_table(dt / math.log(1 / a), std, dt)
    assert tab.ou_a[0] == pytest.approx(a, rel=1e-15) and tab.ou_c[0] == math.sqrt(1 - tab.ou_a[0] ** 2)
    N = 200_000
    e = ou_values(tab, np.arange(N))
    # Bounds at 4.5 standard errors of an AR(1)'s estimates (two-sided, about 7e-6 each):
    # the sample std's relative error has sd sqrt((1 + a^2) / (1 - a^2) / (2N)) = 0.0049,
    # the lag-1 correlation's sd sqrt((1 - a^2) / N) = 0.00097.
    sd_std = math.sqrt((1 + a * a) / (1 - a * a) / (2 * N))
    sd_r1 = math.sqrt((1 - a * a) / N)
    for c in range(2):
        x = e[:, c]
        assert abs(x.std() / std - 1) < 4.5 * sd_std
        r1 = np.corrcoef(x[:-1], x[1:])[0, 1]
        assert abs(r1 - a) < 4.5 * sd_r1
    # the first sample is the white draw itself (e_0 = std z_0), and white noise is uncorrelated
    white = ou_table(0.0, std, dt)
    w = draw_noise(white, np.zeros(N, dtype=np.int64), np.arange(N), 2)
    assert np.array_equal(e[0], w[0])
    assert abs(np.corrcoef(w[:-1, 0], w[1:, 0])[0, 1]) < 4.5 / math.sqrt(N)


def test_ou_noise_sampled_every_k_steps_uses_the_links_interval() -> None:
    dt, tau = 1e-3, 0.01
    tab = ou_table(tau, dt=dt, every=4)
    assert tab.ou_a[0] == pytest.approx(math.exp(-4 * dt / tau), rel=1e-15)
    # the value of a message depends on its ordinal only: asked for in pieces, held messages repeated, the same
    m = np.arange(0, 4000, 4)
    whole = ou_values(tab, m)
    st = OUState(1, 2)
    parts = [ou_values(tab, m[:10], state=st), ou_values(tab, m[9:9], state=st),
             ou_values(tab, np.repeat(m[9:500], 2), state=st)[::2], ou_values(tab, m[500:], state=st)]  # fmt: skip
    assert np.array_equal(np.concatenate(parts), np.concatenate([whole[:10], whole[9:]]))  # m[9] held again
    with pytest.raises(ValueError, match="OU noise asked for ordinal"):
        ou_values(tab, m[:3], state=st)  # a sensor's held measurements never go back


def test_the_same_ou_bits_in_the_engine_loop_and_the_agent() -> None:
    models = [ChannelModel(noise_std=0.003 * j, noise_tau=0.002 * j, every=j) for j in (1, 2, 3)]
    links = [Link("sensing", j, 1, m, seed=3) for j, m in enumerate(models, start=1)]
    tab = link_table([*links, Link("sensing", 4, 1, ChannelModel(noise_std=0.01), seed=3)], 2.5e-4)
    rng = np.random.default_rng(0)
    dim = 3
    streams = compiled.noise_streams(tab.key, dim)
    done, state = np.full(tab.n, -1, dtype=np.int64), np.zeros((tab.n, dim))
    agent = OUState(tab.n, dim)
    for chunk in range(5):
        # held messages per row, in step order, some skipped, some repeated: what a chunk holds
        rows, msgs = [], []
        for r in range(tab.n):
            sp = int(tab.spacing[r])
            m = np.sort(rng.choice(np.arange(chunk * 4000, (chunk + 1) * 4000, sp), 300, replace=True))
            rows.append(np.full(len(m), r, dtype=np.int64))
            msgs.append(m)
        rr, mm = np.concatenate(rows), np.concatenate(msgs)
        engine = np.empty((len(rr), dim))
        compiled.CHANNEL_LOOPS["ou_noise_loop"](streams, tab.noise_std, tab.ou_a, tab.ou_c, tab.first, tab.spacing,
                                                rr, mm, done, state, engine)  # fmt: skip
        ou = tab.noise_tau[rr] > 0
        mine = draw_noise(tab, rr, mm, dim)
        mine[ou] = agent.noise(tab.key, tab.noise_std, tab.ou_a, tab.ou_c, rr[ou],
                               ordinals(tab.first[rr[ou]], tab.spacing[rr[ou]], mm[ou]))  # fmt: skip
        assert np.array_equal(engine, mine), chunk
        assert not np.array_equal(engine[ou], draw_noise(tab, rr, mm, dim)[ou])  # filtered, not white


def test_a_realtime_receiver_adds_the_same_ou_noise_to_the_message_it_holds() -> None:
    from test_receiver import DT, N_STEPS, agent, deliver

    model = ChannelModel(delay=Delay("uniform", low=0.0, high=0.004), loss=Loss("bernoulli", p=0.2),
                         noise_std=0.01, noise_tau=0.005)  # fmt: skip
    links = (Link("sensing", 2, 1, model, seed=4), Link("sensing", 6, 1, replace(model, every=3), seed=4))
    rx = RealtimeReceiver(agent(1, links), DT, N_STEPS, chunk=101)
    rx.set_clock(0.0)  # step k starts at k dt, messages sent at m dt: the schedule's holds
    tab = link_table(links, DT)
    ref = Schedule(tab, DT, N_STEPS).advance(N_STEPS)
    # the engine's values of every held message, row by row in step order
    rr, kk = np.nonzero(ref.active)
    mm = ref.held[rr, kk]
    want = np.empty((len(rr), 2))
    compiled.CHANNEL_LOOPS["ou_noise_loop"](compiled.noise_streams(tab.key, 2), tab.noise_std, tab.ou_a, tab.ou_c,
                                            tab.first, tab.spacing, rr, mm, np.full(tab.n, -1, dtype=np.int64),
                                            np.zeros((tab.n, 2)), want)  # fmt: skip
    at = {(r, k): w for r, k, w in zip(rr.tolist(), kk.tolist(), want.tolist(), strict=True)}
    used = 0
    for k in range(N_STEPS):
        for lk in links:
            deliver(rx, 1, lk.src, k, k)
        rx.begin(k, k * DT)
        for r, (lk, val) in enumerate(zip(links, rx.values(k, k * DT), strict=True)):
            if not ref.active[r, k]:
                assert val is None, (k, r)
                continue
            m = int(ref.held[r, k])
            assert list(val) == [a + n for a, n in zip((float(lk.src), float(m)), at[r, k], strict=True)], (k, r)
            used += 1
    assert used > N_STEPS


def test_ou_sensing_noise_lockstep_agents_equal_the_engine_and_a_batch_its_runs() -> None:
    eq = check_equivalent((IMPAIRED, SENSING_OU))
    assert eq.result.complete and eq.max_diff == 0.0 and eq.counts_equal, eq.counts_diff()
    white = simulate(load(IMPAIRED, [*SENSING_OU, "network.sensing.noise.kind=gaussian"]))
    assert not np.array_equal(white.x, eq.reference.x)  # the OU values, not the white draws, entered the run
    # a batch carries each variant's rows' OU state as its run alone does
    scn = load(IMPAIRED, SENSING_OU)
    variants = [dataclasses.replace(scn, run=dataclasses.replace(scn.run, seed=s)) for s in (0,)] + [
        load(IMPAIRED, [*SENSING_OU, "run.seed=5", 'network.sensing.noise={kind="ou", std=0.02, tau_s=0.003}'])
    ]
    batch = simulate_batch(variants)
    for n, v in enumerate(variants):
        assert np.array_equal(simulate(v).x, batch.variant(n).x), n


def test_ou_noise_is_parsed_with_its_correlation_time_and_bad_input_is_named() -> None:
    scn = load(IMPAIRED, SENSING_OU)
    assert scn.network.sensing.noise_std == 0.01 and scn.network.sensing.noise_tau == 0.01
    assert load(IMPAIRED, [*SENSING_OU, "network.sensing.noise.kind=gaussian", "network.sensing.noise.std=0.01"])
    with pytest.raises(ScenarioError, match=r"network\.sensing\.noise\.tau_s: missing; an ou noise needs"):
        load(IMPAIRED, ['network.sensing.noise={kind="ou", std=0.01}'])
    with pytest.raises(ScenarioError, match=r"network\.sensing\.noise\.tau_s: must be a finite number of seconds > 0"):
        load(IMPAIRED, ['network.sensing.noise={kind="ou", std=0.01, tau_s=0}'])
    with pytest.raises(ScenarioError, match=r"network\.sensing\.noise: unknown key 'tau_s'"):
        load(IMPAIRED, ['network.sensing.noise={kind="gaussian", std=0.01, tau_s=0.01}'])


# --------------------------------------------------------------------------- named in accuracy
ONE_WAY = 'network.links=[{from=3, to=4, channel="comm", loss={p=0.8}}]'
A2 = ["algorithm.id=2", "algorithm.adaptation=gradient", ONE_WAY]
A1 = ["algorithm.id=1", "algorithm.adaptation=gradient"]


def test_per_step_loss_and_white_noise_are_named_in_accuracy_with_the_per_second_form() -> None:
    def named(sets: list[str]) -> list[str]:
        s = load(STUDY, sets)
        lines = [w for w in s.accuracy if "grows as run.dt shrinks" in w]
        assert lines == [w for w in rescale(s, 2).accuracy if "grows as run.dt shrinks" in w]  # at dt / 2 too
        return lines

    (loss,) = named(A2)
    assert loss.startswith("network.links[0].loss: a loss per message on 1 link(s) that carry a message every step")
    assert "network.comm.every_s" in loss
    assert named([*A2, "network.comm.every_s=0.001"]) == []
    assert named([*A2, "network.comm.every_s=0.000125"]) == []  # one step, but a duration
    white = 'network.sensing.noise={kind="gaussian", std=0.002}'
    (noise,) = named([*A1, white])
    assert noise.startswith("network.sensing.noise: gaussian noise drawn at every step on 12 link(s)")
    assert 'kind = "ou"' in noise and "network.sensing.every_s" in noise
    assert named([*A1, white, "network.sensing.every_s=0.001"]) == []
    assert named([*A1, 'network.sensing.noise={kind="ou", std=0.002, tau_s=0.01}']) == []
    assert named([*A1, "network.comm.loss.p=0.3"]) == []  # the unread channel is warned about elsewhere
    # a run goes on as given: the per-step forms still load and run
    assert load(STUDY, A2).network.model("comm", 3, 4).loss.p == 0.8


# --------------------------------------------------------------------------- what it shows
def test_the_asymmetric_loss_drift_converges_in_dt_once_the_comm_interval_is_in_seconds() -> None:
    def mean_error(sets: list[str], one_way: bool = True) -> list[float]:
        head = A2 if one_way else A2[:2]
        scn = load(STUDY, [*head, "run.T=20", "run.tail_from=10", *sets])
        return [metrics_of(s, simulate(s))["mean_error_max_tail"] for s in (rescale(scn, f) for f in (1, 4))]

    # At the study's dt = 1.25e-4 and dt / 4, T = 20 s (measured: per step 0.0104 and 0.0027;
    # every 1 ms 0.202 and 0.214).
    per_step = mean_error([])
    per_second = mean_error(["network.comm.every_s=0.001"])
    # per step, the loss rate grows as dt shrinks and the drift falls with it, far beyond 10 %
    assert per_step[1] < 0.5 * per_step[0]
    assert abs(per_second[1] - per_second[0]) <= 0.10 * abs(per_second[1])
    # what moves is the hold's (its mean age is (h - dt) / 2): the loss's own share, one-way minus
    # symmetric at the same interval, moves far less
    symmetric = mean_error(["network.comm.every_s=0.001"], one_way=False)
    share = [a - b for a, b in zip(per_second, symmetric, strict=True)]
    assert share[0] > 0 and abs(share[1] - share[0]) <= 0.02 * share[1]
