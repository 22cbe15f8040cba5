"""``run.dt = "auto"`` in ``hetdat sweep``, and every stated finding's runs checked by default."""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stderr
from pathlib import Path

import pytest

from sim.cli import main
from sim.results.convergence import TAIL_METRICS
from sim.scenario.runconfig import AUTO_LEVELS, AUTO_START
from sim.study.check import ENV
from sim.study.crossover import crossovers
from sim.study.dataset import read_sweep
from sim.study.noisy import judge_seeds, within_interval
from sim.study.report.write import write_report

ARM = Path(__file__).resolve().parent / "data" / "arm-team.toml"
DELAY = "network.comm.delay.value"
DELAYS = f"{DELAY}=0,0.002,0.005,0.01"
# T shortened: at 4 s (tail from 2 s) the comm-delay crossover exists (about 2.3 ms) and moves with dt
SHORT = ("run.T=4", "run.tail_from=2")


def _sweep(out: Path, grid: list[str], sets: tuple[str, ...], *extra: str) -> tuple[int, str]:
    argv = ["sweep", str(ARM), "--out", str(out), "--jobs", "1", *extra]
    argv += [x for s in sets for x in ("--set", s)] + [x for g in grid for x in ("--grid", g)]
    err = io.StringIO()
    with redirect_stderr(err):
        code = main(argv)
    return code, err.getvalue()


def _crossover(out: Path) -> float:
    (f,) = crossovers(read_sweep(out))
    assert f.result.crosses and f.result.value is not None
    return f.result.value


def _findings(report: Path) -> list[str]:
    block = report.read_text().split("## Findings\n\n", 1)[1].split("\n\n## ", 1)[0]
    return [ln[2:] for ln in block.splitlines() if ln.startswith("- ")]


def test_an_auto_sweeps_crossover_is_within_10_percent_of_the_one_at_an_eighth_of_its_step(tmp_path: Path) -> None:
    # HETDAT_STEP_CHECK=0 (the suite's) does not skip it: choosing the step is the check
    out = tmp_path / "auto"
    code, err = _sweep(out, ["algorithm.id=1,2", DELAYS], (*SHORT, "run.dt=auto"))
    assert code == 0, err
    block = json.loads((out / "check.json").read_text())["dt_choice"]
    assert json.loads((out / "sweep.json").read_text())["dt_choice"] == block
    dt = block["chosen"]
    assert dt in [AUTO_START / 2**k for k in range(AUTO_LEVELS)]
    assert read_sweep(out).manifest["run"]["dt"] == dt  # every run at the chosen step
    # the choice cells: each algorithm at the smallest and largest delay, first seed
    assert sorted(block["cells"]) == sorted(f"algorithm.id={a} {DELAY}={d} seed=0" for a in (1, 2) for d in (0, 0.01))
    first = block["comparisons"][-1]
    assert first["agree"] and first["dt"][0] == block["first_choice"]
    assert all(not c["agree"] for c in block["comparisons"][:-1])  # the larger steps disagreed with their halves
    # refined while the crossover moved by more than the tolerance between dt and dt/2, then it held
    refs = block["refinements"]
    assert refs[0]["dt"] == block["first_choice"] and refs[-1]["dt"] == dt and block["converged"] is True
    assert all(any(c["converged"] is not True for c in r["crossovers"]) for r in refs[:-1])
    assert all(c["converged"] is True for c in refs[-1]["crossovers"])
    got = _crossover(out)
    assert got == pytest.approx(refs[-1]["crossovers"][0]["values"][0])  # the reported one is the check's at dt
    assert "rerunning the whole sweep" in err or len(refs) == 1
    # the same sweep at dt/8 of the chosen step, the step given as a number
    ref = tmp_path / "ref"
    code, err = _sweep(ref, ["algorithm.id=1,2", DELAYS], (*SHORT, f"run.dt={dt / 8!r}"), "--no-check")
    assert code == 0, err
    fine = _crossover(ref)
    assert abs(got - fine) <= 0.1 * fine, (got, fine, block)


def test_an_auto_sweep_with_no_step_that_passes_exits_1_with_each_step(tmp_path: Path) -> None:
    out = tmp_path / "none"
    code, err = _sweep(out, ["algorithm.id=2", f"{DELAY}=0,0.005"],
                       ("run.T=0.2", "run.tail_from=0.1", "run.dt=auto", "run.converge_tolerance=1e-12"))  # fmt: skip
    assert code == 1
    assert 'run.dt = "auto": NO step passed' in err and "There is no result" in err
    block = json.loads((out / "dt_choice.json").read_text())
    assert [t["dt"] for t in block["tried"]] == [AUTO_START / 2**k for k in range(AUTO_LEVELS + 1)]
    assert block["chosen"] is None and not (out / "results.json").exists()
    assert "tracking_error_max_tail" in err  # each step's metrics are printed


def test_a_numeric_step_stays_and_every_findings_runs_are_checked(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv(ENV, raising=False)
    out = tmp_path / "sw"
    one_way = '[{from=3,to=4,channel="comm",loss={p=0.8}}]'
    grid = ["algorithm.id=1,2", f"network.links=[],{one_way}", "network.sensing.noise.std=0,0.02", f"{DELAY}=0,0.005"]
    code, err = _sweep(out, grid, ("run.T=1", "run.tail_from=0.5", "run.dt=2.5e-4"))
    assert code == 0, err
    check = json.loads((out / "check.json").read_text())
    assert "dt_choice" not in check and read_sweep(out).manifest["run"]["dt"] == 2.5e-4
    assert set(check["finding_runs"]) == {"asymmetric-loss drift", "trade-off map headline"}
    assert "of the asymmetric-loss drift" in err and "of the trade-off map headline" in err  # and the cost line
    rows = read_sweep(out).rows
    # the asymmetric drift's two cells (Algorithm 2, the first delay and noise): both links values, checked
    asym = [r for r in rows if r["algorithm"] == 2 and r[DELAY] == 0 and r["network.sensing.noise.std"] == 0]
    assert len(asym) == 2 and all(r["converged"] is not None for r in asym)
    findings = _findings(write_report([out], tmp_path / "r"))
    (a,) = [f for f in findings if "when one direction loses 0.8" in f]
    assert "not checked" not in a
    (m,) = [f for f in findings if "(sensing, comm) pairs" in f]
    assert "not checked" not in m
    assert not math.isnan(check["cost"]["wall_s"])


def _seeds(values: list[float]) -> list[dict]:
    return [{m: v for m in TAIL_METRICS} | {"diverged": False} for v in values]


def test_a_noisy_cells_change_is_judged_on_its_seeds_means_and_their_interval() -> None:
    tol = 0.05
    # the means move 10 % (beyond the tolerance), but the seeds spread far wider: within the difference's interval
    wide = judge_seeds([1e-3, 5e-4], [_seeds([0.5, 1.5, 1.0]), _seeds([0.6, 1.7, 1.0])], 1.0, tol)
    k = "tracking_error_max_tail"
    assert wide["converged"] and wide["relative_change"][k][0] > tol
    assert wide["by_seeds"][k]["decided_by"] == ["interval"]
    # the same 10 % move with seeds that agree closely: beyond both, not converged
    tight = judge_seeds([1e-3, 5e-4], [_seeds([0.99, 1.0, 1.01]), _seeds([1.09, 1.1, 1.11])], 1.0, tol)
    assert not tight["converged"] and tight["by_seeds"][k]["difference_half_width"][0] < 0.1
    # one seed: no interval, the tolerance alone
    one = judge_seeds([1e-3, 5e-4], [_seeds([0.5]), _seeds([0.6])], 1.0, tol)
    assert not one["converged"] and one["by_seeds"][k]["difference_half_width"] == [None]
    assert judge_seeds([1e-3, 5e-4], [_seeds([1.0]), _seeds([1.01])], 1.0, tol)["converged"]
    # a crossover within its own interval has not moved
    assert within_interval(2.1e-3, (1.8e-3, 2.4e-3)) and not within_interval(2.5e-3, (1.8e-3, 2.4e-3))
    assert not within_interval(2.1e-3, (None, None))


def test_a_sweep_with_per_step_loss_judges_its_noisy_runs_on_the_seeds(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv(ENV, raising=False)
    out = tmp_path / "noisy"
    # a loss per message on a channel that carries one every step: dt/2 draws another realization (Algorithm 2)
    sets = ("run.T=1", "run.tail_from=0.5", "run.dt=2.5e-4", "network.comm.loss.p=0.3")
    code, err = _sweep(out, ["algorithm.id=1,2", f"{DELAY}=0,0.005,0.01"], sets, "--repeat", "3")
    assert code == 0, err
    check = json.loads((out / "check.json").read_text())
    assert "mean over the seeds" in check["noisy"]["rule"] and check["noisy"]["runs_judged_on_seeds"] >= 3
    runs = list(check["runs"].values())
    noisy = [r for r in runs if r.get("by")]
    # every seed of a noisy cell was rerun, and all are judged together: one verdict per cell
    cells = {r["cell"] for r in noisy}
    assert all(sum(r["cell"] == c for r in noisy) == 3 for c in cells)
    assert all(len({r["converged"] for r in noisy if r["cell"] == c}) == 1 for c in cells)
    rows = {(r["cell"], r["rep"]): r for r in read_sweep(out).rows}
    assert all(rows[(r["cell"], r["rep"])]["algorithm"] == 2 for r in noisy)  # Algorithm 1 reads no lossy channel
    assert all(r.get("by") is None for r in runs if rows[(r["cell"], r["rep"])]["algorithm"] == 1)


def test_an_auto_sweep_that_reaches_the_finest_step_unconverged_says_so_first(tmp_path: Path, monkeypatch) -> None:
    import sim.study.sweep as sweep_module

    # the finest candidate moved up to the step first chosen (1.25e-4 s, k = 3, measured), where the crossover
    # still moves by more than the tolerance: the sweep stops there and states no crossover as converged
    monkeypatch.setattr(sweep_module, "AUTO_LEVELS", 4)
    out = tmp_path / "auto"
    code, err = _sweep(out, ["algorithm.id=1,2", DELAYS], (*SHORT, "run.dt=auto"))
    assert code == 1, err  # every run is there, but its crossover moves with the step: not a result to take
    block = json.loads((out / "check.json").read_text())["dt_choice"]
    assert block["first_choice"] == block["chosen"] == AUTO_START / 2**3
    assert block["converged"] is False and block["why"].startswith("NOT converged")
    assert "no crossover is stated as converged" in err
    (cx,) = json.loads((out / "check.json").read_text())["crossovers"]
    assert cx["converged"] is False
    first = _findings(write_report([out], tmp_path / "r"))[0]
    assert "[crossover NOT converged in dt" in first


def test_an_auto_sweep_starts_its_folder_over_and_refuses_another_sweeps(tmp_path: Path) -> None:
    out = tmp_path / "auto"
    sets = ("run.T=0.5", "run.tail_from=0.25", "run.dt=auto")
    grid = ["algorithm.id=2", f"{DELAY}=0,0.005"]
    assert _sweep(out, grid, sets)[0] == 0
    before = {(r["cell"], r["rep"]): r["tracking_error_max_tail"] for r in read_sweep(out).rows}
    code, err = _sweep(out, grid, sets)
    assert code == 0 and "it is started over, its step chosen again" in err
    assert {(r["cell"], r["rep"]): r["tracking_error_max_tail"] for r in read_sweep(out).rows} == before
    code, err = _sweep(out, grid, ("run.T=0.4", *sets[1:]))
    assert code == 2 and "holds another sweep" in err
