"""The robust mode's adaptation option: the gradient law as printed, or the fixed sigma-modification.

``algorithm.adaptation = "sigma"`` (Ioannou & Sun, Robust Adaptive Control, 1996,
section 8.5.2) replaces the Euler-Lagrange agents' ``theta_hat' = -Y^T s`` by
``theta_hat' = -Y^T s - sigma (theta_hat - theta_hat0)``. The law is
:func:`agents.model.laws.adapt`, called by the agent's stepper and by the compiled engine.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agents.model import laws
from sim.engine.batch import simulate, simulate_batch
from sim.scenario.algorithm import DEFAULT_SIGMA
from sim.scenario.check import resolved
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load
from tests.equivalence import check_equivalent
from tests.test_agent_step import ARMS, TIMING, assert_same_as_engine

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
STUDY = EXAMPLES / "study-sensing-vs-comm.toml"
SHORT = ["run.T=2.0", "run.tail_from=1.0", "run.sample_dt=0.01"]
# Non-zero initial estimates, so that a law leaking to 0 instead of theta_hat0 would differ.
THETA0 = ["agents.5.theta_hat0=[0.8, 0.3]", "agents.6.theta_hat0=[2.0, 0.1]"]
SIGMA = ["algorithm.mode=robust", "algorithm.adaptation=sigma", "algorithm.sigma=0.5"]


# --------------------------------------------------------------------------- the law
def test_the_gradient_law_is_the_step_it_always_was() -> None:
    rng = np.random.default_rng(3)
    for th, yts, th0, h in rng.normal(size=(200, 4)):
        assert laws.adapt(th, yts, th0, h, 0.0) == th + h * -yts  # the same operations, bit for bit


def test_the_sigma_modification_leaks_the_estimate_to_its_initial_value() -> None:
    # With no regressor drive the estimate decays geometrically to theta0 at rate sigma.
    th, th0, h, sigma = 5.0, 1.0, 1e-3, 2.0
    for _ in range(1000):
        th = laws.adapt(th, 0.0, th0, h, sigma)
    assert th == pytest.approx(th0 + 4.0 * (1 - h * sigma) ** 1000, rel=1e-12)
    assert th == pytest.approx(th0 + 4.0 * math.exp(-sigma * 1.0), rel=1e-2)
    # With a drive it adds -sigma (theta - theta0) to the gradient rate.
    assert laws.adapt(3.0, 0.5, 1.0, 0.1, 0.2) == pytest.approx(3.0 + 0.1 * (-0.5 - 0.2 * 2.0), rel=1e-15)


# --------------------------------------------------------------------------- the scenario
def test_the_option_is_parsed_validated_and_shown() -> None:
    scn = load(EXAMPLES / "paper.toml", ["algorithm.mode=robust"])
    assert (scn.options.adaptation, scn.options.sigma, scn.options.leak) == ("gradient", 0.0, 0.0)
    assert resolved(scn)["adaptation"] == {"law": "gradient", "sigma": None}
    scn = load(EXAMPLES / "paper.toml", ["algorithm.mode=robust", "algorithm.adaptation=sigma"])
    assert scn.mode == "robust" and scn.options.leak == DEFAULT_SIGMA
    assert resolved(scn)["adaptation"] == {"law": "sigma", "sigma": DEFAULT_SIGMA}
    assert load(EXAMPLES / "paper.toml", ["algorithm.adaptation=sigma"]).mode == "custom"  # not the paper's law
    # sigma is read only by the sigma-modification: a gradient run is the same run whatever it says.
    a = load(EXAMPLES / "paper.toml", ["algorithm.mode=robust", "algorithm.sigma=3"])
    b = load(EXAMPLES / "paper.toml", ["algorithm.mode=robust"])
    assert a.options == b.options
    with pytest.raises(ScenarioError, match=r"algorithm\.adaptation: got 'leak'; allowed: gradient, sigma"):
        load(EXAMPLES / "paper.toml", ["algorithm.adaptation=leak"])
    for bad in ("0", "-1"):
        with pytest.raises(ScenarioError, match=r"algorithm\.sigma: must be > 0"):
            load(EXAMPLES / "paper.toml", ["algorithm.adaptation=sigma", f"algorithm.sigma={bad}"])
    with pytest.raises(ScenarioError, match=r"algorithm\.sigma: expected a leakage rate"):
        load(EXAMPLES / "paper.toml", ["algorithm.adaptation=sigma", "algorithm.sigma=fast"])


def test_hetdat_check_prints_the_adaptation(capsys: pytest.CaptureFixture[str]) -> None:
    from sim.cli import main

    assert main(["check", str(EXAMPLES / "paper.toml"), "--set", "algorithm.mode=robust",
                 "--set", "algorithm.adaptation=sigma", "--set", "algorithm.sigma=0.25"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "adaptation of the Euler-Lagrange agents: sigma-modification, sigma = 0.25 1/s" in out


# --------------------------------------------------------------------------- the engine and the agent
@pytest.mark.parametrize(
    ("name", "sets"),
    [
        ("paper.toml", [*SIGMA, *THETA0]),  # Algorithm 1, point masses
        ("paper-filter.toml", [*SIGMA, *THETA0]),  # Algorithm 2, point masses
        ("paper-filter.toml", [*SIGMA, *ARMS, "agents.5.theta_hat0=[0.3, 0.1, 0.05, 0.2, 0.1]"]),  # two-link arms
        ("paper.toml", [*SIGMA, *THETA0, *TIMING]),  # held inputs: the leak over period dt
    ],
)
def test_sigma_modification_engine_equals_the_agent_stepper_bit_for_bit(name: str, sets: list[str]) -> None:
    scn = load(EXAMPLES / name, [*sets, *SHORT])
    assert scn.options.leak == 0.5
    assert_same_as_engine(scn)
    # ... and the option changed the run: the same scenario with the gradient law estimates otherwise.
    grad = simulate(load(EXAMPLES / name, [*sets, *SHORT, "algorithm.adaptation=gradient"]))
    assert not np.array_equal(grad.theta_hat, simulate(scn).theta_hat)


def test_sigma_modification_networked_lockstep_equals_the_engine() -> None:
    noisy = ["network.sensing.noise.std=0.001", "run.T=1", "run.tail_from=0.5", "run.timeout_s=20"]
    scn = load(EXAMPLES / "paper.toml", [*SIGMA, *THETA0, *noisy])
    eq = check_equivalent(scn)
    assert eq.result.complete and not eq.reference.diverged
    np.testing.assert_array_equal(eq.result.theta_hat, eq.reference.theta_hat)
    assert eq.max_diff == 0.0


def test_a_batch_of_sigma_variants_equals_them_one_by_one() -> None:
    scns = [load(EXAMPLES / "paper.toml", [*SIGMA, *THETA0, *SHORT, f"agents.5.plant.m={m}"]) for m in (1.0, 2.0)]
    batch = simulate_batch(scns)
    for b, scn in enumerate(scns):
        np.testing.assert_array_equal(batch.theta_hat[b], simulate(scn).theta_hat)
    with pytest.raises(ValueError, match="differs from variant 0"):
        simulate_batch([scns[0], load(EXAMPLES / "paper.toml", [*SIGMA[:2], *THETA0, *SHORT])])


# --------------------------------------------------------------------------- what it does under noise
def test_sigma_modification_keeps_the_noisy_study_run_bounded() -> None:
    # The study's Algorithm 1, eps fixed, sensing noise std 0.001 at dt = 1e-3: the gradient law
    # diverges at 42.3 s; the sigma-modification (sigma = 0.1 1/s) runs the 100 s bounded. Its
    # estimates stay large (the peak is the transient's, not noise drift): measured 2252 against
    # the gradient's 3167 before it diverged, and below the point mass's explicit-Euler limit.
    sets = [
        "run.dt=1e-3",
        "network.sensing.every=1",
        "algorithm.id=1",
        "algorithm.eps=0.0625",
        'network.sensing.noise={ kind = "gaussian", std = 0.001 }',
    ]  # fmt: skip  (white, per step, as measured)
    grad = load(STUDY, sets)
    sig = load(STUDY, [*sets, "algorithm.adaptation=sigma"])
    assert grad.run.T == 100.0 and grad.run.dt == 1e-3 and sig.options.leak == 0.1
    rg, rs = simulate(grad), simulate(sig)
    assert rg.diverged and rg.diverged_at == pytest.approx(42.3, abs=0.05)
    assert not rs.diverged and rs.complete
    el = [n for n, a in enumerate(sig.agents) if a.kind == "euler-lagrange"]
    peak_g = np.nanmax(np.abs(rg.theta_hat[:, el, :2]))
    peak_s = np.max(np.abs(rs.theta_hat[:, el, :2]))
    assert np.isfinite(rs.theta_hat[:, el, :2]).all()
    assert peak_s < 0.75 * peak_g
    # m_hat dt / m, where the gradient run lost the Euler-Lagrange velocity loop near 2.5.
    for n in el:
        m = sig.agents[n].plant.m
        assert np.max(rs.theta_hat[:, n, 0]) * sig.run.dt / m < 2.5


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_sigma_modification_agent_processes_over_the_router_equal_the_engine() -> None:
    # Agent processes load the file with the overrides themselves: the option reaches them by the parser.
    sets = [*SIGMA, *THETA0, "network.sensing.noise.std=0.001", "run.T=1", "run.tail_from=0.5"]
    eq = check_equivalent((EXAMPLES / "paper.toml", sets), transport="router")
    assert eq.result.complete and not eq.reference.diverged
    assert eq.max_diff == 0.0  # bit for bit (the requirement is 1e-9)
    # What the processes kept of every step (their files' largest |theta_hat|) is the engine's too.
    from sim.results.summary import summary

    scn = load(EXAMPLES / "paper.toml", sets)
    net, ref = summary(scn, eq.result, eq.extra)["adaptation"], summary(scn, eq.reference)["adaptation"]
    assert net == ref and {e["theta_hat_max_over"] for e in net.values()} == {"steps"}


def test_the_summary_names_the_adaptation_law() -> None:
    from sim.results.summary import summary

    leaky = ["algorithm.adaptation=sigma", "algorithm.sigma=0.5"]
    for sets, law, sigma in ([], "gradient", None), (leaky, "sigma", 0.5):
        scn = load(STUDY, ["algorithm.id=1", "run.T=0.05", "run.tail_from=0", *sets])
        opts = summary(scn, simulate(scn))["options"]
        assert (opts["adaptation"], opts["sigma"]) == (law, sigma)


def test_a_leak_faster_than_the_control_interval_is_refused() -> None:
    sets = ["algorithm.adaptation=sigma", "run.dt=1e-3"]
    assert load(EXAMPLES / "paper.toml", [*sets, "algorithm.sigma=999"]).options.leak == 999
    with pytest.raises(ScenarioError, match=r"^algorithm\.sigma: 1000(\.0)? 1/s times the longest control interval"):
        load(EXAMPLES / "paper.toml", [*sets, "algorithm.sigma=1000"])
    with pytest.raises(ScenarioError, match=r"give algorithm\.sigma < 250 1/s"):
        load(EXAMPLES / "paper.toml", [*sets, "algorithm.sigma=300", "agents.1.period=4"])
