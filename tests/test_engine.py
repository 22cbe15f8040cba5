"""The in-process engine: independent reference trajectories, ALGORITHMS.md's findings, batching.

The findings are asserted as this implementation measures them on the paper's
example; where they differ from the paper's claims, the paper's claims lose.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest

from agents.model.references import sinusoid
from sim.engine.batch import EdgeDiff, NeighbourSum, simulate, simulate_batch
from sim.results.metrics import consensus_error, mean_error, summarise
from sim.scenario.graph import generate_graph
from sim.scenario.model import from_dict, load
from tests.npz import read_npz

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
PAPER = str(ROOT / "examples" / "paper.toml")
FILTER = str(ROOT / "examples" / "paper-filter.toml")


def raw(path: str) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def metrics(scn, res) -> dict:
    return summarise(res.t, res.x, res.r, res.r_avg, scn.run.tail_from, bool(res.diverged))


def all_double(d: dict) -> dict:
    for a in d["agents"]:
        a["kind"] = "double"
        a.pop("plant", None)
        a.pop("theta_hat0", None)
    return d


# --------------------------------------------------------------------------- independent reference
@pytest.mark.parametrize(
    ("name", "path", "sets"),
    [
        ("paper-alg2-sat0.5-edge", FILTER, ["algorithm.sign=sat", "algorithm.eps=0.5", "algorithm.coupling=edge"]),
        ("paper-alg1-sat0.5", PAPER, ["algorithm.sign=sat", "algorithm.eps=0.5"]),
    ],
)
def test_reproduces_independent_sat_trajectories_to_1e9(name: str, path: str, sets: list[str]) -> None:
    ref = read_npz(DATA / f"{name}.npz")
    res = simulate(load(path, sets))
    np.testing.assert_array_equal(res.t, ref["t"])
    np.testing.assert_allclose(res.x, ref["x"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.r_avg, ref["r_avg"], rtol=0, atol=1e-9)


def test_sgn_all_double_reference_tail_error_within_20_percent() -> None:
    # The sgn run is chaotic (a 1e-12 change of x(0) moves it by 0.14), so only its tail error compares.
    ref = read_npz(DATA / "paper-alg1-sgn-all-double.npz")
    tail = ref["t"] >= 60
    ref_err = np.linalg.norm(ref["x"] - ref["r_avg"][:, None], axis=-1).max(1)[tail].max()
    scn = from_dict(all_double(raw(PAPER)))
    m = metrics(scn, simulate(scn))
    assert not m["diverged"]
    assert abs(m["tracking_error_max_tail"] - ref_err) <= 0.2 * ref_err, (m, ref_err)


# --------------------------------------------------------------------------- ALGORITHMS.md findings
@pytest.mark.parametrize("dt", [1e-3, 2e-4])
def test_finding1_alg1_as_printed_diverges_with_el_agents(dt: float) -> None:
    scn = load(PAPER, [f"run.dt={dt}"])
    assert scn.mode == "paper"
    res = simulate(scn)
    assert res.diverged is True
    # measured: 2.5 s at dt = 1e-3, 11.3 s at 2e-4 (sgn runs are chaotic: bands, not values)
    lo, hi = (1.5, 4.0) if dt == 1e-3 else (6.0, 17.0)
    assert res.diverged_at is not None and lo <= res.diverged_at <= hi
    assert np.isnan(res.x[-1]).all()  # frozen at NaN after divergence
    assert metrics(scn, res)["tracking_error_max_tail"] is None


def test_alg2_as_printed_also_diverges_through_theta_hat() -> None:
    # Not in the paper: with sgn, q' jumps by 2 beta_i at every sign flip, and chi = mu (q - v) + q'
    # feeds that into theta_hat' = -Y^T s, exactly as nu does in Algorithm 1 (finding 1).
    res = simulate(load(FILTER, ["algorithm.mode=paper"]))
    assert res.diverged is True
    last = int(np.flatnonzero(np.isfinite(res.theta_hat[:, 5, 0]))[-1])
    assert np.abs(res.theta_hat[last, 4:]).max() > 100.0  # measured ~980; the true theta is [1.5, 0.6]
    assert np.abs(res.x[last]).max() < 50.0  # positions were still sane: the estimate blew up first


def test_finding2_nodewise_filter_reaches_consensus_not_the_average() -> None:
    d = all_double(raw(FILTER))
    d["agents"][0]["kind"] = d["agents"][1]["kind"] = "single"
    d["algorithm"]["mode"] = "paper"  # sgn + node-wise coupling, as printed
    scn = from_dict(d)
    res = simulate(scn)
    assert not res.diverged
    tail = res.t >= scn.run.tail_from
    assert consensus_error(res.p)[tail].max() < 0.2  # measured 0.09
    assert 2.0 < mean_error(res.p, res.r_avg)[tail].max() < 3.6  # measured 2.8; ALGORITHMS.md says about 2.7


def test_nodewise_filter_keeps_its_bias_with_the_boundary_layer() -> None:
    scn = load(FILTER, ["algorithm.coupling=node"])
    m = metrics(scn, simulate(scn))
    assert not m["diverged"]
    assert m["consensus_error_max_tail"] < 0.3  # measured 0.14
    assert 3.0 < m["mean_error_max_tail"] < 5.8  # measured 4.4 with eps = 0.29


def test_robust_alg2_tracks_the_average_at_dt_1e3() -> None:
    scn = load(FILTER)
    assert scn.mode == "robust" and scn.options.sign == "sat" and scn.options.coupling == "edge"
    assert scn.options.eps_auto
    m = metrics(scn, simulate(scn))
    assert not m["diverged"]
    assert m["tracking_error_max_tail"] < 0.2  # the bound; measured 0.077 with eps = 0.29
    assert m["tracking_error_max_tail"] > 0.03  # a boundary layer of width 0.29 cannot track exactly
    assert m["mean_error_max_tail"] < 1e-3  # the edge-wise coupling preserves the mean
    assert m["settling_time"] is not None and m["settling_time"] < 20.0


@pytest.mark.slow
def test_robust_alg2_tracks_the_average_at_dt_2e4() -> None:
    # The width the former step-bound rule gave at 2e-4, pinned: auto no longer narrows with dt.
    scn = load(FILTER, ["run.dt=2e-4", "algorithm.eps=0.05815"])
    m = metrics(scn, simulate(scn))
    assert m["tracking_error_max_tail"] < 0.02  # the bound; measured 0.016 with eps = 0.058
    assert m["mean_error_max_tail"] < 1e-4  # measured 3e-5


def test_alg1_with_boundary_layer_is_bounded_but_biased() -> None:
    # Finding 3/4: mixed single/double/EL teams reach consensus, but the mean does not follow the average.
    scn = load(PAPER, ["algorithm.mode=robust"])
    m = metrics(scn, simulate(scn))
    assert not m["diverged"]
    assert m["consensus_error_max_tail"] < 0.05  # measured 0.025
    assert 0.6 < m["mean_error_max_tail"] < 1.2  # measured 0.89 at eps = 0.0625


def test_auto_eps_is_wider_than_a_diverging_width_and_narrow_enough_to_track() -> None:
    # At dt = 1e-3 the paper-filter example diverges for eps <= 0.17; auto must stay clear of it,
    # but not by so much that the layer costs accuracy (the stability limit is dt k / 2 = 0.23).
    auto = load(FILTER).options.eps
    assert 0.2 < auto < 0.5
    assert simulate(load(FILTER, ["algorithm.eps=0.12", "run.T=20", "run.tail_from=10"])).diverged is True


# --------------------------------------------------------------------------- batching and graph sums
def _variants(scn, n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        agents = []
        for a in scn.agents:
            kw = {
                "x0": tuple(np.array(a.x0) + rng.normal(size=a.dim)),
                "gains": dataclasses.replace(
                    a.gains, beta=a.gains.beta * rng.uniform(0.9, 1.2), eta=a.gains.eta * rng.uniform(1.0, 1.3)
                ),
                "reference": sinusoid(
                    rng.uniform(1, 10, a.dim), rng.uniform(0.05, 0.2, a.dim), rng.uniform(0, 3, a.dim)
                ),
            }
            if a.plant is not None:
                kw["plant"] = dataclasses.replace(
                    a.plant, m=a.plant.m * rng.uniform(0.5, 2), c=a.plant.c * rng.uniform(0.5, 2)
                )
            agents.append(dataclasses.replace(a, **kw))
        out.append(dataclasses.replace(scn, agents=tuple(agents)))
    return out


@pytest.mark.parametrize(
    ("path", "sets"),
    [
        (PAPER, ["algorithm.mode=robust"]),
        (FILTER, []),
        (FILTER, ["algorithm.sign=sgn", "algorithm.coupling=node"]),  # chaotic: only bit-identical arithmetic passes
        (PAPER, []),  # diverges: NaN after divergence in both
    ],
)
def test_batch_equals_separate_runs(path: str, sets: list[str]) -> None:
    scns = _variants(load(path, sets + ["run.T=5", "run.tail_from=2"]), 4, seed=3)
    batch = simulate_batch(scns)
    for b, s in enumerate(scns):
        one = simulate(s)
        got = batch.variant(b)
        for name in ("x", "v", "theta_hat", "r", "r_avg", "p", "q"):
            a, c = getattr(got, name), getattr(one, name)
            if a is None:
                assert c is None
                continue
            np.testing.assert_allclose(a, c, rtol=0, atol=1e-12, equal_nan=True, err_msg=name)
        assert got.diverged == one.diverged


def test_batch_with_shared_references_equals_separate_runs() -> None:
    base = load(FILTER, ["run.T=3", "run.tail_from=1"])
    scns = [
        dataclasses.replace(
            base, agents=tuple(dataclasses.replace(a, x0=tuple(np.array(a.x0) + b)) for a in base.agents)
        )
        for b in range(3)
    ]
    batch = simulate_batch(scns)
    for b, s in enumerate(scns):
        np.testing.assert_allclose(batch.x[b], simulate(s).x, rtol=0, atol=1e-12)


def test_batch_rejects_incompatible_variants() -> None:
    with pytest.raises(ValueError, match="a batch may vary only"):
        simulate_batch([load(PAPER, ["run.T=1", "run.tail_from=0"]), load(FILTER, ["run.T=1", "run.tail_from=0"])])


@pytest.mark.parametrize("seed", range(5))
def test_neighbour_sum_is_sequential_in_neighbour_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 60))
    edges = generate_graph("random", n, float(rng.uniform(1, min(8, n - 1))), seed)
    nbrs: dict[int, list[int]] = {i: [] for i in range(n)}
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    src = np.array([i for i in range(n) for _ in sorted(nbrs[i])])
    dst = np.array([j for i in range(n) for j in sorted(nbrs[i])])
    x = rng.normal(size=(n, 3, 2)) * 10.0 ** rng.integers(-3, 4, size=(n, 1, 1))
    ns = NeighbourSum(src, dst, n)
    got = ns(EdgeDiff(src, dst)(x))
    np.testing.assert_array_equal(ns.laplacian(x), got)
    want = np.zeros_like(x)
    for i in range(n):
        acc = x[i] - x[sorted(nbrs[i])[0]]
        for j in sorted(nbrs[i])[1:]:
            acc = acc + (x[i] - x[j])
        want[i] = acc
    np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------- behaviour
def test_interrupt_returns_what_was_run_marked_incomplete() -> None:
    calls = []

    def progress(frac: float) -> None:
        calls.append(frac)
        raise KeyboardInterrupt

    scn = load(FILTER, ["run.T=100"])
    res = simulate(scn, progress)
    assert res.complete is False
    assert 0 < res.steps_done < scn.run.n_steps
    done = np.isfinite(res.x[:, 0, 0])
    assert done.sum() >= 2 and not done[-1]


def test_one_agent_tracks_its_own_reference() -> None:
    d = raw(FILTER)
    d["agents"] = d["agents"][:1]
    d["graph"] = {}
    scn = from_dict(d)
    m = metrics(scn, simulate(scn))
    assert m["tracking_error_max_tail"] < 0.05


def test_two_link_arms_track_with_algorithm_2() -> None:
    d = raw(FILTER)
    for a in d["agents"][4:]:
        a["plant"] = {"model": "two-link-arm", "m1": 1.0, "m2": 0.8, "l1": 1.0, "lc1": 0.5, "lc2": 0.4}
        a["theta_hat0"] = [0.0] * 5
    for a in d["agents"]:
        a["reference"]["amplitude"] = [0.1 * x for x in a["reference"]["amplitude"]]
        a["x0"] = [0.1 * x for x in a["x0"]]
    d["run"].update(T=30.0, tail_from=20.0)
    scn = from_dict(d)
    m = metrics(scn, simulate(scn))
    assert not m["diverged"]
    assert m["tracking_error_max_tail"] < 0.1  # radians; references now up to 3 rad in amplitude


def test_large_random_graph_reaches_consensus() -> None:
    n = 400
    rng = np.random.default_rng(0)
    agents = [
        {
            "id": i + 1,
            "kind": ("single", "double", "euler-lagrange")[i % 3],
            "x0": rng.normal(size=2).tolist(),
            **({"plant": {"model": "point-mass", "m": 1.0, "c": 0.5}} if i % 3 == 2 else {}),
            "reference": {"kind": "sinusoid", "amplitude": [1.0 + i % 4, 2.0], "omega": [0.1, 0.2]},
        }
        for i in range(n)
    ]
    d = {
        "run": {"T": 10.0, "dt": 1e-3, "tail_from": 8.0},
        "algorithm": {"id": 2, "mode": "robust"},
        "graph": {"kind": "random", "mean_degree": 6.0, "seed": 1},
        "agents": agents,
    }
    scn = from_dict(d)
    m = metrics(scn, simulate(scn))
    assert not m["diverged"]
    assert m["mean_error_max_tail"] < 1e-2


def test_links_of_a_batch_come_in_scenario_order_for_every_variant() -> None:
    """Receivers in file order, each one's senders in neighbour order, variant after variant (kinds sorted inside)."""
    from sim.bench.engine import batch_variants, large_graph

    base = large_graph(30, 1, 0.01, seed=3)  # kinds interleaved: the engine's internal order differs from the file's
    res = simulate_batch(batch_variants(base, 2, seed=0, distinct_refs=False))
    want = [(j, a.id) for a in base.agents for j in a.neighbours]
    assert len(res.links) == 2 * len(want)
    for b in range(2):
        v = res.variant(b)
        assert [(lk.src, lk.dst) for lk in v.links] == want
        assert v.link_counts is not None and (v.link_counts.offered == res.steps_done).all()
    one = simulate(base)
    assert [(lk.src, lk.dst) for lk in one.links] == want and len(one.link_counts.offered) == len(want)
