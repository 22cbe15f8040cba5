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
    scn = load(example_path(path), [*sets, "run.T=2", "run.tail_from=1"])
    text = accuracy_section([(label, "in-process", summary(scn, simulate(scn)))])
    line = next(ln for ln in text.splitlines() if ln.startswith(f"- {label} (in-process): "))
    assert "dt k / eps = 1.6 > 0.25" in line and "--converge" in text
    assert "nothing unresolved" in accuracy_section([("x", "in-process", {"accuracy": []})])
