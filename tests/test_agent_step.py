"""The pure one-agent stepper, run agent by agent in lockstep, reproduces the in-process engine.

With control periods and offsets too: an agent updates its law every ``period``
steps from ``offset`` and holds its input between, and its neighbours hold its
last published message (ideal links, so no channel model is needed here).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.model.stepper import AgentStepper, NeighbourFilter
from sim.engine.batch import simulate
from sim.scenario.model import load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def lockstep(scn):
    """Step one AgentStepper per agent, each seeing only what its neighbours last published.

    An agent publishes its values of step k at its update steps only; on ideal links its
    neighbours hold the last one (None before the first, which leaves it out of their sums).
    With period 1 and offset 0 everywhere that is every neighbour's value of the current step.
    """
    steppers = {a.id: AgentStepper(a, scn.run.dt) for a in scn.agents}
    every, n = scn.run.sample_every, scn.run.n_steps
    xs, vs, ps, ths = [], [], [], []
    held = {i: None for i in scn.ids}

    def sample():
        xs.append([list(steppers[i].x) for i in scn.ids])
        vs.append([list(steppers[i].v) for i in scn.ids])
        ths.append([list(steppers[i].theta_hat) for i in scn.ids])
        if scn.algorithm == 2:
            ps.append([list(steppers[i].p) for i in scn.ids])

    for k in range(n):
        if k % every == 0:
            sample()
        for i, s in steppers.items():
            if s.updates:
                held[i] = list(s.x) if scn.algorithm == 1 else NeighbourFilter(list(s.p), list(s.q), s.filter_gain())
        for a in scn.agents:
            st = steppers[a.id]
            if scn.algorithm == 1:
                st.step_alg1([held[j] for j in a.neighbours])
            else:
                st.step_alg2([held[j] for j in a.neighbours])
    sample()
    return np.array(xs), np.array(vs), ths, (np.array(ps) if ps else None)


CASES = [
    ("paper.toml", ["algorithm.mode=robust"]),
    ("paper-filter.toml", []),
    ("paper-filter.toml", ["algorithm.coupling=node"]),
    ("paper.toml", ["algorithm.mode=robust", "algorithm.id=2", "algorithm.coupling=node"]),
]


@pytest.mark.parametrize(("name", "sets"), CASES)
def test_stepper_matches_engine(name: str, sets: list[str]) -> None:
    scn = load(EXAMPLES / name, [*sets, "run.T=3.0", "run.tail_from=2.0", "run.sample_dt=0.01"])
    res = simulate(scn)
    x, v, ths, p = lockstep(scn)
    assert x.shape == res.x.shape
    np.testing.assert_allclose(x, res.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v, res.v, rtol=0, atol=1e-12)
    if p is not None:
        np.testing.assert_allclose(p, res.p, rtol=0, atol=1e-12)
    for n, a in enumerate(scn.agents):
        if a.kind == "euler-lagrange":
            got = np.array([row[n] for row in ths])
            np.testing.assert_allclose(got, res.theta_hat[:, n, : len(a.theta_hat0)], rtol=0, atol=1e-12)


ARMS = [f'agents.{i}.plant={{ model = "two-link-arm", m1 = 1.0, m2 = 0.8, lc2 = 0.4 }}' for i in (5, 6)] + [
    f"agents.{i}.theta_hat0=[0.0, 0.0, 0.0, 0.0, 0.0]" for i in (5, 6)
]


@pytest.mark.parametrize(
    ("name", "sets"),
    [
        ("paper.toml", []),  # sgn, as printed: chaotic, so only identical arithmetic agrees
        ("paper-filter.toml", ["algorithm.mode=paper"]),
        ("paper-filter.toml", ["graph.kind=star"]),  # uneven degrees: the engine re-ranks its sums
        ("paper.toml", ["algorithm.mode=robust", "graph.kind=star"]),
        ("paper-filter.toml", ARMS),
    ],
)
def test_stepper_matches_engine_bit_for_bit(name: str, sets: list[str]) -> None:
    # T = 2 s ends before the sgn runs diverge (t = 2.5 s).
    scn = load(EXAMPLES / name, [*sets, "run.T=2.0", "run.tail_from=1.0", "run.sample_dt=0.01"])
    res = simulate(scn)
    assert not res.diverged
    x, v, ths, p = lockstep(scn)
    np.testing.assert_array_equal(x, res.x)
    np.testing.assert_array_equal(v, res.v)
    for n, a in enumerate(scn.agents):  # an Euler-Lagrange agent's estimates too
        got = np.array([t[n] for t in ths]).reshape(len(ths), len(a.theta_hat0))
        np.testing.assert_array_equal(got, res.theta_hat[:, n, : len(a.theta_hat0)])
    if p is not None:
        np.testing.assert_array_equal(p, res.p)


def assert_same_as_engine(scn) -> None:
    res = simulate(scn)
    assert not res.diverged
    x, v, ths, p = lockstep(scn)
    np.testing.assert_array_equal(x, res.x)
    np.testing.assert_array_equal(v, res.v)
    for n, a in enumerate(scn.agents):
        got = np.array([t[n] for t in ths]).reshape(len(ths), len(a.theta_hat0))
        np.testing.assert_array_equal(got, res.theta_hat[:, n, : len(a.theta_hat0)])
    if p is not None:
        np.testing.assert_array_equal(p, res.p)


# Agent 1, 3 and 5 are of each kind; periods and offsets differ so that updates interleave.
TIMING = ["agents.1.period=3", "agents.1.offset=2", "agents.3.period=2", "agents.4.offset=7", "agents.5.period=4",
          "agents.5.offset=1", "agents.6.period=2", "agents.6.offset=3"]  # fmt: skip


@pytest.mark.parametrize(
    ("name", "sets"),
    [
        ("paper.toml", ["algorithm.mode=robust"]),
        ("paper-filter.toml", []),
        ("paper-filter.toml", ["algorithm.coupling=node"]),
        ("paper-filter.toml", ARMS),
    ],
)
def test_control_periods_and_offsets_match_the_engine_bit_for_bit(name: str, sets: list[str]) -> None:
    scn = load(EXAMPLES / name, [*sets, *TIMING, "run.T=2.0", "run.tail_from=1.0", "run.sample_dt=0.01"])
    assert {a.period for a in scn.agents} == {1, 2, 3, 4}
    assert_same_as_engine(scn)


def lone(kind_id: int, algorithm: int, period: int, offset: int, *sets: str):
    """Agent ``kind_id`` of the paper's example alone (no neighbours), with a control period and offset."""
    name = "paper.toml" if algorithm == 1 else "paper-filter.toml"
    scn = load(EXAMPLES / name, ["algorithm.mode=robust", "run.T=1.0", "run.tail_from=0.5", *sets])
    return replace(scn.agent(kind_id), neighbours=(), incoming=(), period=period, offset=offset), scn.run.dt


@pytest.mark.parametrize("algorithm", [1, 2])
@pytest.mark.parametrize("kind_id", [1, 3, 5])
def test_the_input_is_held_between_updates_and_zero_before_the_first(algorithm: int, kind_id: int) -> None:
    period, offset = 4, 6
    spec, dt = lone(kind_id, algorithm, period, offset)
    st = AgentStepper(spec, dt)
    h = float(period) * dt
    for k in range(40):
        x, v, th, u = list(st.x), list(st.v), list(st.theta_hat), list(st.u)
        p, q = (list(st.p), list(st.q)) if algorithm == 2 else (None, None)
        updating = st.updates
        assert updating == (k >= offset and (k - offset) % period == 0)
        if algorithm == 1:
            st.step_alg1([])
        else:
            st.step_alg2([])
        if k < offset:
            assert st.u == [0.0] * spec.dim  # no input before the first update
        if not updating:
            assert st.u == u and st.theta_hat == th  # held input, still controller states
            if algorithm == 2:
                assert st.p == p and st.q == q
        elif algorithm == 2:
            qd = [(b - a) / h for a, b in zip(q, st.q, strict=True)]
            np.testing.assert_allclose(st.p, [a + h * b for a, b in zip(p, q, strict=True)], rtol=0, atol=0)
            assert any(c != 0 for c in qd)
        # the plant integrates every step, with dt and the held input
        if spec.kind == "single":
            assert st.v == st.u
            assert st.x == [a + dt * b for a, b in zip(x, st.u, strict=True)]
        elif spec.kind == "double":
            assert st.x == [a + dt * b for a, b in zip(x, v, strict=True)]
            assert st.v == [a + dt * b for a, b in zip(v, st.u, strict=True)]
        else:
            acc = spec.plant.acceleration_floats(v, st.u)
            assert st.x == [a + dt * b for a, b in zip(x, v, strict=True)]
            assert st.v == [a + dt * b for a, b in zip(v, acc, strict=True)]


def test_an_euler_lagrange_estimate_moves_by_period_dt_times_its_rate() -> None:
    spec, dt = lone(5, 1, 3, 0)
    one, three = AgentStepper(replace(spec, period=1), dt), AgentStepper(spec, dt)
    one.step_alg1([])
    three.step_alg1([])
    rate = [(b - a) / dt for a, b in zip(spec.theta_hat0, one.theta_hat, strict=True)]
    assert any(rate)
    np.testing.assert_allclose(three.theta_hat, [a + 3 * dt * b for a, b in zip(spec.theta_hat0, rate, strict=True)])
    assert one.u == three.u and one.x == three.x and one.v == three.v  # the same law at step 0


def test_an_inactive_neighbour_is_a_zero_term_in_its_place() -> None:
    scn = load(EXAMPLES / "paper-filter.toml", ["run.T=1.0", "run.tail_from=0.5"])
    spec = scn.agent(1)  # neighbours 2 and 6
    nb = NeighbourFilter([9.0, 3.0], [0.5, -0.25], 7.0)
    a, b = AgentStepper(spec, scn.run.dt), AgentStepper(spec, scn.run.dt)
    a.step_alg2([None, nb])
    b.step_alg2([NeighbourFilter(list(b.p), list(b.q), b.filter_gain()), nb])  # a neighbour equal to itself
    # sat(0) = 0: a neighbour at the same filter state contributes exactly the zero an inactive one does
    assert a.p == b.p and a.q == b.q and a.x == b.x
    c = AgentStepper(spec, scn.run.dt)
    c.step_alg2([None, None])
    d = AgentStepper(replace(spec, neighbours=(), incoming=()), scn.run.dt)
    d.step_alg2([])
    assert c.q == d.q  # edge-wise: no active neighbour is no coupling


@pytest.mark.parametrize("sets", [[], ["algorithm.coupling=node"], ["algorithm.mode=paper"]])
def test_the_plane_written_out_takes_the_general_steps_bit_for_bit(sets: list[str]) -> None:
    """Algorithm 2 in the plane (written out per component) against the general loops, inactive links too."""
    scn = load(EXAMPLES / "paper-filter.toml", ["run.T=1", "run.tail_from=0", *sets])
    rng = np.random.default_rng(0)
    for spec in scn.agents:
        fast, general = AgentStepper(spec, scn.run.dt), AgentStepper(spec, scn.run.dt)
        general._plane = False
        for k in range(300):
            nbs = [
                None if rng.random() < 0.2 else NeighbourFilter(tuple(rng.normal(size=2)), tuple(rng.normal(size=2)),
                                                                float(rng.uniform(0, 3)))
                for _ in spec.neighbours
            ]  # fmt: skip
            fast.step_alg2(nbs)
            general.step_alg2(nbs)
            for name in ("x", "v", "p", "q", "theta_hat", "u"):
                assert repr(getattr(fast, name)) == repr(getattr(general, name)), (spec.id, k, name)
