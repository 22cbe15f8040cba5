"""``hetdat sweep``'s step check: each crossover's own runs and a stated sample rerun; a crossover checked as itself."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from sim.cli import main
from sim.study.check import ENV, SAMPLE_CAP, SAMPLE_FRACTION, moved_beyond
from sim.study.dataset import read_sweep
from sim.study.report.write import write_report
from tests.checked import exit_owed

ARM = Path(__file__).resolve().parent / "data" / "arm-team.toml"
DELAY = "network.comm.delay.value"
# Short runs of the arm team at a step Algorithm 1 runs at (it diverges at 5e-4 and 1e-3).
SHORT = ("run.T=4", "run.tail_from=2", "run.dt=2.5e-4")


def _sweep(out: Path, grid: list[str], sets: tuple[str, ...] = SHORT, *extra: str) -> int:
    argv = ["sweep", str(ARM), "--out", str(out), "--jobs", "1", *extra]
    argv += [x for s in sets for x in ("--set", s)]
    return main(argv + [x for g in grid for x in ("--grid", g)])


def _findings(report: Path) -> list[str]:
    text = report.read_text()
    block = text.split("## Findings\n\n", 1)[1].split("\n\n## ", 1)[0]
    return [ln[2:] for ln in block.splitlines() if ln.startswith("- ")]


@pytest.fixture(scope="module")
def delay_sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A comm-delay sweep of the arm team, two seeds, checked by default (the suite's switch unset)."""
    out = tmp_path_factory.mktemp("check") / "sw"
    mp = pytest.MonkeyPatch()
    mp.delenv(ENV, raising=False)
    import io
    from contextlib import redirect_stderr

    err = io.StringIO()
    try:
        with redirect_stderr(err):
            code = _sweep(out, ["algorithm.id=1,2", f"{DELAY}=0,0.005,0.01,0.02"], SHORT, "--repeat", "2")
            assert code == exit_owed(out)
    finally:
        mp.undo()
    return out, err.getvalue()


def test_the_default_check_reruns_exactly_the_crossovers_cells_and_the_stated_sample(delay_sweep) -> None:
    out, err = delay_sweep
    check = json.loads((out / "check.json").read_text())
    (cx,) = check["crossovers"]
    assert cx["key"] == DELAY and cx["bracket"] == [0, 0.005]  # Algorithm 2 is lower at 0 and above at 5 ms
    rows = read_sweep(out).rows
    checked = {(r["algorithm"], r[DELAY], r["seed"]) for r in rows if r["converged"] is not None}
    # the bracket: Algorithm 1's run (it does not read the delay: one run per seed, in every row), Algorithm 2 at
    # both bracketing delays, every seed
    bracket = {(1, d, s) for d in (0, 0.005, 0.01, 0.02) for s in (0, 1)} | {(2, d, s) for d in (0, 0.005)
                                                                              for s in (0, 1)}  # fmt: skip
    assert bracket <= checked
    rest = sorted((2, d, s) for d in (0.01, 0.02) for s in (0, 1))  # the other distinct runs, in plan order
    sample = checked - bracket
    drawn = min(SAMPLE_CAP, math.ceil(SAMPLE_FRACTION * len(rest)))
    assert check["sample"]["drawn"] == drawn == 1 and check["sample"]["of"] == 4 and len(sample) == drawn
    # seeded by run.seed: the same draw as random.Random(0) over the rest in the order of the plan's cells
    by_cell = sorted(rest, key=lambda r: (r[1], r[2]))
    assert sample == {by_cell[i] for i in random.Random(0).sample(range(4), 1)}
    assert "step check:" in err and "distinct runs rerun at dt/2" in err and "s, +" in err  # its extra cost


def test_a_crossover_that_moves_beyond_its_tolerance_is_not_converged_with_its_values(delay_sweep, tmp_path) -> None:
    out, _ = delay_sweep
    (cx,) = json.loads((out / "check.json").read_text())["crossovers"]
    assert len(cx["values"]) == 3 and cx["dt"] == [2.5e-4, 1.25e-4, 6.25e-5]  # it moved, so dt/4 was run too
    v1, v2, _ = cx["values"]
    assert moved_beyond(v1, v2, 0.02, 0.05) and cx["converged"] is False
    assert cx["trend"]["direction"] in ("rises", "falls", "mixed")
    first = _findings(write_report([out], tmp_path / "r"))[0]
    assert first.startswith("Along comm delay: Algorithm 2's tail tracking error crosses at")
    assert "[crossover NOT converged in dt: moves" in first
    assert "at dt, " in first and " at dt/2, " in first and " at dt/4 (dt = 0.00025 s)" in first
    # the estimate is given only where first order, and said to be missing otherwise
    assert ("Richardson estimate" in first) is cx["trend"]["first_order"] or "no Richardson estimate" in first
    assert "where checked" not in (tmp_path / "r" / "report.md").read_text()


def test_the_crossover_rule_is_its_value_not_its_runs() -> None:
    assert not moved_beyond(2.0e-3, 2.05e-3, 0.02, 0.05)  # 2.4 %: within 5 %
    assert moved_beyond(1.64e-3, 2.46e-3, 0.02, 0.05)
    assert not moved_beyond(0.0, 1e-6, 0.02, 0.05)  # near 0 it is judged against the range swept, not itself


def test_a_diverged_algorithm_is_said_in_the_first_finding(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV, raising=False)
    out = tmp_path / "sw"
    # at dt = 5e-4 Algorithm 1 diverges on the arm team at t = 0.1 s
    assert _sweep(out, ["algorithm.id=1,2", f"{DELAY}=0,0.005,0.01"], ("run.T=1", "run.tail_from=0.5",
                  "run.dt=5e-4")) == 0  # fmt: skip
    findings = _findings(write_report([out], tmp_path / "r"))
    assert findings[0].startswith("Along comm delay: Algorithm 1 diverged in 3 of 3 cells: no crossover can be stated")
    assert not any("lower throughout" in f for f in findings)


def test_the_asymmetric_mark_comes_from_its_own_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ENV, "0")
    out = tmp_path / "sw"
    one_way = '[{from=3,to=4,channel="comm",loss={p=0.8}}]'
    grid = ["algorithm.id=2", f"network.links=[],{one_way}", f"{DELAY}=0,0.005"]
    assert _sweep(out, grid, ("run.T=1", "run.tail_from=0.5", "run.dt=2.5e-4")) == exit_owed(out)
    assert json.loads((out / "check.json").read_text())["how"] == "skipped"

    def report_with(converged: dict[float, bool | None]) -> list[str]:
        obj = json.loads((out / "results.json").read_text())
        cols = obj["columns"]
        for row in obj["data"]:
            row[cols.index("converged")] = converged[row[cols.index(DELAY)]]
        (out / "results.json").write_text(json.dumps(obj))
        return _findings(write_report([out], tmp_path / "r"))

    # the finding compares the runs at the first delay (0): the checked runs at 5 ms say nothing of it
    findings = report_with({0: None, 0.005: True})
    assert findings[0].startswith(f"The step check was skipped ({ENV}=0 in the environment)")
    (asym,) = [f for f in findings if "when one direction loses 0.8" in f]
    assert "[not checked in dt: none of the 2 runs this is drawn from" in asym
    (asym,) = [f for f in report_with({0: False, 0.005: True}) if "when one direction loses 0.8" in f]
    assert "[NOT converged in dt: 2 of 2 checked runs" in asym
