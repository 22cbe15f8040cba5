"""`hetdat demo` finds the examples it names, from any working directory."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.demo import DEMO_CASES, example_path


def test_every_example_the_demo_names_exists(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # not the source tree: the examples are found beside the package
    for label, rel, _ in DEMO_CASES:
        assert Path(example_path(rel)).is_file(), (label, rel)
    assert Path(example_path("examples/paper-filter.toml")).is_file()  # the networked row's (sim.net.launch.demo_runs)


def test_the_report_says_what_each_runs_step_does_not_resolve() -> None:
    from sim.demo import DEMO_CASES, accuracy_section, example_path
    from sim.engine.batch import simulate
    from sim.results.summary import summary
    from sim.scenario.model import load

    label, path, sets = DEMO_CASES[1]  # Algorithm 1, robust: its layer is not resolved at dt = 1e-3
    scn = load(example_path(path), [*sets, "run.T=2", "run.tail_from=1", "run.dt=1e-3"])
    text = accuracy_section([(label, "in-process", summary(scn, simulate(scn)))])
    line = next(ln for ln in text.splitlines() if ln.startswith(f"- {label} (in-process): "))
    assert "dt k / eps = 1.6 > 0.25" in line and "checks by default" in text
    assert "nothing unresolved" in accuracy_section([("x", "in-process", {"accuracy": []})])


def test_a_corrected_row_runs_at_the_step_auto_chose_and_is_checked_at_dt_2_and_dt_4(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sim.demo import comparison_table, demo_run

    monkeypatch.delenv("HETDAT_STEP_CHECK", raising=False)
    label, path, sets = DEMO_CASES[1]  # Algorithm 1 robust: 1e-3 does not agree with its half
    short = ["run.T=10", "run.tail_from=5"]
    summ = demo_run(example_path(path), [*sets, *short], tmp_path / label)
    assert summ["dt"] == summ["dt_choice"]["chosen"] < 1e-3 and summ["dt_choice"]["tried"][0]["dt"] == 1e-3
    conv = summ["convergence"]
    assert conv["checked"] is not False and conv["dt"] == [summ["dt"], summ["dt"] / 2, summ["dt"] / 4]
    row = comparison_table([(label, "in-process", summ)]).splitlines()[-1]
    verdict = "converged" if conv["converged"] else "**NOT converged**"
    assert row.startswith(f"| {label} | in-process | {verdict} (dt chosen by auto): moved at most ")
    printed = demo_run(example_path(DEMO_CASES[0][1]), [*DEMO_CASES[0][2], *short], tmp_path / "p")
    last = comparison_table([("p", "in-process", printed)]).splitlines()[-1]
    assert last.startswith("| p | in-process | **DIVERGED**")


def test_a_networked_row_borrows_its_twins_check_only_when_equal() -> None:
    from sim.demo import twin_checked

    metrics = {k: 0.1 for k in ("tracking_error_max_tail", "tracking_error_rms_tail", "mean_error_max_tail",
                                "consensus_error_max_tail")}  # fmt: skip
    twin = {"dt": 1e-3, "metrics": {**metrics, "diverged": False}, "convergence": {"converged": True}}
    net = {"dt": 1e-3, "metrics": {**metrics, "diverged": False}}
    _, engine, s = twin_checked(("a", "zenoh", net), [("a", "in-process", twin)])
    assert engine == "zenoh (equals in-process)" and s["convergence"]["converged"] is True
    off = {**net, "metrics": {**net["metrics"], "tracking_error_max_tail": 0.2}}
    _, engine, s = twin_checked(("a", "zenoh", off), [("a", "in-process", twin)])
    assert engine == "zenoh" and s["convergence"]["checked"] is False
