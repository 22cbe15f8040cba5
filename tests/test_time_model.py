"""Issue 18: the integration step, the control period and the boundary-layer width kept apart; accuracy warnings."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.controllers import ACCURACY_RATIO, LAYER_TIME_S
from sim.engine.batch import simulate
from sim.results.summary import summary
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PAPER, FILTER, STUDY = EXAMPLES / "paper.toml", EXAMPLES / "paper-filter.toml", EXAMPLES / "study-sensing-vs-comm.toml"


@pytest.mark.parametrize("path", [PAPER, FILTER, STUDY])
def test_eps_does_not_change_when_only_dt_changes(path: Path) -> None:
    widths = {load(path, ["algorithm.mode=robust", f"run.dt={dt}"]).options.eps for dt in (1e-3, 5e-4, 2.5e-4, 1e-4)}
    assert len(widths) == 1
    scn = load(path, ["algorithm.mode=robust"])
    # the rule: the layer's time constant eps / k is fixed
    assert scn.options.eps == pytest.approx(scn.stiffest_gain * LAYER_TIME_S, rel=1e-12)
    assert "tau_layer" in scn.eps_rule


def test_auto_width_keeps_the_studys_values_at_dt_1e3() -> None:
    assert load(STUDY).options.eps == pytest.approx(0.0625, rel=1e-12)
    assert load(STUDY, ["algorithm.id=2"]).options.eps == pytest.approx(0.2908, rel=1e-3)


def test_a_held_control_widens_the_layer_by_its_interval_in_seconds_not_its_steps() -> None:
    coarse = load(FILTER, ["agents.3.period=4"])
    fine = load(FILTER, ["run.dt=5e-4", "agents.3.period=8"])  # the same 4 ms controller
    assert coarse.options.eps == pytest.approx(fine.options.eps, rel=1e-12)
    assert coarse.options.eps > load(FILTER).options.eps and "widened" in coarse.eps_rule


def test_period_s_is_a_whole_number_of_steps_of_dt() -> None:
    assert load(FILTER, ["agents.3.period_s=0.002"]).agent(3).period == 2
    assert load(FILTER, ["run.dt=5e-4", "agents.3.period_s=0.002"]).agent(3).period == 4
    assert load(FILTER, ["agents.3.offset_s=0.003"]).agent(3).offset == 3
    with pytest.raises(ScenarioError, match=r"^agents\.3\.period_s: 0\.0015 s is not a whole number of steps"):
        load(FILTER, ["agents.3.period_s=0.0015"])
    with pytest.raises(ScenarioError, match=r"^agents\.3\.period_s: agents\.3\.period is given too"):
        load(FILTER, ["agents.3.period_s=0.002", "agents.3.period=2"])


def test_the_summary_keeps_dt_the_control_period_and_eps_apart() -> None:
    scn = load(FILTER, ["run.T=1", "run.tail_from=0.5", "agents.3.period=2"])
    tm = summary(scn, simulate(scn))["time_model"]
    assert tm["dt"] == 1e-3 and tm["control_period_s"] == [1e-3, 2e-3] and tm["model"] == "digital"
    assert tm["eps"] == scn.options.eps and tm["eps_rule"].startswith("auto: ")
    assert tm["dt_k_over_eps"] == pytest.approx(1e-3 * scn.stiffest_gain / scn.options.eps)


def test_an_unresolved_layer_warns_before_the_run_with_the_step_that_would_resolve_it() -> None:
    scn = load(PAPER, ["algorithm.mode=robust"])
    (w,) = [w for w in scn.accuracy if w.startswith("run.dt:")]
    want = ACCURACY_RATIO * scn.options.eps / scn.stiffest_gain
    assert "dt k / eps = 1.6 > 0.25" in w and f"run.dt <= {want:.3g} would" in w
    assert not [w for w in load(PAPER, ["algorithm.mode=robust", "run.dt=1e-4"]).accuracy if w.startswith("run.dt:")]
    assert not scn.warnings or all(w not in scn.warnings for w in scn.accuracy)  # kept apart from the scenario's


def test_the_accuracy_warning_fires_on_the_paper_example_at_dt_1e3() -> None:
    scn = load(PAPER, ["run.T=3", "run.tail_from=1"])
    assert any(w.startswith("algorithm.sign: sgn has no boundary layer") for w in scn.accuracy)  # before the run
    summ = summary(scn, simulate(scn))
    late = [w for w in summ["accuracy"] if w.startswith("agents.5: the adaptation raised m_hat")]
    assert len(late) == 1 and "run.dt <= " in late[0]
    ent = summ["adaptation"]["5"]
    assert ent["theta_true"] == [1.0, 0.5]
    assert ent["theta_hat_max_abs"][0] > 1000  # about 2,000 times the true mass within 3 s
    assert ent["dt_rate_max"] > 1.0
    assert set(summ["adaptation"]) == {"5", "6"}


def test_a_resolved_adaptation_does_not_warn() -> None:
    scn = load(FILTER, ["run.T=2", "run.tail_from=1"])
    summ = summary(scn, simulate(scn))
    assert not [w for w in summ["accuracy"] if "adaptation" in w]
    assert summ["adaptation"]["5"]["dt_rate_max"] < ACCURACY_RATIO
