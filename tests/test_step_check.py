"""``hetdat sim`` checks its own step by default, and ``run.dt = "auto"`` chooses one that agrees with its half.

The suite skips the default check (``HETDAT_STEP_CHECK=0`` in tests/conftest.py): these tests unset it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.results.convergence import TAIL_METRICS, judge, trends

ARM = Path(__file__).resolve().parent / "data" / "arm-team.toml"
# The arm team at dt = 2.5e-4 over a short run: its tail tracking error moves 6 % from dt to dt / 2
# (0.132 to 0.141) where over T = 20 s it moves 0.3 %.
SHORT = ("run.T=4", "run.tail_from=2")


@pytest.fixture(autouse=True)
def checked_by_default(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """These tests see ``hetdat sim`` as a user does: the suite's skip of the check is unset."""
    monkeypatch.delenv("HETDAT_STEP_CHECK", raising=False)
    yield


def sim(tmp_path: Path, *sets: str, flags: tuple[str, ...] = ("--json",)) -> list[str]:
    argv = ["sim", str(ARM), *flags, "--no-figure", "--out", str(tmp_path)]
    for s in sets:
        argv += ["--set", s]
    return argv


def test_the_default_check_reruns_at_dt_2_and_stops_there_when_they_agree(tmp_path: Path, capsys) -> None:
    assert main(sim(tmp_path, "run.dt=2.5e-4", flags=())) == 0
    cap = capsys.readouterr()
    assert cap.out.startswith("converged in dt: every tail metric moved by at most")
    assert "rerunning at dt/2 = 0.000125 s (about" in cap.err and "the step check took" in cap.err
    conv = json.loads((tmp_path / "summary.json").read_text())["convergence"]
    assert conv["checked"] is True and conv["converged"] is True
    assert conv["dt"] == [2.5e-4, 1.25e-4]  # dt / 4 is run only where the first pair disagrees
    assert conv["worst_relative_change"] <= 0.05 and conv["worst_metric"] in TAIL_METRICS
    for k in TAIL_METRICS:
        trend = conv["step_trend"][k]
        assert trend["values"] == conv["metrics"][k] and trend["estimate"] is None
        assert "only two levels" in trend["no_estimate_why"]


def test_no_check_skips_it_and_says_so_first(tmp_path: Path, capsys) -> None:
    assert main(sim(tmp_path, "run.dt=2.5e-4", *SHORT, flags=("--no-check",))) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == "step not checked: --no-check was given"
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["convergence"] == {"checked": False, "why": "--no-check was given"}


def test_the_file_and_the_environment_skip_it_too_naming_which(tmp_path: Path, capsys, monkeypatch) -> None:
    assert main(sim(tmp_path / "a", "run.dt=2.5e-4", *SHORT, "run.converge=false")) == 0
    assert json.loads(capsys.readouterr().out)["convergence"]["why"] == "run.converge = false in the scenario"
    monkeypatch.setenv("HETDAT_STEP_CHECK", "0")
    assert main(sim(tmp_path / "b", "run.dt=2.5e-4", *SHORT)) == 0
    conv = json.loads(capsys.readouterr().out)["convergence"]
    assert conv["checked"] is False and conv["why"].startswith("HETDAT_STEP_CHECK=0 in the environment")
    # an explicit request is not skipped by the environment, and goes down to dt / 4 as --converge did
    assert main(sim(tmp_path / "c", "run.dt=2.5e-4", "run.converge=true")) == 0
    assert json.loads(capsys.readouterr().out)["convergence"]["dt"] == [2.5e-4, 1.25e-4, 6.25e-5]


def test_an_unconverged_run_exits_1_and_says_it_first(tmp_path: Path, capsys) -> None:
    assert main(sim(tmp_path, "run.dt=2.5e-4", *SHORT, flags=())) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("NOT converged in dt: tracking_error_max_tail moved by 0.06")
    # the worst metric's value at each dt and its direction, in the line after
    assert "tracking_error_max_tail at dt = 0.00025, 0.000125, 6.25e-05 s: 0.132, 0.1408" in lines[1]
    assert "rises as dt shrinks" in lines[1] and "not first order" in lines[1]
    conv = json.loads((tmp_path / "summary.json").read_text())["convergence"]
    assert conv["converged"] is False and conv["dt"] == [2.5e-4, 1.25e-4, 6.25e-5]  # they disagreed: dt / 4 too
    assert (tmp_path / "trajectory.npz").exists()  # the run's outputs are still written, marked


def test_a_diverged_run_is_not_checked_and_says_why(tmp_path: Path, capsys) -> None:
    main(sim(tmp_path, "run.T=1", "run.tail_from=0.5"))  # at the file's dt = 1e-3 the arm diverges at t = 0.1 s
    summ = json.loads(capsys.readouterr().out)
    assert summ["metrics"]["diverged"] is True
    assert summ["convergence"]["checked"] is False and summ["convergence"]["why"].startswith("the run diverged")


def test_trends_give_the_richardson_estimate_only_when_first_order() -> None:
    dts = [1e-3, 5e-4, 2.5e-4]
    first = {"tracking_error_max_tail": 1.4, "tracking_error_rms_tail": 1.0}
    rows = [first, {"tracking_error_max_tail": 1.2, "tracking_error_rms_tail": 1.1},
            {"tracking_error_max_tail": 1.1, "tracking_error_rms_tail": 1.0}]  # fmt: skip
    block = judge(dts, rows, scale=1.0)
    t = trends(block)
    first_order, mixed = t["step_trend"]["tracking_error_max_tail"], t["step_trend"]["tracking_error_rms_tail"]
    assert first_order["estimate"] == pytest.approx(1.0) and first_order["no_estimate_why"] is None
    assert first_order["direction"] == "falls"
    assert mixed["estimate"] is None and mixed["direction"] == "mixed" and "not first order" in mixed["no_estimate_why"]
    assert t["worst_metric"] == "tracking_error_max_tail"  # 0.2 / 1.2 is the largest move


def test_a_noisy_run_on_different_draws_is_judged_over_its_seeds(tmp_path: Path, capsys) -> None:
    sets = ("run.dt=2.5e-4", "run.T=2", "run.tail_from=1", "network.sensing.noise.std=0.01")
    main(sim(tmp_path, *sets, flags=("--json", "--converge")))
    conv = json.loads(capsys.readouterr().out)["convergence"]
    assert any("different draws" in n for n in conv["notes"])
    assert conv["realization"] == "different" and conv["seeds"] == 5 and "by_seeds" in conv
    assert not any("bare tolerance" in n for n in conv["notes"])  # that is said only where no seed could be run


def test_auto_chooses_2_5e_4_on_the_arm_team_at_its_full_length(tmp_path: Path, capsys) -> None:
    assert main(sim(tmp_path, "run.dt=auto", flags=())) == 0
    cap = capsys.readouterr()
    assert 'run.dt = "auto": dt = 0.001 s diverged at t = 0.1 s' in cap.err
    assert "chose dt = 0.00025 s" in cap.err
    assert cap.out.startswith("converged in dt")
    summ = json.loads((tmp_path / "summary.json").read_text())
    choice = summ["dt_choice"]
    assert [lv["dt"] for lv in choice["tried"]] == [1e-3, 5e-4, 2.5e-4, 1.25e-4]  # each run once
    assert [lv["diverged"] for lv in choice["tried"]] == [True, True, False, False]
    assert choice["chosen"] == 2.5e-4 and summ["dt"] == 2.5e-4 and "largest step" in choice["rule"]
    assert choice["comparisons"] == [
        {"dt": [2.5e-4, 1.25e-4], "worst_relative_change": summ["convergence"]["worst_relative_change"], "agree": True}
    ]
    # the chosen step's check is the comparison that chose it; the outputs are that step's run
    assert summ["convergence"]["dt"] == [2.5e-4, 1.25e-4] and summ["convergence"]["converged"] is True
    assert summ["metrics"]["tracking_error_max_tail"] == choice["tried"][2]["metrics"]["tracking_error_max_tail"]
    assert summ["steps_done"] == round(20 / 2.5e-4)
    with np.load(tmp_path / "trajectory.npz") as z:
        assert z["t"][-1] == pytest.approx(20.0)


def test_auto_with_no_step_passing_stops_with_exit_1_and_the_table(tmp_path: Path, capsys) -> None:
    assert main(sim(tmp_path, "run.dt=auto", "run.T=0.5", "run.tail_from=0.25", "run.converge_tolerance=1e-9")) == 1
    err = capsys.readouterr().err
    assert "NO step passed" in err and "the finest tried is 7.8125e-06 s. There is no result." in err
    for dt in ("0.001", "0.0005", "0.00025", "1.5625e-05", "7.8125e-06"):
        assert f"\n  {dt:<12} " in err
    assert "accuracy at 0.001: run.dt: 0.001 s does not resolve the boundary layer" in err
    assert not (tmp_path / "summary.json").exists() and not (tmp_path / "trajectory.npz").exists()
    choice = json.loads((tmp_path / "dt_choice.json").read_text())
    assert choice["chosen"] is None and len(choice["tried"]) == 8 and len(choice["comparisons"]) == 5
    assert all(not c["agree"] for c in choice["comparisons"])


def test_auto_starts_at_the_first_step_that_holds_a_control_period_in_seconds(tmp_path: Path, capsys) -> None:
    sets = ("run.dt=auto", "run.control_period_s=2.5e-4", *SHORT)
    assert main(sim(tmp_path, *sets)) == 0
    assert "dt = 0.001 s not tried: run.control_period_s: 0.00025 s is not a whole number" in capsys.readouterr().err
    choice = json.loads((tmp_path / "summary.json").read_text())["dt_choice"]
    assert [s["dt"] for s in choice["not_whole_steps"]] == [1e-3, 5e-4]
    assert choice["tried"][0]["dt"] == 2.5e-4 and choice["chosen"] is not None and choice["chosen"] <= 2.5e-4


def test_check_says_what_auto_will_do_and_agent_refuses_it(capsys) -> None:
    assert main(["check", str(ARM), "--set", "run.dt=auto"]) == 0
    out = capsys.readouterr().out
    assert 'dt = "auto"' in out and "keeps the largest step that agrees with its half" in out
    assert main(["agent", str(ARM), "--id", "1", "--set", "run.dt=auto"]) == 2
    err = capsys.readouterr().err
    assert 'run.dt: "auto" is chosen by hetdat sim, not by hetdat agent' in err and "--set run.dt=<that step>" in err


@pytest.mark.multiprocess
def test_a_networked_run_of_auto_runs_at_the_step_chosen_in_process_and_equals_it(tmp_path: Path) -> None:
    from sim.engine.batch import simulate
    from sim.net.launch import launch
    from sim.scenario.model import load

    sets = ["run.dt=auto", "run.T=0.6", "run.tail_from=0.3", "run.sample_dt=0.05"]
    said: list[str] = []
    summ = launch(ARM, sets, out=tmp_path / "net", record=False, figure=False, log=said.append)
    choice = summ["dt_choice"]
    assert choice["tried"][0]["diverged"] and summ["dt"] == choice["chosen"] < 1e-3  # 1e-3 diverges: the arm
    assert any("chose" in line for line in said)
    twin = load(ARM, [*sets[1:], f"run.dt={summ['dt']!r}"])
    res = simulate(twin)
    net = np.load(tmp_path / "net" / "trajectory.npz")
    assert not summ["metrics"]["diverged"] and np.array_equal(net["x"], res.x)


def test_a_networked_run_of_auto_is_refused_when_a_hold_is_counted_in_steps(tmp_path: Path) -> None:
    from sim.net.launch import launch
    from sim.scenario.fields import ScenarioError

    sets = ["run.dt=auto", "run.T=0.6", "run.tail_from=0.3", "agents.3.period=2"]
    with pytest.raises(ScenarioError, match=r"gives a hold or an interval in steps.*period_s"):
        launch(ARM, sets, out=tmp_path / "net", record=False, figure=False, log=lambda m: None)
    assert not (tmp_path / "net").exists()


def test_the_readmes_first_run_chooses_a_step_that_runs_and_converges(tmp_path: Path, capsys) -> None:
    own = ARM.parent.parent.parent / "examples" / "own-arm-team.toml"
    assert main(["sim", str(own), "--json", "--no-figure", "--out", str(tmp_path)]) == 0
    summ = json.loads(capsys.readouterr().out)
    assert summ["dt"] == 2.5e-4 and summ["convergence"]["converged"] and not summ["metrics"]["diverged"]
    assert [lv["diverged"] for lv in summ["dt_choice"]["tried"][:2]] == [True, True]  # 1e-3, 5e-4: the arm
    assert main(["sim", str(own), "--set", "run.dt=1e-3", "--no-figure", "--out", str(tmp_path / "coarse")]) == 1
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("DIVERGED at t = 0.009 s: agent 4's v[0]") and "velocity loop" in first
