"""`hetdat sim`, `hetdat demo`'s table and the metrics, as a user meets them."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from sim.cli import build_parser, main
from sim.demo import comparison_table
from sim.results.metrics import consensus_error, mean_error, settling_time, summarise, tracking_error
from tests.npz import read_npz

ROOT = Path(__file__).resolve().parent.parent
PAPER = str(ROOT / "examples" / "paper.toml")
FILTER = str(ROOT / "examples" / "paper-filter.toml")
SHORT = ["--set", "run.T=3", "--set", "run.tail_from=2"]

SUMMARY_KEYS = {
    "schema",
    "scenario",
    "algorithm",
    "mode",
    "options",
    "dt",
    "T",
    "tail_from",
    "seed",
    "n_agents",
    "metrics",
    "wall_time_s",
}
METRIC_KEYS = {
    "tracking_error_max_tail",
    "tracking_error_rms_tail",
    "mean_error_max_tail",
    "consensus_error_max_tail",
    "settling_time",
    "diverged",
}


def test_sim_writes_summary_trajectory_and_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["sim", FILTER, "--out", str(out), *SHORT]) == 0
    summ = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= summ.keys()
    assert METRIC_KEYS <= summ["metrics"].keys()
    assert set(summ["options"]) >= {"sign", "eps", "coupling"}
    assert summ["schema"] == 1 and summ["algorithm"] == 2 and summ["mode"] == "robust"
    assert summ["options"]["sign"] == "sat" and summ["options"]["eps"] > 0 and summ["options"]["eps_auto"]
    traj = read_npz(out / "trajectory.npz")
    assert {"t", "x", "v", "r", "r_avg", "theta_hat"} <= set(traj)
    assert traj["x"].shape == (31, 6, 2) and traj["r_avg"].shape == (31, 2)
    png = (out / "trajectories.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    text = capsys.readouterr().out
    assert "Algorithm 2, mode robust" in text and "eps=" in text and "(auto)" in text


def test_sim_json_prints_the_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The paper's example as printed diverges at 2.5 s: exit 1, the JSON printed all the same.
    assert main(["sim", PAPER, "--out", str(tmp_path), "--json", "--no-figure", *SHORT]) == 1
    summ = json.loads(capsys.readouterr().out)
    assert summ["divergence"]["agent"] == 5
    assert summ["mode"] == "paper" and summ["options"]["eps"] is None
    assert summ["warnings"] and "Theorem 1" in summ["warnings"][0]
    assert not (tmp_path / "trajectories.png").exists()


def test_ctrl_c_ends_the_run_and_still_writes_it_marked_incomplete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sim.engine.command as report

    real = report.simulate

    def interrupted(scn, progress, stop):
        # A real SIGINT to this process, once the run is under way (at its first progress report, after
        # the first chunk of steps; a timer could fire after a run that is over, into the next test):
        # the handler hetdat sim installs must end the run between two steps instead of raising in one.
        sent = []

        def under_way(frac: float) -> None:
            if not sent:
                sent.append(frac)
                os.kill(os.getpid(), signal.SIGINT)

        return real(scn, under_way, stop)

    monkeypatch.setattr(report, "simulate", interrupted)
    assert main(["sim", FILTER, "--out", str(tmp_path), "--no-figure"]) == 130
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["complete"] is False and 0 < summ["steps_done"] < 100_000
    x = read_npz(tmp_path / "trajectory.npz")["x"]
    done = np.isfinite(x[:, 0, 0])
    assert done[0] and not done[-1]


def test_diverged_run_is_reported_as_such(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A diverged run exits 1, so a script cannot take it as a result; it says so on its first line.
    assert main(["sim", PAPER, "--out", str(tmp_path), "--set", "run.T=10", "--set", "run.tail_from=5"]) == 1
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("DIVERGED at t = 2.451 s: agent 5's v[1]")
    assert "(the run stopped at the sample t = 2.5 s)" in first
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["metrics"]["diverged"] is True and summ["diverged_at"] == pytest.approx(2.5)
    assert summ["metrics"]["tracking_error_max_tail"] is None


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["sim", "no-such-file.toml"], "cannot read the scenario file"),
        (["sim", PAPER, "--set", "run.dt=-1"], "run.dt: must be > 0"),
        (["sim", PAPER, "--set", "algorithm.mode=fast"], "algorithm.mode: got 'fast'; allowed: paper, robust"),
        (["sim", PAPER, "--set", "agents.9.beta=3"], "no agent with id 9"),
        (["sim", str(ROOT / "examples")], "is a folder, not a scenario file; give a TOML file"),
        (["sim", PAPER, "--out", PAPER], "is a file, not a folder; give --out a folder you can write to"),
        (["sim", PAPER, "--out", "/proc/hetdat-test"], "cannot create the folder"),
        (["sim", PAPER, "--set", "run.T=1e9", "--set", "run.dt=1e-6"], "raise run.sample_dt or shorten run.T"),
        (["run", PAPER, "--out", PAPER], "is a file, not a folder"),
        (["demo", "--out", PAPER + "/x"], "is a file, so no folder can be made in it"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_help_explains_every_command() -> None:
    text = build_parser().format_help()
    for cmd in ("sim", "run", "router", "agent", "record", "view", "bench", "demo"):
        assert cmd in text
    assert "--set" in text


def test_comparison_table_names_mode_options_and_divergence() -> None:
    base = {
        "options": {"sign": "sat", "eps": 0.29, "coupling": "edge"},
        "dt": 1e-3,
        "convergence": {"checked": True, "converged": True, "worst_relative_change": 0.031, "dt": [1e-3, 5e-4]},
        "diverged_at": None,
        "wall_time_s": 1.0,
        "metrics": dict.fromkeys(METRIC_KEYS, 0.1) | {"diverged": False, "settling_time": None},
    }
    div = base | {
        "options": {"sign": "sgn", "eps": None, "coupling": None},
        "diverged_at": 2.5,
        "metrics": base["metrics"] | {"diverged": True},
    }
    table = comparison_table([("a", "in-process", base), ("b", "in-process", div)])
    # the step check first: converged (how far it moved) or DIVERGED (when), then the step and the options
    assert "| a | in-process | converged: moved at most 3.1 % over dt, dt/2 | 0.001 | sat | 0.29 | edge |" in table
    assert "| b | in-process | **DIVERGED** at t = 2.5 s | 0.001 | sgn | - | - |" in table


# --------------------------------------------------------------------------- metrics by hand
def test_metrics_against_hand_values() -> None:
    t = np.array([0.0, 1.0, 2.0])
    x = np.array([[[3.0, 4.0], [0.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0]], [[0.0, 0.1], [0.0, -0.1]]])
    r_avg = np.zeros((3, 2))
    np.testing.assert_allclose(tracking_error(x, r_avg), [5.0, 1.0, 0.1])
    np.testing.assert_allclose(mean_error(x, r_avg), [2.5, 0.0, 0.0])
    np.testing.assert_allclose(consensus_error(x), [2.5, 1.0, 0.1])
    r = np.zeros((3, 2, 2))
    r[:, 0, 0] = 10.0  # largest |r_i(t)| = 10, so the settling threshold is 0.5
    m = summarise(t, x, r, r_avg, tail_from=1.0, diverged=False)
    assert m["tracking_error_max_tail"] == pytest.approx(1.0)
    assert m["tracking_error_rms_tail"] == pytest.approx(np.sqrt((1.0 + 0.01) / 2))
    assert m["settling_time"] == pytest.approx(2.0)


def test_settling_time_never_and_always() -> None:
    t = np.arange(4.0)
    assert settling_time(t, np.array([1.0, 0.0, 0.0, 2.0]), 0.5) is None
    assert settling_time(t, np.array([0.1, 0.1, 0.1, 0.1]), 0.5) == 0.0
    assert settling_time(t, np.array([1.0, np.nan, 0.1, 0.1]), 0.5) == 2.0
