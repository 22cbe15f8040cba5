"""The integration step, the control period and the boundary-layer width kept apart; accuracy warnings."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.model.controllers import ACCURACY_RATIO, LAYER_TIME_S
from sim.engine.batch import simulate
from sim.results.convergence import rescale
from sim.results.summary import summary, time_model
from sim.scenario.fields import ScenarioError
from sim.scenario.model import from_dict, load
from sim.scenario.overrides import read_raw

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PAPER, FILTER, STUDY = EXAMPLES / "paper.toml", EXAMPLES / "paper-filter.toml", EXAMPLES / "study-sensing-vs-comm.toml"


@pytest.mark.parametrize("path", [PAPER, FILTER, STUDY])
def test_eps_does_not_change_when_only_dt_changes(path: Path) -> None:
    # the sensing interval given in steps, so that every dt is allowed (the study gives it in seconds)
    sets = ["algorithm.mode=robust", "network.sensing.every=1"]
    widths = {load(path, [*sets, f"run.dt={dt}"]).options.eps for dt in (1e-3, 5e-4, 2.5e-4, 1e-4)}
    assert len(widths) == 1
    scn = load(path, ["algorithm.mode=robust"])
    # the rule: the layer's time constant eps / k is fixed
    assert scn.options.eps == pytest.approx(scn.stiffest_gain * LAYER_TIME_S, rel=1e-12)
    assert "tau_layer" in scn.eps_rule


def test_auto_width_keeps_the_former_studys_values_at_its_finer_step() -> None:
    assert load(STUDY).run.dt == 1.25e-4  # the former study ran at 1e-3 with these widths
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
    raw = read_raw(FILTER)
    next(a for a in raw["agents"] if a["id"] == 3).update(period_s=0.002, period=2)
    with pytest.raises(ScenarioError, match=r"^agents\.3\.period_s: agents\.3\.period is given too"):
        from_dict(raw)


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
    assert scn.accuracy and not set(scn.warnings) & set(scn.accuracy)  # kept apart from the scenario's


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


# --------------------------------------------------------------------------- durations given in seconds
def test_a_run_wide_control_period_sets_every_agent_that_gives_none() -> None:
    scn = load(FILTER, ["run.dt=2.5e-4", "run.control_period_s=0.001", "agents.3.period=2"])
    assert {a.id: a.period for a in scn.agents} == {1: 4, 2: 4, 3: 2, 4: 4, 5: 4, 6: 4}
    assert scn.period_in_s == frozenset({1, 2, 4, 5, 6})
    tm = time_model(scn)
    assert tm["model"] == "digital" and tm["control_period_s"] == [5e-4, 1e-3]
    with pytest.raises(ScenarioError, match=r"^run\.control_period_s: 0\.0003 s is not a whole number of steps"):
        load(FILTER, ["run.dt=2.5e-4", "run.control_period_s=0.0003"])


def test_a_sampling_interval_in_seconds_is_a_whole_number_of_steps() -> None:
    scn = load(PAPER, ["run.dt=2.5e-4", "network.sensing.every_s=0.002"])
    assert scn.network.sensing.every == 8 and all(lk.model.every == 8 for lk in scn.links())
    assert load(PAPER, ["run.dt=5e-4", "network.sensing.every_s=0.002"]).network.sensing.every == 4
    with pytest.raises(ScenarioError, match=r"^network\.sensing\.every_s: 0\.0013 s is not a whole number"):
        load(PAPER, ["network.sensing.every_s=0.0013"])
    # --set replaces: the interval set last, in steps or in seconds, is the one in force
    assert load(PAPER, ["network.sensing.every_s=0.002", "network.sensing.every=3"]).network.sensing.every == 3
    assert load(PAPER, ["network.sensing.every=3", "network.sensing.every_s=0.002"]).network.sensing.every == 2
    assert load(FILTER, ["agents.3.period=3", "agents.3.period_s=0.002"]).agent(3).period == 2
    link = 'network.links=[{from=1,to=2,channel="sensing",every=3}]'
    assert load(PAPER, [link, "network.links.0.every_s=0.002"]).network.model("sensing", 1, 2).every == 2
    # only those intervals: an offset_s in a reference table is still an unknown key, not dropped
    from sim.scenario.overrides import apply_override

    raw = {"agents": [{"id": 1, "reference": {"offset_s": 1.0}}]}
    apply_override(raw, "agents.1.reference.offset=0.5")
    assert raw["agents"][0]["reference"] == {"offset_s": 1.0, "offset": 0.5}
    raw = read_raw(PAPER)
    raw.setdefault("network", {})["sensing"] = {"every": 2, "every_s": 0.002}
    with pytest.raises(ScenarioError, match=r"^network\.sensing\.every_s: network\.sensing\.every is given too"):
        from_dict(raw)
    raw = read_raw(PAPER)
    raw.setdefault("network", {})["comm"] = {"every": 2, "every_s": 0.002}
    with pytest.raises(ScenarioError, match=r"^network\.comm\.every_s: network\.comm\.every is given too"):
        from_dict(raw)
    # the comm channel's interval is replaced by --set as the sensing channel's is
    assert load(PAPER, ["network.comm.every=3", "network.comm.every_s=0.002"]).network.comm.every == 2


def test_a_one_step_duration_given_in_seconds_keeps_its_length_when_the_step_is_refined() -> None:
    # 1 ms at dt = 1 ms is one step either way; given in steps it means "every step" (no hold),
    # given in seconds it is a 1 ms hold, a 4-step hold at dt / 4.
    in_steps = load(PAPER, ["network.sensing.every=1", "agents.1.period=1"])
    in_s = load(PAPER, ["network.sensing.every_s=0.001", "run.control_period_s=0.001"])
    assert in_steps.network.sensing.every == in_s.network.sensing.every == 1
    assert [a.period for a in in_steps.agents] == [a.period for a in in_s.agents]
    fine_steps, fine_s = rescale(in_steps, 4), rescale(in_s, 4)
    assert fine_steps.network.sensing.every == 1 and {a.period for a in fine_steps.agents} == {1}
    assert fine_s.network.sensing.every == 4 and {a.period for a in fine_s.agents} == {4}
    assert {lk.model.every for lk in fine_s.links()} == {4} and {lk.src_period for lk in fine_s.links()} == {4}
    # every_s = 0: a measurement at every step, no hold, at any dt (the continuous-time sensor)
    cont = load(PAPER, ["network.sensing.every_s=0"])
    assert cont.network.sensing.every == 1 and rescale(cont, 4).network.sensing.every == 1
    # an override given in steps keeps its own rule on its link
    over = load(PAPER, ["network.sensing.every_s=0.001", 'network.links=[{from=1,to=2,channel="sensing",every=1}]'])
    fine = rescale(over, 2)
    assert fine.network.model("sensing", 1, 2).every == 1 and fine.network.model("sensing", 2, 1).every == 2
