"""A divergence names its cause: the agent, the quantity, the time and the ratio beyond its bound.

On the arm team (tests/data/arm-team.toml), whose two-link arm (agent 4) loses its velocity
loop at dt = 1e-3 and 5e-4: before the run (``hetdat check``, ``accuracy``), after it (the
summary's ``divergence`` block, said first), in the exit code, and in the largest
``|theta_hat|``, which is the engine's over every step, not over the samples.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.engine.batch import simulate, simulate_batch
from sim.results.summary import divergence_line, summary
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parents[1]
ARM = str(ROOT / "tests" / "data" / "arm-team.toml")
SHORT = ["run.T=0.5", "run.tail_from=0.25", "run.sample_dt=0.05"]  # samples sparser than the steps
# The arm made ten times lighter: its velocity loop's rate ten times higher (3.5 at dt = 2.5e-4).
LIGHT_ARM = ["agents.4.plant.m1=0.1", "agents.4.plant.m2=0.08", "agents.4.plant.I1=0.002", "agents.4.plant.I2=0.001"]


def test_the_diverged_arm_team_names_the_arm_first_and_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", ARM, "--out", str(tmp_path), "--no-figure"]) == 1
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("DIVERGED at t = 0.009 s: agent 4's v[0]"), first
    assert "velocity loop's dt (alpha + M_hat) / M = 1.42 > 0.25" in first
    summ = json.loads((tmp_path / "summary.json").read_text())
    div = summ["divergence"]
    assert (div["agent"], div["quantity"], div["component"]) == (4, "v", 0)
    # The value beyond the bound came before the sample that stopped the run (samples every 0.1 s).
    assert div["t"] == pytest.approx(0.009) and div["found_at"] == pytest.approx(0.1) == summ["diverged_at"]
    names = [r["name"] for r in div["ratios"]]
    assert names == ["dt (alpha + M_hat) / M", "dt k / eps"]
    assert div["ratios"][0]["ratio"] > div["ratios"][0]["bound"] == 0.25
    assert div["ratios"][0]["resolving_step"] == pytest.approx(1.77e-4, rel=1e-2)


def test_at_half_the_step_the_arm_still_diverges_and_is_named(tmp_path: Path) -> None:
    assert main(["sim", ARM, "--out", str(tmp_path), "--no-figure", "--set", "run.dt=5e-4"]) == 1
    div = json.loads((tmp_path / "summary.json").read_text())["divergence"]
    assert (div["agent"], div["quantity"]) == (4, "v") and 0 < div["t"] < div["found_at"]


def test_a_run_that_does_not_diverge_has_no_divergence_block() -> None:
    scn = load(ARM, ["run.dt=2.5e-4", *SHORT])
    summ = summary(scn, simulate(scn))
    assert summ["divergence"] is None and divergence_line(summ) is None


@pytest.mark.parametrize(("dt", "ratio"), [("1e-3", "1.42"), ("5e-4", "0.708"), ("2.5e-4", "0.354")])
def test_check_names_the_arm_before_the_run(dt: str, ratio: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", ARM, "--set", f"run.dt={dt}"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "agents.4:" in ln)
    assert f"dt (alpha + M_hat) / M = {ratio} > 0.25" in line and "run.dt <= 0.000177 would" in line
    # At 2.5e-4 the run does not diverge, yet 0.354 is beyond the accuracy bound: the warning stays
    # (it is a bound on resolving the loop, not on stability, which the run keeps at 0.354).
    assert load(ARM, [f"run.dt={dt}"]).accuracy == tuple(
        ln.strip()[2:] for ln in out.splitlines() if ln.strip().startswith("- ") and "resolve" in ln
    )


def test_the_point_mass_is_not_named_where_its_loop_is_resolved() -> None:
    assert not any(w.startswith("agents.6") for w in load(ARM).accuracy)


@pytest.mark.parametrize(("period", "ratio"), [("1e-3", "1.42"), ("5e-4", "0.708")])
def test_a_digital_controller_too_slow_for_the_arm_warns_and_the_run_names_it(period: str, ratio: str) -> None:
    scn = load(ARM, ["run.dt=1e-4", f"run.control_period_s={period}", *SHORT])
    (warning,) = [w for w in scn.accuracy if w.startswith("agents.4")]
    assert f"its control period {float(period):g} s" in warning
    assert f"period (alpha + M_hat) / M = {ratio} > 0.25" in warning and "control period <= 0.000177 s" in warning
    summ = summary(scn, simulate(scn))
    assert summ["accuracy"][: len(scn.accuracy)] == list(scn.accuracy)
    div = summ["divergence"]
    assert div["agent"] == 4 and div["ratios"][0]["name"] == "period (alpha + M_hat) / M"


def test_a_digital_controller_past_eulers_limit_says_so() -> None:
    scn = load(ARM, ["run.dt=1e-4", "run.control_period_s=2e-3", *SHORT])
    (warning,) = [w for w in scn.accuracy if w.startswith("agents.4")]
    assert "= 2.83 > 0.25, at or beyond Euler's stability limit 2" in warning


@pytest.mark.parametrize("dt", [1e-3, 2.5e-4])
def test_the_largest_theta_hat_is_over_every_step(dt: float) -> None:
    """Equal to a run sampling every step (NaN samples skipped), and above 0 even when the run diverged at once."""
    over = [f"run.dt={dt}", *SHORT]
    res = simulate(load(ARM, over))
    trace = simulate(load(ARM, [*over, f"run.sample_dt={dt}"]))
    assert res.diverged == trace.diverged == (dt == 1e-3)
    th = np.abs(trace.theta_hat)
    from_trace = np.where(np.isfinite(th), th, -np.inf).max(axis=0)
    is_el = np.isfinite(res.theta_hat_max)
    assert is_el.sum() == 5 + 2 and np.array_equal(res.theta_hat_max[is_el], from_trace[is_el])
    summ = summary(load(ARM, over), res)
    for aid, n in (("4", 5), ("6", 2)):
        ent = summ["adaptation"][aid]
        assert ent["theta_hat_max_over"] == "steps" and len(ent["theta_hat_max_abs"]) == n
        assert all(h > 0 for h in ent["theta_hat_max_abs"])


def test_each_variant_of_a_batch_names_its_own_divergence() -> None:
    ok, light = load(ARM, ["run.dt=2.5e-4", *SHORT]), load(ARM, ["run.dt=2.5e-4", *SHORT, *LIGHT_ARM])
    res = simulate_batch([ok, light, ok])
    lines = [divergence_line(summary(s, res.variant(b))) for b, s in enumerate([ok, light, ok])]
    assert lines[0] is None and lines[2] is None
    assert lines[1] is not None and lines[1].startswith("DIVERGED at t = 0.002 s: agent 4's v[0]")
    assert "= 3.54 > 0.25 (run.dt <= 1.77e-05 s would resolve it)" in lines[1]
    alone = simulate(ok)  # the variants beside a diverged one keep their own bits
    assert np.array_equal(alone.x, res.variant(2).x) and np.array_equal(
        alone.theta_hat_max, res.variant(0).theta_hat_max, equal_nan=True
    )


def test_a_networked_run_whose_agents_diverged_counts_and_names_them(tmp_path: Path) -> None:
    from test_node_fake import run_nodes

    from sim.net.assemble import assemble, degradation

    scn = load(ARM, [*SHORT, "run.timeout_s=5"])
    outcomes = run_nodes(scn, tmp_path)
    assert "diverged" in {o.status for o in outcomes.values()}
    res, extra = assemble(scn, tmp_path, 0.0)
    ref = simulate(scn)
    assert res.diverged and res.diverged_at == ref.diverged_at
    # The arm alone diverged: it stopped when its state went non-finite (its messages would be
    # dropped), the others when it said so; its file holds the sample time and, from its
    # per-step check, the first value beyond the bound.
    assert extra["faults"]["diverged"] == [{"agent": 4, "t": pytest.approx(0.05)}]
    degraded, notes = degradation(scn, res.complete, extra["faults"])
    assert degraded and any("1 of 8 agents diverged, the first at t = 0.05 s (agent 4)" in n for n in notes)
    summ = summary(scn, res, extra)
    div = summ["divergence"]
    assert (div["agent"], div["quantity"], div["component"], div["first_agents"]) == (4, "v", 0, [4])
    assert div["t"] == pytest.approx(0.009) and div["found_at"] == pytest.approx(0.05)
    assert div["ratios"][0]["name"] == "dt (alpha + M_hat) / M"
    line = divergence_line(summ)
    assert line is not None and line.startswith("DIVERGED at t = 0.009 s: agent 4's v[0] went beyond 1e+08 first")


@pytest.mark.parametrize(("dt", "T"), [("2.5e-4", "0.2"), ("1e-3", "0.5")])
def test_a_lockstep_networked_run_keeps_what_the_engine_keeps(dt: str, T: str) -> None:
    """The summary's ``adaptation`` and ``divergence`` of a lockstep networked run equal ``hetdat sim``'s exactly."""
    from tests.equivalence import check_equivalent

    scn = load(ARM, [f"run.dt={dt}", f"run.T={T}", "run.tail_from=0.1", "run.sample_dt=0.05", "run.timeout_s=20"])
    eq = check_equivalent(scn)
    assert eq.max_diff == 0.0 and eq.reference.diverged == (dt == "1e-3") == eq.result.diverged
    net, ref = summary(scn, eq.result, eq.extra), summary(scn, eq.reference)
    assert net["adaptation"] == ref["adaptation"]
    assert all(e["theta_hat_max_over"] == "steps" for e in net["adaptation"].values())
    assert eq.extra["faults"]["agent_file_fields"] == []
    if dt == "1e-3":
        keys = ("agent", "quantity", "component", "t", "found_at", "first_agents", "ratios", "cause")
        assert {k: net["divergence"][k] for k in keys} == {k: ref["divergence"][k] for k in keys}
        assert (ref["divergence"]["agent"], ref["divergence"]["quantity"]) == (4, "v")
        # The point mass stepped on past the arm's first bad state (its own max is larger than the
        # engine's): the max is read from its log at the state before, where the engine froze it.
        assert (eq.files[6]["theta_hat_max"] > eq.reference.theta_hat_max[5, :2]).all()
    else:
        assert net["divergence"] is None is ref["divergence"]
        # Over every step, not over the samples: the samples' max is smaller.
        th = eq.result.theta_hat[:, 3, :5]  # the arm's
        assert (np.abs(th).max(axis=0) < eq.result.theta_hat_max[3, :5]).all()
