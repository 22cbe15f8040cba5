"""``hetdat check``: a scenario validated and printed resolved, nothing run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.cli import main
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parents[1]

# Not the paper's team: two singles, two doubles and a two-link arm, ids 10..., a star plus one chord.
TEAM = """
name = "my-lab-team"
[run]
T = 20.0
dt = 5e-4
tail_from = 10.0
[algorithm]
id = 1
mode = "robust"
beta = 12.0
[graph]
edges = [[10, 20], [10, 21], [10, 30], [10, 11], [20, 21]]
[[agents]]
id = 10
kind = "single"
x0 = [0.0, 0.0]
reference = { kind = "constant", value = [1.0, 1.0] }
[[agents]]
id = 11
kind = "single"
x0 = [1.0, 0.0]
beta = 20.0
reference = { kind = "sinusoid", amplitude = [1.0, 0.5], omega = [0.2, 0.1], phase = [0.0, 0.0] }
[[agents]]
id = 20
kind = "double"
x0 = [0.0, 2.0]
reference = { kind = "constant", value = [0.0, 0.5] }
[[agents]]
id = 21
kind = "double"
x0 = [2.0, 2.0]
reference = { kind = "ramp", slope = [0.01, 0.0], offset = [0.0, 0.0] }
[[agents]]
id = 30
kind = "euler-lagrange"
x0 = [0.5, 0.5]
plant = { model = "two-link-arm" }
theta_hat0 = [0.0, 0.0, 0.0, 0.0, 0.0]
reference = { kind = "constant", value = [0.5, 0.2] }
[network.sensing]
noise = { std = 0.01 }
"""


@pytest.fixture()
def team(tmp_path: Path) -> Path:
    path = tmp_path / "team.toml"
    path.write_text(TEAM)
    return path


def test_check_prints_agents_by_id_with_kind_and_neighbours_the_graph_eps_and_warnings(
    team: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["check", str(team), "--set", "run.T=30"]) == 0
    out = capsys.readouterr().out
    scn = load(team, ["run.T=30"])
    assert out.splitlines()[0] == f"my-lab-team: {team} --set run.T=30 is valid (nothing was run)"
    assert "T = 30 s, dt = 0.0005 s (60000 steps)" in out
    assert f"sign sat, eps = {scn.options.eps:.4g} (chosen automatically" in out
    assert "graph: 5 agents, 5 edges (max degree 4): 10-11, 10-20, 10-21, 10-30, 20-21" in out
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith("    ") and line.split()[0].isdigit()}
    assert set(rows) == {"10", "11", "20", "21", "30"}
    assert "single" in rows["11"] and rows["11"].endswith("neighbours 10") and "beta = 20" in rows["11"]
    assert "euler-lagrange two-link-arm" in rows["30"] and rows["30"].endswith("neighbours 10")
    assert rows["10"].endswith("neighbours 11, 20, 21, 30")
    assert "network.sensing: noise {std = 0.01}" in out and "network.comm: ideal" in out
    for w in scn.warnings:
        assert f"    - {w}" in out
    assert any("ramp is unbounded" in w for w in scn.warnings)


def test_check_json_is_the_resolved_scenario(team: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", str(team), "--json", "--set", "algorithm.eps=0.05"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["algorithm"] | {"gains": None} == {
        "id": 1, "mode": "custom", "sign": "sat", "eps": 0.05, "eps_auto": False, "coupling": None, "gains": None,
    }  # fmt: skip
    assert doc["algorithm"]["gains"] == {"beta": 12.0, "alpha": 15.0}
    assert [a["id"] for a in doc["agents"]] == [10, 11, 20, 21, 30]
    assert [a["kind"] for a in doc["agents"]] == ["single", "single", "double", "double", "euler-lagrange"]
    assert doc["agents"][1]["gains"] == {"beta": 20.0} and doc["agents"][0]["gains"] == {}
    assert doc["graph"]["edges"] == [[10, 11], [10, 20], [10, 21], [10, 30], [20, 21]]
    assert doc["network"]["sensing"] == {"noise": {"std": 0.01}} and doc["network"]["links"] == []
    assert doc["memory"] > 0 and doc["warnings"]


def test_check_shows_a_link_override(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", str(ROOT / "examples/impaired.toml"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    scn = load(ROOT / "examples/impaired.toml")
    assert len(doc["network"]["links"]) == len(scn.network.overrides) > 0
    first, o = doc["network"]["links"][0], scn.network.overrides[0]
    assert (first["channel"], first["from"], first["to"]) == (o.channel, o.src, o.dst)
    assert set(first) - {"channel", "from", "to"} == set(o.keys)


@pytest.mark.parametrize(
    ("sets", "needle"),
    [
        (["run.dt=0"], "hetdat check: run.dt: must be > 0, got 0.0"),
        (["agents.99.beta=3"], "no agent with id 99"),
        (["graph.edges=[[10, 11]]"], "graph"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    team: Path, capsys: pytest.CaptureFixture[str], sets: list[str], needle: str
) -> None:
    assert main(["check", str(team), *[f"--set={s}" for s in sets]]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1 and needle in captured.err


def test_check_runs_nothing(team: Path, tmp_path: Path) -> None:
    code = (
        "import sys; from sim.cli import main; rc = main(['check', sys.argv[1]]); "
        "print(rc, [m for m in ('sim.engine.batch', 'zenoh', 'rerun', 'matplotlib') if m in sys.modules])"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(team)], cwd=tmp_path, capture_output=True, text=True, timeout=60,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert proc.stdout.splitlines()[-1] == "0 []", proc.stderr
    assert list(tmp_path.iterdir()) == [team]  # no output folder, nothing written
