"""``hetdat assemble``: the outputs of a networked run rebuilt from its agents' own files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim.cli import main
from sim.net.launch import launch

ROOT = Path(__file__).resolve().parent.parent
FILTER = ROOT / "examples" / "paper-filter.toml"
SETS = ["run.T=0.5", "run.tail_from=0.2"]

pytestmark = pytest.mark.multiprocess


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("asm")
    summ = launch(FILTER, SETS, out=out, record=False, figure=False, log=lambda m: None)
    assert summ["complete"]
    return out, summ


def test_assemble_rebuilds_the_summary_the_launcher_wrote(run_dir, capsys):
    out, summ = run_dir
    (out / "summary.json").unlink()
    assert main(["assemble", str(out), "--no-figure", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["metrics"] == summ["metrics"]
    assert again["impairments"] == summ["impairments"]
    assert again["complete"] is True and again["assembled"]["agent_files"] == 6


def test_assemble_with_an_agent_file_missing_says_so_and_fails(run_dir, tmp_path, capsys):
    out, _ = run_dir
    part = tmp_path / "part"
    (part / "agents").mkdir(parents=True)
    (part / "run.json").write_text((out / "run.json").read_text())
    for f in (out / "agents").glob("agent-*.npz"):
        if f.name != "agent-3.npz":
            (part / "agents" / f.name).write_bytes(f.read_bytes())
    assert main(["assemble", str(part), "--no-figure", "--json"]) == 1
    summ = json.loads(capsys.readouterr().out)
    assert summ["complete"] is False
    assert summ["processes"]["3"]["status"] == "missing"
    assert "assembled from 5 of 6 agent files" in summ["warnings"]


def test_assemble_without_a_manifest_needs_the_scenario(tmp_path, capsys):
    assert main(["assemble", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--scenario" in err
