"""The engine under impairments: zero impairments change nothing, batches equal single runs, seeds,
control periods and delays against an independent loop, and the summary's counts."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from agents.channel.models import ChannelModel, Delay, Link, Loss
from sim.engine.batch import simulate, simulate_batch
from sim.results.outputs import write_outputs
from sim.results.summary import summary
from sim.scenario.model import Scenario, from_dict, load

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
FILTER = ROOT / "examples" / "paper-filter.toml"
IMPAIRED = ROOT / "examples" / "impaired.toml"
SHORT = ["run.T=4", "run.tail_from=2", "algorithm.mode=robust"]
NOISY = ChannelModel(
    delay=Delay("normal", mean=0.02, std=0.005),
    loss=Loss("gilbert-elliott", p=0.01, r=0.3),
    noise_std=0.05,
    duplicate=0.05,
    stale_after=0.3,
)


def with_links(scn: Scenario, model: ChannelModel, seed: int | None = None) -> Scenario:
    """Every agent's incoming links set to ``model`` (comm and sensing alike)."""
    s = scn.run.seed if seed is None else seed
    agents = tuple(
        dataclasses.replace(
            a,
            incoming=tuple(
                Link(a.channel, j, a.id, model, s, scn.agent(j).period, scn.agent(j).offset) for j in a.neighbours
            ),
        )
        for a in scn.agents
    )
    return dataclasses.replace(scn, agents=agents)


def same(a, b) -> bool:
    fields = ("x", "v", "theta_hat") + (("p", "q") if a.p is not None else ())
    return all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True) for f in fields)


@pytest.mark.parametrize("path", [PAPER, FILTER])
def test_zero_impairments_through_the_link_feed_reproduce_the_ideal_run_bit_for_bit(path):
    scn = load(path, SHORT)
    ideal = simulate(scn)
    # A finite but unreachable stale_after makes the links non-ideal, so the run takes the
    # impaired path (schedule, ring, held values) with nothing to impair.
    through_feed = simulate(with_links(scn, ChannelModel(stale_after=1e9)))
    assert same(ideal, through_feed)
    assert through_feed.link_counts is not None
    assert (through_feed.link_counts.offered == scn.run.n_steps).all()
    assert (through_feed.link_counts.delivered == scn.run.n_steps).all()


@pytest.mark.parametrize("path", [PAPER, FILTER])
def test_impairments_change_the_run_and_a_seed_reproduces_it(path):
    scn = load(path, SHORT)
    a = simulate(with_links(scn, NOISY, seed=3))
    b = simulate(with_links(scn, NOISY, seed=3))
    c = simulate(with_links(scn, NOISY, seed=4))
    assert same(a, b)
    assert not same(a, c)
    assert not same(a, simulate(scn))
    assert a.link_counts.lost.sum() > 0 and a.link_counts.duplicated.sum() > 0


@pytest.mark.parametrize("path", [PAPER, FILTER])
def test_a_batch_of_differently_impaired_variants_equals_the_runs_one_by_one(path):
    scn = load(path, SHORT)
    models = [
        NOISY,
        ChannelModel(),
        ChannelModel(delay=Delay("constant", value=0.004), reorder=True, duplicate=0.3),
        ChannelModel(loss=Loss("bernoulli", p=0.3), stale_after=0.01),
    ]
    variants = [with_links(scn, m, seed=n) for n, m in enumerate(models)]
    batch = simulate_batch(variants)
    for n, v in enumerate(variants):
        one = simulate(v)
        got = batch.variant(n)
        assert same(one, got), n
        for f in ("offered", "lost", "delivered", "duplicated", "discarded_old", "stale_steps", "delay_sum_ns"):
            assert np.array_equal(getattr(one.link_counts, f), getattr(got.link_counts, f)), (n, f)


STUDY = ROOT / "examples" / "study-sensing-vs-comm.toml"
# Algorithm 1 at dt = 1e-3 without a hold and a fixed narrow boundary layer: sensing noise diverges it.
DIVERGING = ["run.dt=1e-3", "run.T=12", "run.tail_from=6", "network.sensing.every=1", "algorithm.eps=0.0625",
             'network.sensing.noise={kind="gaussian", std=0.0}']  # white noise per step, as measured  # fmt: skip
LOSSY = ['network.sensing.loss={kind="bernoulli", p=0.05}', "network.sensing.stale_after=0.0015"]
DELAYED = [*LOSSY, 'network.sensing.delay={kind="uniform", low=0.0, high=0.002}']


def test_a_variant_diverging_in_a_batch_counts_what_it_counts_alone_and_nothing_after():
    variants = [
        load(STUDY, DIVERGING + DELAYED + ["network.sensing.noise.std=0.003", "run.seed=1"]),  # diverges at 8 s
        load(STUDY, DIVERGING + LOSSY + ["network.sensing.noise.std=0.003", "run.seed=3"]),  # at 11.7 s
        load(STUDY, DIVERGING + LOSSY + ["network.sensing.noise.std=0.003", "run.seed=1"]),  # runs to the end
        load(STUDY, DIVERGING + LOSSY + ["network.sensing.noise.std=0.0"]),  # runs to the end
    ]
    batch = simulate_batch(variants)
    assert batch.diverged.tolist() == [True, True, False, False]
    n_steps = variants[0].run.n_steps
    assert batch.steps_done == n_steps
    stops = []
    for n, v in enumerate(variants):
        one, got = simulate(v), batch.variant(n)
        assert same(one, got), n
        assert one.diverged == got.diverged and one.diverged_at == got.diverged_at, n
        assert one.steps_done == got.steps_done, n
        for f in one.link_counts.FIELDS:
            assert np.array_equal(getattr(one.link_counts, f), getattr(got.link_counts, f)), (n, f)
        assert np.array_equal(one.stale_log, got.stale_log), n
        assert len(one.stale_log) > 0, n
        stops.append(got.steps_done)
    # Inside a chunk, not at its end (the batch's chunks are 7,281 steps, a single run's 8,192).
    assert 0 < stops[0] < stops[1] < n_steps and stops[2:] == [n_steps, n_steps]
    for n in (0, 1):
        # A run that diverged at step k counts as the run of k steps: a copy due after k is not delivered.
        k = stops[n]
        cut = dataclasses.replace(variants[n], run=dataclasses.replace(variants[n].run, T=k * 1e-3))
        assert cut.run.n_steps == k
        short, got = simulate(cut), batch.variant(n)
        assert short.diverged_at == got.diverged_at and short.steps_done == k  # its last sample: the same state
        for f in short.link_counts.FIELDS:
            assert np.array_equal(getattr(short.link_counts, f), getattr(got.link_counts, f)), (n, f)
        assert np.array_equal(short.stale_log, got.stale_log), n
        assert (got.link_counts.offered == k).all()


def test_the_stale_log_keeps_each_variants_first_intervals_as_its_run_alone():
    scn = load(PAPER, SHORT)
    model = ChannelModel(loss=Loss("bernoulli", p=0.5), stale_after=0.001)
    variants = [with_links(scn, model, seed=n) for n in range(3)]
    batch = simulate_batch(variants)
    for n, v in enumerate(variants):
        one = simulate(v)
        assert len(one.stale_log) == 1000  # the log's cap: the batch's three variants have more than 1000 together
        assert np.array_equal(one.stale_log, batch.variant(n).stale_log), n


def independent_single_integrators(T: float, dt: float, delay_steps: int, periods: list[int], offsets: list[int]):
    """Three single integrators on the path 1-2-3 under Algorithm 1 (sat), written out by hand.

    Each agent publishes its position at its update steps; a receiver uses the newest
    position published at least ``delay_steps`` ago, and leaves a neighbour out of its
    sum until it has one. Between updates the velocity command is held (zero before the first).
    """
    n = round(T / dt)
    beta, eps = 2.0, 0.5
    nbrs = {0: [1], 1: [0, 2], 2: [1]}
    x = np.array([[0.0], [1.0], [3.0]])
    u = np.zeros((3, 1))
    published: list[dict[int, np.ndarray]] = [{}, {}, {}]
    out = []
    for k in range(n):
        out.append(x.copy())
        for i in range(3):
            if k >= offsets[i] and (k - offsets[i]) % periods[i] == 0:
                published[i][k] = x[i].copy()
        new_u = u.copy()
        for i in range(3):
            if not (k >= offsets[i] and (k - offsets[i]) % periods[i] == 0):
                continue
            e = None
            for j in nbrs[i]:
                usable = [m for m in published[j] if m + delay_steps <= k]
                term = x[i] - published[j][max(usable)] if usable else np.zeros(1)
                e = term if e is None else e + term
            r = np.array([float(i)])
            new_u[i] = 0.0 - (beta * np.clip(e / eps, -1, 1) + (x[i] - r))
        u = new_u
        x = x + dt * u
    return np.array(out)


def test_delays_and_control_periods_against_an_independent_loop():
    dt, T, delay_steps = 1e-2, 2.0, 3
    periods, offsets = [1, 2, 3], [0, 1, 2]
    raw = {
        "run": {"T": T, "dt": dt, "tail_from": 1.0, "sample_dt": dt},
        "algorithm": {"id": 1, "mode": "robust", "eps": 0.5, "beta": 2.0},
        "graph": {"edges": [[1, 2], [2, 3]]},
        "network": {"sensing": {"delay": {"kind": "constant", "value": delay_steps * dt}}},
        "agents": [
            {
                "id": i + 1,
                "kind": "single",
                "x0": [[0.0], [1.0], [3.0]][i],
                "reference": {"kind": "constant", "value": [float(i)]},
                "period": periods[i],
                "offset": offsets[i],
            }
            for i in range(3)
        ],
    }
    res = simulate(from_dict(raw))
    ref = independent_single_integrators(T, dt, delay_steps, periods, offsets)
    np.testing.assert_allclose(res.x[: len(ref)], ref, atol=1e-12, rtol=0)


def test_a_control_period_slows_what_the_agents_do():
    scn = load(FILTER, SHORT)
    slow = from_dict({**_raw(FILTER, SHORT), "agents": [{**a, "period": 2} for a in _raw(FILTER, SHORT)["agents"]]})
    a, b = simulate(scn), simulate(slow)
    assert not same(a, b)
    assert not b.diverged  # the automatic width is chosen for the slower controller's step
    assert slow.options.eps > scn.options.eps


def _raw(path: Path, overrides: list[str]) -> dict:
    import tomllib

    from sim.scenario.overrides import apply_override

    raw = tomllib.loads(path.read_text())
    for o in overrides:
        apply_override(raw, o)
    return raw


def test_summary_names_the_impairments_and_links_csv_has_every_link(tmp_path):
    scn = load(IMPAIRED, ["run.T=3", "run.tail_from=1"])
    res = simulate(scn)
    summ = summary(scn, res)
    imp = summ["impairments"]
    assert imp["impaired"] is True
    comm = imp["comm"]
    assert comm["links"] == 12 and imp["sensing"]["links"] == 0
    assert comm["offered"] == 12 * scn.run.n_steps
    assert comm["lost"] > 0 and 0.015 < comm["delay_s"]["p50"] < 0.025
    assert comm["delivered"] + comm["lost"] <= comm["offered"]
    write_outputs(tmp_path, scn, res, summ, figure=False)
    with open(tmp_path / "links.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 12
    by = {(int(r["from"]), int(r["to"])): r for r in rows}
    # The file's override: agent 4 loses half of agent 3's messages, 3 keeps the comm table's loss.
    assert int(by[(3, 4)]["lost"]) / int(by[(3, 4)]["offered"]) == pytest.approx(0.5, abs=0.05)
    assert int(by[(4, 3)]["lost"]) < int(by[(3, 4)]["lost"]) / 4
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["impairments"]["comm"]["lost"] == comm["lost"]


def test_an_ideal_run_reports_a_perfect_network():
    scn = load(FILTER, SHORT)
    imp = summary(scn, simulate(scn))["impairments"]
    assert imp["impaired"] is False
    assert imp["comm"]["offered"] == imp["comm"]["delivered"] == 12 * scn.run.n_steps
    assert imp["comm"]["lost"] == 0 and imp["comm"]["delay_s"]["max"] == 0.0


def test_stale_data_leaves_the_sums_and_is_reported():
    scn = load(FILTER, SHORT + ["network.comm.loss.kind=gilbert-elliott", "network.comm.loss.p=0.002",
                                "network.comm.loss.r=0.01", "network.comm.stale_after=0.02"])  # fmt: skip
    res = simulate(scn)
    imp = summary(scn, res)["impairments"]
    assert imp["comm"]["stale_intervals"] > 0 and imp["comm"]["stale_s"] > 0
    first = imp["stale"][0]
    assert {"from", "to", "t_start", "duration_s", "channel"} <= set(first)
    assert first["duration_s"] is None or first["duration_s"] > 0
