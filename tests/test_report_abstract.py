"""The report answers the study's question first: the abstract, the envelope crossover checked as itself, the
figures' crossover marks and readable delay axis, one trade-off map per adaptation law, and the seeds sentence."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim.cli import main
from sim.study.check import ENV
from sim.study.crossover import Crossing, Found
from sim.study.dataset import read_sweep
from sim.study.report.abstract import MAX_LINES
from sim.study.report.crossings import crossing_text
from sim.study.report.draw import delay_axis, line_figure
from sim.study.report.write import write_report
from tests.checked import exit_owed

ARM = Path(__file__).resolve().parent / "data" / "arm-team.toml"
DELAY = "network.comm.delay.value"
# Short runs of the arm team at a step Algorithm 1 runs at (it diverges at 5e-4 and 1e-3).
SHORT = ("run.T=4", "run.tail_from=2", "run.dt=2.5e-4")


def _sweep(out: Path, grid: list[str], *extra: str, sets: tuple[str, ...] = SHORT) -> int:
    argv = ["sweep", str(ARM), "--out", str(out), "--jobs", "1", *extra]
    argv += [x for s in sets for x in ("--set", s)]
    return main(argv + [x for g in grid for x in ("--grid", g)])


def _abstract(text: str) -> list[str]:
    block = text.split("## Abstract", 1)[1].split("\n## ", 1)[0]
    return [ln for ln in block.splitlines()[1:] if ln.strip()]


@pytest.fixture(scope="module")
def layer_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Both algorithms along the delay at two layers, checked by default: its envelopes cross (about 1.4 ms)."""
    out = tmp_path_factory.mktemp("abstract") / "sw"
    mp = pytest.MonkeyPatch()
    mp.delenv(ENV, raising=False)
    try:
        grid = ["algorithm.id=1,2", f"{DELAY}=0,0.002,0.005,0.01", "algorithm.layer_s=0.0003125,0.000625"]
        assert _sweep(out, grid) == exit_owed(out)
    finally:
        mp.undo()
    return out


def test_the_envelope_crossover_is_checked_as_itself(layer_sweep: Path) -> None:
    check = json.loads((layer_sweep / "check.json").read_text())
    (env,) = check["envelope_crossovers"]
    assert env["key"] == DELAY and env["held"] == {}
    assert len(env["values"]) >= 2 and env["values"][0] is not None  # recomputed at dt/2 (dt/4)
    # the tunings best at dt, per cell it was checked on: Algorithm 2 at the narrow layer at delay 0
    assert env["tunings"][0]["2"] == {"algorithm.layer_s": 0.0003125}
    assert len(env["tunings"]) == len(env["cells_checked"])
    report = write_report([layer_sweep]).read_text()
    facts = [ln for ln in report.splitlines() if ln.startswith("- Along comm delay, at their best")]
    assert len(facts) == 2 and len(set(facts)) == 1  # in the findings and in its section, alike
    fact = facts[0]
    assert "not checked in dt" not in fact
    mark = "[converged in dt as a crossover" if env["converged"] else "[crossover NOT converged in dt"
    assert f"At their best: {mark}" in fact and "recomputed at each step on the tunings that were best at dt" in fact


def test_the_abstract_answers_first_with_both_crossovers_marked(layer_sweep: Path) -> None:
    report = write_report([layer_sweep])
    text = report.read_text()
    assert text.index("## Abstract") < text.index("## The sweeps") < text.index("## Findings")
    lines = _abstract(text)
    assert 1 <= len(lines) <= MAX_LINES
    assert lines[0].startswith("- What broke: Algorithm 1 diverged in 0 of")
    (dflt,) = [ln for ln in lines if ln.startswith("- Along comm delay at the default tuning (layer 0.625 ms)")]
    (env,) = [ln for ln in lines if ln.startswith("- At each algorithm's best tuning")]
    check = json.loads((layer_sweep / "check.json").read_text())
    for line, c in ((dflt, check["crossovers"][0]), (env, check["envelope_crossovers"][0])):
        assert "Algorithm 2 is lower below" in line and "(one seed: no interval)" in line
        mark = "[converged in dt: " if c["converged"] else "[NOT converged in dt: "
        assert mark in line and " at dt/2" in line  # its values at each step
    ideal = next(ln for ln in lines if ln.startswith("- Ideal channels (comm delay 0 ms; default tuning)"))
    assert "Algorithm 1 " in ideal and "Algorithm 2 " in ideal and "at dt/2" in ideal
    # what it cannot state, said
    assert any("no comm loss swept" in ln and "no sensing noise or hold swept" in ln for ln in lines)
    block = json.loads((layer_sweep / "report.json").read_text())["abstract"]
    assert block["lines"] == [ln[2:] for ln in lines] and block["envelope"][0]["envelope"]["crosses"]


def test_a_sweep_with_one_algorithm_says_what_it_cannot_state(tmp_path: Path) -> None:
    assert _sweep(tmp_path / "one", ["algorithm.id=2", f"{DELAY}=0,0.005"], "--no-check",
                  sets=("run.T=1", "run.tail_from=0.5", "run.dt=2.5e-4")) == 0  # fmt: skip
    lines = _abstract(write_report([tmp_path / "one"]).read_text())
    assert len(lines) <= MAX_LINES
    assert any("only Algorithm 2 in the data: no comparison, no crossover" in ln for ln in lines)
    assert not any("crossover" in ln and "Along" in ln for ln in lines)
    assert any("Algorithm 2 " in ln and "[not checked]" in ln for ln in lines)  # --no-check: said per number


def test_the_delay_figure_marks_each_crossover(layer_sweep: Path, tmp_path: Path) -> None:
    sw = read_sweep(layer_sweep)
    sec = line_figure(sw, DELAY, tmp_path, "d.png")
    what = {m["what"]: m for m in sec.marks}
    assert set(what) == {"crossover", "envelope crossover (each at its best)"}
    check = json.loads((layer_sweep / "check.json").read_text())
    assert what["crossover"]["value"] == pytest.approx(check["crossovers"][0]["values"][0])
    assert what["crossover"]["x"] == pytest.approx(1e3 * what["crossover"]["value"])  # drawn in ms
    assert "Marked (dashed line): the crossover at" in sec.text


def test_the_delay_axis_is_readable_from_0_to_the_largest_delay() -> None:
    from sim.study import figures

    fig, (ax,) = figures.new_figure(5, 3)
    xs = [0.0, 0.5, 1.0, 1.5, 2.0, 5.0, 20.0]
    got = delay_axis(ax, xs)
    assert got == {"scale": "symlog", "linthresh": 2.0}
    pos = ax.transData.transform([(x, 1.0) for x in xs])[:, 0]
    steps = [b - a for a, b in zip(pos[:5], pos[1:5], strict=False)]
    assert max(steps) - min(steps) < 1e-6 * max(steps) and min(steps) > 10  # 0 to 2 ms evenly, pixels apart
    assert ax.get_xlim()[0] < 0 < 20 < ax.get_xlim()[1]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["0", "0.5", "1", "1.5", "2", "5", "20"]
    fig2, (ax2,) = figures.new_figure(5, 3)
    assert delay_axis(ax2, [0.0, 2.0, 5.0, 10.0]) == {"scale": "linear"}


def test_one_trade_off_map_per_adaptation_law(tmp_path: Path) -> None:
    grid = ["algorithm.id=1,2", f"{DELAY}=0,0.005", "network.sensing.noise.std=0,0.01",
            "algorithm.adaptation=gradient,sigma"]  # fmt: skip
    assert _sweep(tmp_path / "m", grid, "--no-check", sets=("run.T=1", "run.tail_from=0.5", "run.dt=2.5e-4")) == 0
    text = write_report([tmp_path / "m"]).read_text()
    assert "## The trade-off map (gradient adaptation)" in text and "## The trade-off map (sigma adaptation)" in text
    assert "](tradeoff_map.png)" in text and "](tradeoff_map_sigma.png)" in text
    assert (tmp_path / "m" / "tradeoff_map_sigma.png").exists()
    assert "This map shows the **sigma** adaptation law" in text
    findings = text.split("## Findings", 1)[1].split("\n## ", 1)[0]
    assert "Trade-off map, adaptation law gradient:" in findings and "Trade-off map, adaptation law sigma:" in findings
    # each law's map counts its own law's runs: the sigma map's headline differs only where its runs do
    block = json.loads((tmp_path / "m" / "report.json").read_text())
    assert all("adaptation" in m for m in block["comm_maps"])


def test_the_seeds_sentence_says_only_what_is_true() -> None:
    zero = {"x": 0.0, "e1": 1.0, "e1_ci95": 0.0, "e2": 0.5, "e2_ci95": 0.0}
    one = {"x": 1.0, "e1": 1.0, "e1_ci95": 0.0, "e2": 1.5, "e2_ci95": 0.0}
    r = Crossing(True, 0.5, 0.5, 0.5, 2, 1)
    text = crossing_text(Found(DELAY, {}, (0.0, 1.0), r, [zero, one]))
    assert "seeds agree" not in text and "every seed gives the same errors: no spread to bound it" in text
    tight = [{**zero, "e1_ci95": 1e-9}, one]
    text = crossing_text(Found(DELAY, {}, (0.0, 1.0), r, tight))
    assert "seeds agree" not in text and "more tightly than the digits shown" in text
    alone = Crossing(True, 0.5, None, None, 2, 1, note="one seed: no interval")
    assert "(one seed: no interval)" in crossing_text(Found(DELAY, {}, (0.0, 1.0), alone, [zero, one]))


def test_the_report_states_the_step_choice_and_the_check(layer_sweep: Path, tmp_path: Path) -> None:
    import shutil

    dest = tmp_path / "sw"
    shutil.copytree(layer_sweep, dest)
    manifest = json.loads((dest / "sweep.json").read_text())
    manifest["dt_choice"] = {"chosen": 0.00025, "converged": True, "why": "1 crossover(s) within tolerance"}
    (dest / "sweep.json").write_text(json.dumps(manifest))
    text = write_report([dest]).read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith(f"- `{dest}`:"))
    assert 'dt = 0.00025 s chosen by `run.dt = "auto"` (its crossovers converged' in line
    assert "step check: each crossover's runs" in line


def test_a_diverged_algorithm_is_said_first_and_names_no_winner(tmp_path: Path) -> None:
    # Algorithm 1 of the arm team diverges at dt = 5e-4 (the arm's velocity loop)
    assert _sweep(tmp_path / "d", ["algorithm.id=1,2", f"{DELAY}=0,0.005"], "--no-check",
                  sets=("run.T=1", "run.tail_from=0.5", "run.dt=5e-4")) == 0  # fmt: skip
    lines = _abstract(write_report([tmp_path / "d"]).read_text())
    assert lines[0].startswith("- The step check was skipped")
    assert lines[1].startswith("- What broke: **Algorithm 1 diverged in 2 of 2 cells** (at every value swept)")
    (delay,) = [ln for ln in lines if ln.startswith("- Along comm delay")]
    assert "**Algorithm 1 diverged in every cell** along it: no crossover and no winner" in delay
    assert "lower throughout" not in delay


def test_a_merged_folders_crossover_keeps_its_own_check(layer_sweep: Path, tmp_path: Path) -> None:
    # a folder at the default layer (checked), merged with one that sweeps another layer: the merged data set holds
    # the layer as a key, the folder's check does not; the crossover at the default layer is still its own check's
    mp = pytest.MonkeyPatch()
    mp.delenv(ENV, raising=False)
    try:
        assert _sweep(tmp_path / "a", ["algorithm.id=1,2", f"{DELAY}=0,0.002,0.005,0.01"]) == exit_owed(tmp_path / "a")
    finally:
        mp.undo()
    assert _sweep(tmp_path / "b", ["algorithm.id=1,2", f"{DELAY}=0,0.002,0.005,0.01", "algorithm.layer_s=0.00125"],
                  "--no-check") == 0  # fmt: skip
    check = json.loads((tmp_path / "a" / "check.json").read_text())
    (c,) = check["crossovers"]
    assert c["held"] == {}
    text = write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "rep").read_text()
    (line,) = [ln for ln in _abstract(text) if ln.startswith("- Along comm delay at the default tuning")]
    assert "not checked" not in line and f"{c['values'][0] * 1e3:.3g} ms at dt" in line
