"""The pure one-agent stepper, run agent by agent in lockstep, reproduces the in-process engine."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.agent import AgentStepper, NeighbourFilter
from sim.engine import simulate
from sim.scenario import load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def lockstep(scn):
    """Step one AgentStepper per agent, each seeing only its neighbours' values of the same step."""
    steppers = {a.id: AgentStepper(a, scn.run.dt) for a in scn.agents}
    every, n = scn.run.sample_every, scn.run.n_steps
    xs, vs, ps, ths = [], [], [], []

    def sample():
        xs.append([list(steppers[i].x) for i in scn.ids])
        vs.append([list(steppers[i].v) for i in scn.ids])
        ths.append([list(steppers[i].theta_hat) for i in scn.ids])
        if scn.algorithm == 2:
            ps.append([list(steppers[i].p) for i in scn.ids])

    for k in range(n):
        if k % every == 0:
            sample()
        if scn.algorithm == 1:
            msgs = {i: list(s.x) for i, s in steppers.items()}
            for a in scn.agents:
                steppers[a.id].step_alg1([msgs[j] for j in a.neighbours])
        else:
            msgs = {i: NeighbourFilter(list(s.p), list(s.q), s.filter_gain()) for i, s in steppers.items()}
            for a in scn.agents:
                steppers[a.id].step_alg2([msgs[j] for j in a.neighbours])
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
