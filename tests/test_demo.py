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
