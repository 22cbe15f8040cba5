"""Realtime sweeps: each cell a realtime networked run, measured, set beside its in-process twin in the report."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from sim.cli import main
from sim.results.intervals import mean_ci
from sim.study.check import REALTIME_WHY, read_check
from sim.study.executors import cell_folder, read_errors
from sim.study.plan import make_plan
from sim.study.report.realtime import COMPARED, TITLE
from sim.study.report.text import TRACK, fmt
from sim.study.report.write import write_report
from sim.study.store import TWIN_DIR, read_results

# A team that is not the paper's: 4 agents, single and double integrators, a ring, T under a second at 500 Hz,
# so that the router and 4 agent processes are held by 2 busy cores.
TEAM = """
name = "rt-team"

[run]
T = 0.4
dt = 2e-3
tail_from = 0.2
seed = 11
sample_dt = 0.01
timeout_s = 30

[algorithm]
id = 2
mode = "robust"

[network.sensing]
noise = { kind = "gaussian", std = 0.001 }

[network.comm]
delay = { kind = "constant", value = 0.0 }
loss = { kind = "bernoulli", p = 0.05 }

[graph]
edges = [[1, 2], [2, 3], [3, 4], [4, 1]]

[[agents]]
id = 1
kind = "single"
x0 = [1.0, -1.0]
reference = { kind = "constant", value = [0.5, 0.0] }

[[agents]]
id = 2
kind = "double"
x0 = [-2.0, 0.5]
reference = { kind = "constant", value = [1.0, -0.5] }

[[agents]]
id = 3
kind = "single"
x0 = [0.5, 1.5]
reference = { kind = "constant", value = [0.0, 0.3] }

[[agents]]
id = 4
kind = "double"
x0 = [-1.0, -1.0]
reference = { kind = "constant", value = [-1.5, 1.0] }
"""
GRID = ["--grid", "network.comm.delay.value=0,0.004", "--grid", "algorithm.id=1,2", "--repeat", "2"]
SETS = ["--set", "run.mode=realtime"]


def _team(tmp_path: Path) -> Path:
    path = tmp_path / "team.toml"
    path.write_text(TEAM)
    return path


def _plan(scn: Path):  # the sweep's cells and their --set items, as the sweep made them
    return make_plan(scn, ["run.mode=realtime"], {"network.comm.delay.value": [0, 0.004], "algorithm.id": [1, 2]}, 2)


def _assert_row_is_its_summary(row: dict[str, Any], summ: dict[str, Any]) -> None:
    net, rt = summ["network"], summ["realtime"]
    assert row["run_mode"] == net["mode"] == "realtime" and row["engine"] == "networked"
    for c in ("messages_sent", "messages_received", "messages_dropped"):
        assert row[f"net.{c}"] == net[c]
    assert row["net.latency_s.p50"] == net["latency_s"]["p50"] and row["net.latency_s.p99"] == net["latency_s"]["p99"]
    assert row["realtime.data_age_s.p50"] == rt["data_age_s"]["p50"]
    assert row["realtime.data_age_s.p99"] == rt["data_age_s"]["p99"]
    assert row["realtime.deadline_miss_fraction"] == rt["deadline_miss_fraction"]
    assert row["realtime.steps"] == rt["steps"] and row["realtime.deadline_misses"] == rt["deadline_misses"]
    assert row["degraded"] is bool(summ["degraded"])
    if row["degraded"]:  # why, in the run's own words
        assert row["degraded_why"] and all(w in summ["warnings"] for w in row["degraded_why"])
    else:
        assert row["degraded_why"] is None
    for m in COMPARED:
        assert row[m] == summ["metrics"][m]
    assert row["converged"] is None and row["twin_max_abs_diff"] is None  # measured: neither checked nor "equal"


@pytest.mark.multiprocess
@pytest.mark.slow  # 8 realtime runs of 5 processes each, one after the other: 33-57 s on 2 loaded cores
def test_a_realtime_sweep_is_measured_and_reported_beside_its_in_process_twin(tmp_path, capsys, no_process_left_behind):
    scn = _team(tmp_path)
    out = tmp_path / "rt"
    code = main(["sweep", str(scn), *SETS, *GRID, "--networked", "--out", str(out)])
    err = capsys.readouterr().err
    rows = read_results(out)
    assert read_errors(out) == {} and len(rows) == 8, err
    plan = _plan(scn)
    by_key = {(c.cell, c.rep): c for c in plan.cells}
    for r in rows:
        summ = json.loads((out / "cells" / cell_folder(by_key[(r["cell"], r["rep"])]) / "summary.json").read_text())
        _assert_row_is_its_summary(r, summ)
    bad = [r for r in rows if r["degraded"] or not r["complete"]]
    assert code == (1 if bad else 0), err  # a degraded run is said, and the sweep's exit code says it too
    assert ("DEGRADED" in err) is bool(bad)
    # its own runs are not step-checked, and that is said: the suite skips the twin's check (HETDAT_STEP_CHECK=0)
    assert read_check(out)["how"] == "skipped" and read_check(out)["why"] == REALTIME_WHY
    assert "realtime: measured, not step-checked" in err
    assert read_check(out / TWIN_DIR)["how"] == "skipped"

    # the twin: every run of the grid in the engine, each equal to `hetdat sim` of its cell
    twins = {(r["cell"], r["rep"]): r for r in read_results(out / TWIN_DIR)}
    assert sorted(twins) == sorted((r["cell"], r["rep"]) for r in rows)
    for key, t in twins.items():
        cell = by_key[key]
        sim_out = tmp_path / "sim" / cell_folder(cell)
        assert main(["sim", str(scn), *sum((["--set", s] for s in cell.overrides), []), "--out", str(sim_out),
                     "--no-figure"]) == 0  # fmt: skip
        summ = json.loads((sim_out / "summary.json").read_text())
        assert t["engine"] == "in-process" and t["seed"] == cell.seed
        for m in COMPARED:
            assert t[m] == summ["metrics"][m]

    # the report: every realtime cell with its difference to its twin and the interval over the two seeds
    write_report([out])
    md = (out / "report.md").read_text()
    block = json.loads((out / "report.json").read_text())["realtime"]
    assert len(block["cells"]) == 4 and block["why_not_step_checked"] == REALTIME_WHY
    rt = {(r["network.comm.delay.value"], r["algorithm.id"]): [] for r in rows}
    for r in rows:
        rt[(r["network.comm.delay.value"], r["algorithm.id"])].append(r)
    section = md.split(f"## {TITLE}")[1].split("\n## ")[0]
    for c in block["cells"]:
        delay = 0.004 if "comm delay 4 ms" in c["label"] else 0
        alg = 1 if "Algorithm 1" in c["label"] else 2
        seeds = sorted(rt[(delay, alg)], key=lambda r: r["seed"])
        diffs = [r[TRACK] - twins[(r["cell"], r["rep"])][TRACK] for r in seeds]
        mean, half = mean_ci(diffs)
        got = c["metrics"][TRACK]["difference"]
        assert got["mean"] == pytest.approx(mean, rel=1e-12) and got["ci95"] == pytest.approx(half, rel=1e-12)
        (row,) = [ln for ln in section.splitlines() if ln.startswith(f"| {c['label']} |")]
        assert f"| {fmt(mean)} +- {fmt(half)} |" in row and len(c["seeds"]) == 2  # the difference and its interval
    assert section.count("[measured, not step-checked]") == 4
    # nothing checked, nothing said converged; the realtime line and the skipped check come first
    claims = [m.start() for m in re.finditer(r"(?<!NOT )converged in dt(?! \|)", md)]  # a column's name is no claim
    assert claims == [], [md[i - 80 : i + 40] for i in claims]
    findings = md.split("## Findings")[1]
    assert findings.index("The step check was skipped") < findings.index("Realtime processes against the model")
    abstract = md.split("## Abstract")[1].split("## The sweeps")[0]
    assert "Realtime processes against the model (4 cells; measured, not step-checked)" in abstract
    if bad:
        assert "realtime cells degraded**" in abstract and section.lstrip().startswith("- **")


def _fake_launch(degrade: set[int], refuse: set[int]):
    """A launch that runs the engine instead of processes and writes a realtime summary: degraded or refused cells."""
    from sim.engine.batch import simulate
    from sim.results.outputs import write_outputs
    from sim.results.summary import summary
    from sim.scenario.fields import ScenarioError
    from sim.scenario.model import load

    calls: list[int] = []

    def launch(scenario, overrides, out, **_: Any) -> dict[str, Any]:
        n = len(calls)
        calls.append(n)
        if n in refuse:
            raise ScenarioError("realtime: 500 Hz for 4 agents is beyond this machine's measured capacity (test)")
        scn = load(scenario, list(overrides))
        res = simulate(scn)
        why = "realtime: 40 % of step deadlines missed (test): the result is degraded"
        extra = {
            "network": {"mode": "realtime", "messages_sent": 100 + n, "messages_received": 90, "messages_dropped": n,
                        "latency_s": {"p50": 0.001 * (n + 1), "p99": 0.01, "max": 0.02}},
            "realtime": {"steps": 800, "deadline_misses": 8 * n, "deadline_miss_fraction": n / 100,
                         "data_age_s": {"p50": 0.002, "p99": 0.02, "max": 0.03}},
            "degraded": n in degrade,
        }  # fmt: skip
        summ = summary(scn, res, extra)
        if n in degrade:
            summ["warnings"] = [*summ["warnings"], why]
        write_outputs(Path(out), scn, res, summ, figure=False)
        return summ

    return launch


def test_a_degraded_cell_is_said_first_and_a_refused_run_is_the_cells_error_not_a_crash(tmp_path, capsys, monkeypatch):
    import sim.net.launch as launch_mod

    monkeypatch.setattr(launch_mod, "launch", _fake_launch(degrade={2}, refuse={5}))
    scn = _team(tmp_path)
    out = tmp_path / "rt"
    assert main(["sweep", str(scn), *SETS, *GRID, "--networked", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    rows = read_results(out)
    refused = read_errors(out)
    assert len(rows) == 7 and len(refused) == 1  # the refused run has no row: the next call runs it again
    (only,) = refused.values()
    assert "measured capacity" in only["error"] and "REFUSED before they started: 1 realtime runs" in err
    assert "HETDAT_REALTIME_CAPACITY_HZ" in err  # the sweep's --force starts over: the way to admit is named
    assert "DEGRADED: 1 of 7 realtime runs" in err
    (deg,) = [r for r in rows if r["degraded"]]
    assert deg["degraded_why"] == ["realtime: 40 % of step deadlines missed (test): the result is degraded"]

    write_report([out])
    md = (out / "report.md").read_text()
    section = md.split(f"## {TITLE}")[1].split("\n## ")[0]
    lines = [ln for ln in section.splitlines() if ln.strip()]
    assert lines[0].startswith("- **1 realtime runs were refused before they started**")
    assert lines[1].startswith("- **1 of 4 realtime cells degraded**") and "40 % of step deadlines" in lines[1]
    table = [ln for ln in lines if ln.startswith("| ") and "**yes**" in ln]
    rule = next(i for i, ln in enumerate(lines) if ln.startswith("|---"))
    assert len(table) == 1 and lines.index(table[0]) == rule + 1  # the degraded cell first in the table too
    abstract = md.split("## Abstract")[1].split("## The sweeps")[0]
    assert "**1 of 4 realtime cells degraded**; **1 realtime runs refused before they started**" in abstract
    # the twin of a cell with one engine run per seed is the engine: the difference there is 0 exactly
    block = json.loads((out / "report.json").read_text())["realtime"]
    for c in block["cells"]:
        d = c["metrics"][TRACK]["difference"]
        assert d["mean"] == 0.0 and (d["ci95"] in (0.0, None))

    # the same command runs the refused run again, and only it
    monkeypatch.setattr(launch_mod, "launch", _fake_launch(degrade=set(), refuse=set()))
    assert main(["sweep", str(scn), *SETS, *GRID, "--networked", "--out", str(out)]) == 1  # one run still degraded
    assert len(read_results(out)) == 8 and read_errors(out) == {}
