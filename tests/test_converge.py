"""``hetdat sim --converge``: reruns at dt / 2 and dt / 4 with every duration kept in seconds."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from sim.cli import main
from sim.results.convergence import judge, rescale
from sim.scenario.model import load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
STUDY, FILTER = EXAMPLES / "study-sensing-vs-comm.toml", EXAMPLES / "paper-filter.toml"
# The study's former step (its sensor then sampled every step), whose findings moved when it was refined.
OLD = ("run.dt=1e-3", "network.sensing.every=1")


def test_rescale_keeps_durations_in_seconds() -> None:
    scn = load(STUDY, [*OLD, "network.sensing.every=2", "agents.3.period=2", "agents.3.offset=1"])
    fine = rescale(scn, 2)
    assert fine.run.dt == 5e-4 and fine.run.T == scn.run.T and fine.run.sample_dt == scn.run.sample_dt
    assert fine.network.sensing.every == 4  # a 2-step hold at 1e-3 is a 4-step hold at 5e-4
    assert (fine.agent(3).period, fine.agent(3).offset) == (4, 2)
    assert fine.agent(1).period == 1  # every step stays every step: no hold stays no hold
    assert all(lk.model.every == 4 for lk in fine.links())
    assert [lk.src_period for lk in fine.agent(4).incoming] == [4, 1]  # from 3 (held), from 5
    assert fine.options == scn.options  # the width is the algorithm's
    assert rescale(scn, 1) is scn
    with pytest.raises(ValueError, match="factor"):
        rescale(scn, 0)


def test_rescale_equals_the_scenario_loaded_at_the_finer_step() -> None:
    sets = [*OLD, "algorithm.id=2", "network.comm.delay.value=0.002", "agents.2.period=3"]
    fine = rescale(load(STUDY, sets), 4)
    direct = load(STUDY, [*sets, "run.dt=2.5e-4", "agents.2.period=12", "algorithm.eps=" + repr(fine.options.eps)])
    assert fine.options.eps == direct.options.eps and fine.run.dt == direct.run.dt
    assert fine.agents == tuple(dataclasses.replace(a, options=fine.options) for a in direct.agents)


def test_judge_uses_the_tolerance_a_floor_and_divergence() -> None:
    m = {"tracking_error_max_tail": 1.0, "tracking_error_rms_tail": 0.5, "mean_error_max_tail": 1e-5,
         "consensus_error_max_tail": 0.1, "diverged": False}  # fmt: skip
    near = dict(m, tracking_error_max_tail=1.04, mean_error_max_tail=3e-5)
    ok = judge([1e-3, 5e-4, 2.5e-4], [m, near, m], scale=30.0)
    assert ok["converged"] and ok["worst_relative_change"] == pytest.approx(0.04 / 1.0)
    far = dict(m, tracking_error_max_tail=1.2)
    assert not judge([1e-3, 5e-4, 2.5e-4], [far, m, m], scale=30.0)["converged"]
    gone = dict(m, diverged=True, tracking_error_max_tail=None)
    bad = judge([1e-3, 5e-4, 2.5e-4], [gone, m, m], scale=30.0)
    assert not bad["converged"] and bad["worst_relative_change"] is None and bad["diverged"] == [True, False, False]


def _converge(tmp_path: Path, *sets: str) -> dict:
    argv = ["sim", str(STUDY), "--converge", "--json", "--no-figure", "--out", str(tmp_path)]
    for s in (*OLD, *sets):
        argv += ["--set", s]
    return argv


def test_converge_flags_algorithm_1_with_a_2_step_hold(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The study's Algorithm 1 with a 2 ms sensing hold at the former auto width, pinned: 0.251, 0.321, 0.552.
    # not converged: the run exits 1 (a script must not take it as a result), its outputs still written
    assert main(_converge(tmp_path, "network.sensing.every=2", "algorithm.eps=0.0625")) == 1
    conv = json.loads(capsys.readouterr().out)["convergence"]
    assert conv["dt"] == [1e-3, 5e-4, 2.5e-4] and conv["converged"] is False
    err = conv["metrics"]["tracking_error_max_tail"]
    assert err[0] == pytest.approx(0.251, abs=0.01) and err[2] > 2 * err[0]
    assert conv["worst_relative_change"] > 0.05 == conv["tolerance"]
    assert json.loads((tmp_path / "summary.json").read_text())["convergence"] == conv


def test_converge_passes_algorithm_2_with_a_2_ms_delay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(_converge(tmp_path, "algorithm.id=2", "network.comm.delay.value=0.002")) == 0
    conv = json.loads(capsys.readouterr().out)["convergence"]
    assert conv["converged"] is True and conv["worst_relative_change"] < 0.01
    assert conv["metrics"]["tracking_error_max_tail"][0] == pytest.approx(0.653, abs=0.005)


def test_the_run_table_setting_converges_too(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sim", str(FILTER), "--json", "--no-figure", "--out", str(tmp_path)]
    assert main([*argv, "--set", "run.T=2", "--set", "run.tail_from=1", "--set", "run.converge=true"]) == 0
    assert "convergence" in json.loads(capsys.readouterr().out)
    assert main([*argv, "--set", "run.T=2", "--set", "run.tail_from=1"]) == 0
    # without it the suite's HETDAT_STEP_CHECK=0 skips the default check, and the summary says so
    assert json.loads(capsys.readouterr().out)["convergence"]["checked"] is False


def test_a_delay_that_is_whole_steps_only_at_the_finer_step_is_noted() -> None:
    from sim.results.convergence import step_notes

    notes = step_notes(load(STUDY, [*OLD, "algorithm.id=2", "network.comm.delay.value=0.0015"]))
    assert notes and "differ in delay" in notes[0]
    assert not step_notes(load(STUDY, [*OLD, "algorithm.id=2", "network.comm.delay.value=0.002"]))


def test_sweep_converge_fills_the_converged_column_as_sim_converge_does(tmp_path: Path, capsys) -> None:
    short = ["run.T=10", "run.tail_from=5", *OLD]
    argv = ["sweep", str(STUDY), "--out", str(tmp_path / "sw"), "--jobs", "1", "--repeat", "1", "--converge"]
    for s in short:
        argv += ["--set", s]
    keys = ["algorithm.id=1,2", "network.sensing.every_s=0.002", "network.comm.delay.value=0.002",
            "network.sensing.noise.std=0", "network.comm.loss.p=0", "algorithm.adaptation=gradient",
            "network.comm.every_s=0"]  # fmt: skip
    grid = [x for k in keys for x in ("--grid", k)]
    assert main(argv + grid) == 0
    rows = json.loads((tmp_path / "sw" / "results.json").read_text())
    rows = [dict(zip(rows["columns"], r, strict=True)) for r in rows["data"]]
    by_alg = {r["algorithm"]: r for r in rows}
    for alg, r in by_alg.items():
        sets = [*short, f"algorithm.id={alg}", "network.sensing.every_s=0.002", "network.comm.delay.value=0.002"]
        capsys.readouterr()
        assert main(_converge(tmp_path / f"sim{alg}", *sets)) == (0 if r["converged"] else 1)  # unconverged: 1
        conv = json.loads(capsys.readouterr().out)["convergence"]
        assert r["converged"] is conv["converged"]
        assert r["converge_worst_change"] == pytest.approx(conv["worst_relative_change"], rel=1e-9)


def test_report_marks_findings_by_the_converged_column() -> None:
    from sim.study.report.marks import mark_convergence

    f = ["Algorithm 2 wins up to 2 ms."]
    assert "not checked" in mark_convergence([{"converged": None}], f)[0]
    assert "[converged in dt" in mark_convergence([{"converged": True}, {"converged": True}], f)[0]
    (bad,) = mark_convergence([{"converged": True}, {"converged": False}, {"converged": None}], f)
    assert bad.startswith(f[0]) and "NOT converged in dt: 1 of 2 checked runs" in bad and "1 runs not checked" in bad
    # a check of some of a finding's runs does not mark it converged: the others were not rerun
    (sample,) = mark_convergence([{"converged": True}, {"converged": True}, {"converged": None}], f)
    assert "[not checked in dt: 1 of the 3 runs this is drawn from were not rerun at dt/2" in sample
    assert "converged in dt" not in sample


def test_a_converge_check_of_part_of_a_grid_merges_into_its_sweep(tmp_path: Path) -> None:
    from sim.study.dataset import merge_sweeps, read_sweep
    from sim.study.report.write import write_report

    base = ["sweep", str(STUDY), "--jobs", "1", "--repeat", "1", "--set", "run.T=2", "--set", "run.tail_from=1"]
    keys = ["algorithm.id=1,2", "algorithm.adaptation=gradient", "network.sensing.noise.std=0",
            "network.comm.loss.p=0", "network.sensing.every_s=0.000125,0.002", "network.comm.every_s=0"]  # fmt: skip
    grid = [x for k in keys for x in ("--grid", k)]
    main_sweep = [*base, "--out", str(tmp_path / "main"), "--no-check", *grid]  # unchecked: the other folder checks
    assert main([*main_sweep, "--grid", "network.comm.delay.value=0,0.002"]) == 0
    check = [*base, "--out", str(tmp_path / "check"), "--converge", *grid, "--grid", "network.comm.delay.value=0.002"]
    assert main(check) == 0
    mg = merge_sweeps([read_sweep(tmp_path / "main"), read_sweep(tmp_path / "check")])
    assert mg.merged == [str(tmp_path / "main"), str(tmp_path / "check")] and not mg.left_out
    rows = mg.data.rows
    assert len(rows) == 8 and mg.duplicates == 4  # the checked runs are the main sweep's, counted once
    checked = [r for r in rows if r["converged"] is not None]
    assert len(checked) == 4 and all(r["network.comm.delay.value"] == 0.002 for r in checked)
    assert {r["_folder"] for r in checked} == {str(tmp_path / "check")}
    # the checked copy is the same run at dt as the main folder's row it replaced
    main_rows = {(r["algorithm"], r["network.sensing.every_s"], r["network.comm.delay.value"], r["seed"]): r
                 for r in read_sweep(tmp_path / "main").rows}  # fmt: skip
    for r in checked:
        twin = main_rows[r["algorithm"], r["network.sensing.every_s"], r["network.comm.delay.value"], r["seed"]]
        assert all(r[m] == twin[m] for m in ("tracking_error_max_tail", "mean_error_max_tail", "steps_done"))
    text = write_report([tmp_path / "main", tmp_path / "check"], tmp_path / "report").read_text()
    # 4 checked rows: two Algorithm 1 runs (one per sensing interval) and one Algorithm 2 run standing for two
    assert "## Convergence in dt" in text and "3 distinct runs (standing for 4 of the data set's 8 rows)" in text
    # along the sensing hold at delay 0: both Algorithm 1 runs (checked in the delay-2-ms rows) and
    # Algorithm 2's delay-0 run (not checked)
    along_hold = next(ln for ln in text.splitlines() if ln.startswith("- Along sensing hold"))
    assert "[not checked in dt: 1 of the 3 runs this is drawn from were not rerun at dt/2" in along_hold
    assert "continuous-time" in text


def test_ctrl_c_during_the_reruns_keeps_what_ran(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.engine.command as command

    def interrupted(*_: object, **__: object) -> dict[str, object]:
        raise KeyboardInterrupt

    monkeypatch.setattr(command, "convergence", interrupted)
    scn = load(FILTER, ["run.T=0.05", "run.tail_from=0"])
    with pytest.raises(KeyboardInterrupt):
        command.run_in_process(scn, tmp_path, figure=False, converge=True)
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["complete"] is True and summ["convergence"] == {"converged": None, "interrupted": True}
    assert (tmp_path / "trajectory.npz").exists()


def test_the_report_names_each_time_model() -> None:
    from sim.study.report.sweeps import time_model_text

    assert time_model_text([{"time_model": "continuous-time", "control_period_s": 1.25e-4}]) == "continuous-time"
    digital = time_model_text([{"time_model": "digital", "control_period_s": 1e-3}])
    assert digital == "digital: longest control period 1 ms (1,000 Hz), zero-order hold"
    assert time_model_text([{"time_model": None}]) == "-"
    # rows at several steps, or several rates, are named once each
    cont = [{"time_model": "continuous-time", "control_period_s": dt} for dt in (1e-3, 5e-4)]
    assert time_model_text(cont) == "continuous-time"
    mixed = [*cont, *({"time_model": "digital", "control_period_s": p} for p in (1e-3, 2e-3, 1e-3))]
    want = "continuous-time; digital: longest control period 1 to 2 ms (500 to 1,000 Hz), zero-order hold"
    assert time_model_text(mixed) == want


def test_a_control_period_given_in_seconds_is_a_digital_controller_at_every_step() -> None:
    from sim.results.summary import time_model

    scn = load(EXAMPLES / "paper.toml", ["run.control_period_s=0.001"])
    assert {a.period for a in scn.agents} == {1} and time_model(scn)["model"] == "digital"
    assert time_model(rescale(scn, 4))["model"] == "digital"
    assert time_model(load(EXAMPLES / "paper.toml"))["model"] == "continuous-time"


def test_a_finding_is_marked_by_the_runs_it_is_drawn_from() -> None:
    from types import SimpleNamespace

    from sim.study.report.runs import rows_at

    d, e = "network.comm.delay.value", "network.sensing.every_s"
    rows = [
        {"algorithm": 1, e: 0, d: 0.02, "converged": True},  # Algorithm 1 does not read the comm delay
        {"algorithm": 2, e: 0.005, d: 0.002, "converged": True},  # nor Algorithm 2 the sensing hold
        {"algorithm": 2, e: 0, d: 0.0, "converged": False},
        {"algorithm": 1, e: 0.002, d: 0.002, "converged": False},
    ]
    grid = {"algorithm.id": [1, 2], e: [0, 0.002, 0.005], d: [0.0, 0.002, 0.02]}
    sw = SimpleNamespace(rows=rows, grid=grid)
    assert rows_at(sw, {e: 0, d: 0.002}) == rows[:2]
    same_run = {**rows[0], d: 0.0}  # the Algorithm 1 run of rows[0], in the row of another comm value
    sw.rows = [*rows, same_run]
    assert rows_at(sw, {e: 0}) == rows[:3]  # the Algorithm 1 run counted once


def test_sweep_refuses_before_any_run_what_its_finest_rerun_cannot_do(tmp_path: Path, capsys) -> None:
    from sim.scenario.fields import ScenarioError
    from sim.study.plan import make_plan
    from sim.study.sweep import check_budget

    # 1e12 steps pass the time bound (30 days at 1 us a step); the rerun at dt / 4 does not
    sets = ["run.T=1e6", "run.dt=1e-6", "run.sample_dt=1e5", "run.tail_from=0"]
    paper, grid = EXAMPLES / "paper.toml", {"algorithm.id": [1]}
    check_budget(make_plan(paper, sets, grid, 1, False), None)
    with pytest.raises(ScenarioError, match=r"^--converge: the rerun at dt / 4 = 2\.5e-07 s: run\.dt: T / dt = 4e12"):
        check_budget(make_plan(paper, [*sets, "run.converge=true"], grid, 1, False), 4)
    argv = ["sweep", str(paper), "--grid", "algorithm.id=1", "--out", str(tmp_path / "sw"), "--converge"]
    assert main([*argv, *(x for s in sets for x in ("--set", s))]) == 2
    assert "--converge: the rerun at dt / 4" in capsys.readouterr().err
    assert not (tmp_path / "sw").exists()  # refused before the folder is made


def test_an_interval_in_steps_and_in_seconds_have_their_defaults_from_each_other() -> None:
    from sim.study.grid import MISSING, value_or_default

    assert value_or_default({}, "network.sensing.every_s") == 0  # neither given: every step
    assert value_or_default({}, "network.sensing.every") == 1
    sensing = {"network": {"sensing": {"every_s": 0.002}}}
    assert value_or_default(sensing, "network.sensing.every") is MISSING  # not known in steps without dt
    assert value_or_default({"network": {"sensing": {"every_s": 0}}}, "network.sensing.every") == 1
    assert value_or_default({"network": {"sensing": {"every": 1}}}, "network.sensing.every_s") == 0
    assert value_or_default({"network": {"sensing": {"every": 2}}}, "network.sensing.every_s") is MISSING


def test_sweep_run_dedupe_tells_a_one_step_hold_in_seconds_from_no_hold_under_converge() -> None:
    from sim.study.plan import make_plan, make_tasks

    sets = ["run.T=1", "run.tail_from=0.5", "run.dt=1e-3"]
    one = {"network.sensing.noise.std": [0.0], "network.comm.delay.value": [0.0], "network.comm.loss.p": [0.0],
           "algorithm.adaptation": ["gradient"], "algorithm.id": [1]}  # fmt: skip
    grid = {**one, "network.sensing.every_s": [0, 0.001]}
    # the same run at dt (a one-step hold is no hold) ...
    plain = make_plan(STUDY, sets, dict(grid), 1, False)
    assert sum(len(t.variants) for t in make_tasks(plain.cells, plain.scenarios, batch_size=4)) == 1
    # ... but not at dt / 2 and dt / 4, so --converge checks both
    checked = make_plan(STUDY, [*sets, "run.converge=true"], dict(grid), 1, False)
    assert sum(len(t.variants) for t in make_tasks(checked.cells, checked.scenarios, batch_size=4)) == 2


def test_step_trend_extrapolates_only_first_order() -> None:
    from sim.results.convergence import step_trend

    # Algorithm 1's figures at 2.5e-4, 1.25e-4, 6.25e-5 (the issue's): ratio (0.016 / 0.007) is 2.3, first order.
    t = step_trend([2.5e-4, 1.25e-4, 6.25e-5], [0.365, 0.349, 0.342])
    assert t["direction"] == "falls" and t["first_order"]
    assert t["estimate"] == pytest.approx(0.335, abs=1e-3)
    flat_ish = step_trend([1e-3, 5e-4, 2.5e-4], [0.5, 0.3, 0.29])  # ratio 20: not first order, no estimate
    assert not flat_ish["first_order"] and flat_ish["estimate"] is None and flat_ish["ratio"] == pytest.approx(20)
    assert step_trend([1e-3, 5e-4, 2.5e-4], [0.1, 0.2, 0.15])["direction"] == "mixed"
    missing = step_trend([1e-3, 5e-4], [None, 0.2])
    assert missing["direction"] is None and missing["changes"] == [None] and missing["estimate"] is None
