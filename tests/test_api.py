"""The Python API (``sim.load``, ``check``, ``simulate``, ``sweep``, ``run``, ``report``) gives what the CLI gives.

On a team that is not the paper's (tests/data/arm-team.toml, eight agents with a two-link arm), short
runs at dt = 2.5e-4 (where it runs; it diverges at 1e-3). Each function's output is compared with its
command's, run in process through :func:`sim.cli.main` on the same file and ``--set`` items.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import sim
from sim.cli import main
from sim.scenario.check import resolved
from sim.scenario.model import load as model_load
from sim.study.columns import TIMING_COLUMNS
from tests.npz import read_npz

ROOT = Path(__file__).resolve().parents[1]
ARM = str(ROOT / "tests" / "data" / "arm-team.toml")
SHORT = {"run.dt": 2.5e-4, "run.T": 2.0, "run.tail_from": 1.0}
SHORT_SETS = [f"{k}={v!r}" for k, v in SHORT.items()]
PUBLIC = ["Result", "Rows", "Scenario", "ScenarioError", "check", "load", "report", "run", "simulate", "sweep"]


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` in process; its exit code, stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def sets(items: list[str]) -> list[str]:
    return [a for item in items for a in ("--set", item)]


def stable(obj: Any) -> Any:
    """``obj`` as JSON reads it back, without what differs between two identical runs: their wall times."""
    return _stable(json.loads(json.dumps(obj)))


def _stable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _stable(v) for k, v in obj.items() if k not in TIMING_COLUMNS}
    if isinstance(obj, list):
        return [_stable(v) for v in obj]
    return obj


def test_import_sim_imports_no_numpy_numba_or_zenoh() -> None:
    code = (
        "import sys, sim, sim.cli; sim.cli.build_parser(); "
        "print([m for m in ('numpy', 'numba', 'zenoh', 'rerun') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_the_public_names_are_listed_and_resolve() -> None:
    assert sorted(sim.__all__) == PUBLIC
    for name in PUBLIC:
        assert getattr(sim, name) is not None
    assert sim.Scenario is type(sim.load(ARM))
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        _ = sim.nothing  # type: ignore[attr-defined]


def test_load_takes_set_as_the_command_line_would_parse_it() -> None:
    given = {**SHORT, "algorithm.mode": "robust", "agents.4.x0": [0.1, 0.2], "network.comm.delay": {"value": 0.0}}
    items = [*SHORT_SETS, "algorithm.mode=robust", "agents.4.x0=[0.1, 0.2]", "network.comm.delay={ value = 0.0 }"]
    assert resolved(sim.load(ARM, set=given)) == resolved(model_load(ARM, items))
    assert sim.load(ARM, set={**SHORT, "run.T": np.float64(2.0)}).run.T == 2.0  # a numpy number is a number


@pytest.mark.parametrize(
    ("given", "needle"),
    [
        ({"run.dt": -1.0}, "run.dt"),
        ({"agents.99.beta": 1.0}, "no agent with id 99"),
        ({"run.T": object()}, "set['run.T']"),
        ({"run.nothing": 1}, "nothing"),
    ],
)
def test_bad_input_is_a_scenario_error_naming_the_field(given: dict[str, Any], needle: str) -> None:
    with pytest.raises(sim.ScenarioError) as exc:
        sim.load(ARM, set=given)
    assert needle in str(exc.value)


def test_a_scenario_not_from_load_is_refused_by_name() -> None:
    changed = dataclasses.replace(sim.load(ARM, set=SHORT), name="other")
    with pytest.raises(sim.ScenarioError, match=r"not one sim.load returned.*sim.load\(path, set="):
        sim.simulate(changed)
    with pytest.raises(sim.ScenarioError, match=r"grid\['run.seed'\]: expected a list"):
        sim.sweep(sim.load(ARM, set=SHORT), {"run.seed": 3}, out="unused")  # type: ignore[dict-item]


def test_check_gives_the_lines_hetdat_check_prints() -> None:
    scn = sim.load(ARM)  # at dt = 1e-3 the arm's loops are not resolved: accuracy notes
    code, out, _ = run_cli(["check", ARM])
    assert code == 0
    printed = [ln.removeprefix("    - ") for ln in out.splitlines() if ln.startswith("    - ")]
    assert sim.check(scn) == printed
    assert printed, "the arm team at dt = 1e-3 has accuracy notes: a test of nothing otherwise"


def test_simulate_gives_hetdat_sims_summary_and_arrays(tmp_path: Path) -> None:
    code, _, _ = run_cli(["sim", ARM, *sets(SHORT_SETS), "--no-figure", "--out", str(tmp_path / "cli")])
    assert code == 0
    cli = json.loads((tmp_path / "cli" / "summary.json").read_text())
    res = sim.simulate(sim.load(ARM, set=SHORT), out=tmp_path / "api", figure=False)
    assert stable(json.loads((tmp_path / "api" / "summary.json").read_text())) == stable(cli)
    assert stable(res.summary) == stable(cli) and res.metrics == cli["metrics"]
    npz = read_npz(tmp_path / "cli" / "trajectory.npz")
    for name in ("t", "x", "v", "r"):
        assert np.array_equal(getattr(res, name), npz[name], equal_nan=True), name
    # the suite's HETDAT_STEP_CHECK=0 skips the check, as for hetdat sim, and the result says so
    assert res.verdict == "not checked" and res.converged is None and res.exit_code == 0
    assert "HETDAT_STEP_CHECK=0" in cli["convergence"]["why"] and "not checked" in repr(res)
    nothing = sim.simulate(sim.load(ARM, set=SHORT))  # out=None: the same run, nothing written
    assert nothing.out is None and stable(nothing.summary) == stable(cli)


def test_converge_checks_the_step_as_hetdat_sim_does(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HETDAT_STEP_CHECK")  # the user's default: the step is checked
    code, _, _ = run_cli(["sim", ARM, *sets(SHORT_SETS), "--no-figure", "--out", str(tmp_path)])
    cli = json.loads((tmp_path / "summary.json").read_text())
    res = sim.simulate(sim.load(ARM, set=SHORT))
    assert stable(res.summary["convergence"]) == stable(cli["convergence"])
    assert cli["convergence"]["checked"] is not False
    assert res.converged is cli["convergence"]["converged"] and res.exit_code == code
    assert res.verdict == ("converged" if res.converged else "not converged")
    off = sim.simulate(sim.load(ARM, set=SHORT), converge=False)
    assert off.summary["convergence"] == {"checked": False, "why": "converge=False was given"}
    assert off.verdict == "not checked" and off.metrics == res.metrics


def test_a_diverged_run_says_so_first_and_raises_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HETDAT_STEP_CHECK")
    scn = sim.load(ARM)  # dt = 1e-3: the arm team diverges early
    res = sim.simulate(scn)
    code, _, _ = run_cli(["sim", ARM, "--no-figure", "--no-check", "--json"])
    assert res.verdict == "diverged" and res.diverged and res.exit_code == code == 1
    assert res.summary["divergence"] is not None and res.summary["divergence"]["agent"] is not None
    assert res.summary["convergence"]["checked"] is False and "diverged" in res.summary["convergence"]["why"]
    assert repr(res).startswith("<Result 'arm-team', dt = 0.001 s: diverged: DIVERGED at t = ")
    assert np.isnan(res.x[-1]).all()  # the samples after the divergence are not numbers


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, sim.Rows]:
    """The same two-value sweep by ``hetdat sweep`` and by :func:`sim.sweep` (the suite skips its step check)."""
    root = tmp_path_factory.mktemp("sweeps")
    grid = "network.sensing.noise.std=0.0,0.01"
    argv = ["sweep", ARM, *sets(SHORT_SETS), "--grid", grid, "--jobs", "1", "--out", str(root / "cli")]
    code, _, err = run_cli(argv)
    assert code == 0, err
    rows = sim.sweep(sim.load(ARM, set=SHORT), {"network.sensing.noise.std": [0.0, 0.01]}, out=root / "api", jobs=1)
    return root / "cli", root / "api", rows


def test_sweep_gives_hetdat_sweeps_rows(swept: tuple[Path, Path, sim.Rows]) -> None:
    cli, api, rows = swept
    obj = json.loads((cli / "results.json").read_text())  # {"columns", "data"}: one list of values per row
    written = [dict(zip(obj["columns"], vals, strict=True)) for vals in obj["data"]]
    assert len(rows) == 2 and stable(list(rows)) == stable(written)
    assert rows.out == api and rows.ok and rows.exit_code == 0


def test_report_gives_hetdat_reports_json(swept: tuple[Path, Path, sim.Rows], tmp_path: Path) -> None:
    cli, _, _ = swept
    code, _, err = run_cli(["report", str(cli), "--out", str(tmp_path / "cli")])
    assert code == 0, err
    got = sim.report(cli, out=tmp_path / "api")
    assert got == json.loads((tmp_path / "cli" / "report.json").read_text())
    assert got == json.loads((tmp_path / "api" / "report.json").read_text())


TRIO = """\
name = "trio"
[run]
T = 0.5
dt = 1e-3
tail_from = 0.25
[algorithm]
id = 1
mode = "robust"
[graph]
edges = [[1, 2], [2, 3]]
[[agents]]
id = 1
kind = "single"
x0 = [0.5]
reference = { kind = "sinusoid", amplitude = [0.4], omega = [0.5] }
[[agents]]
id = 2
kind = "double"
x0 = [-0.4]
reference = { kind = "constant", value = [0.3] }
[[agents]]
id = 3
kind = "single"
x0 = [0.1]
reference = { kind = "sinusoid", amplitude = [0.2], omega = [0.3] }
"""


@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_run_is_a_lockstep_networked_run_equal_to_simulate(tmp_path: Path) -> None:
    path = tmp_path / "trio.toml"
    path.write_text(TRIO)
    scn = sim.load(path, set={"run.mode": "lockstep"})
    summ = sim.run(scn, out=tmp_path / "run", record=False, log=lambda _: None)
    assert summ["complete"] and not summ.get("degraded"), summ["warnings"]
    assert summ["network"]["topology"] == "router" and summ["network"]["mode"] == "lockstep"
    assert json.loads(json.dumps(summ)) == json.loads((tmp_path / "run" / "summary.json").read_text())
    # lockstep over a router is hetdat sim exactly
    assert summ["metrics"] == sim.simulate(scn, converge=False).metrics
