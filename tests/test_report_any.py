"""hetdat report on a team that is not the paper's: merged folders, crossovers with intervals, lossy links, JSON."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from sim.study.plan import make_plan
from sim.study.report import fmt, write_report
from sim.study.store import read_results
from sim.study.sweep import run_sweep

ROOT = Path(__file__).resolve().parent.parent
OWN = ROOT / "examples" / "study-own-team.toml"
PAPER = ROOT / "examples" / "paper.toml"
# short runs: the crossover of this team still lies inside the delays swept (about 6 ms)
SETS = ["run.T=4.0", "run.tail_from=2.0", "run.sample_dt=0.01"]
DELAY, LOSS, LINKS = "network.comm.delay.value", "network.comm.loss.p", "network.links"
LINK_23 = [{"from": 2, "to": 3, "channel": "comm", "loss": {"p": 0.9}}]


def _plain_copy(tmp: Path) -> Path:
    """The example without its [sweep] table: a scenario whose grid is all on the command line."""
    text = OWN.read_text()
    start = text.index("[sweep]")
    end = text.index("[network.sensing]")
    path = tmp / "own-plain.toml"
    path.write_text(text[:start] + text[end:])
    return path


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    base = tmp_path_factory.mktemp("own")
    # the file's grid: delay 0, 2, 5, 10 ms x loss 0, 0.2 x both algorithms, 2 seeds
    run_sweep(make_plan(OWN, SETS), base / "a", jobs=1, progress=False)
    # the same scenario, other delays, in a folder of its own (the issue's `hetdat report A B C`)
    run_sweep(make_plan(OWN, SETS, {DELAY: [0.003, 0.008]}), base / "b", jobs=1, progress=False)
    # another scenario: never merged
    paper = ["algorithm.mode=robust", "run.T=0.3", "run.tail_from=0.15", "run.sample_dt=0.01"]
    run_sweep(make_plan(PAPER, paper, {"algorithm.id": [1, 2]}), base / "paper", jobs=1, progress=False)
    plain = _plain_copy(base)
    # one lossy link, no loss key swept: the baseline is the run without the override
    run_sweep(make_plan(plain, SETS, {"algorithm.id": [2], LINKS: [[], LINK_23]}, repeat=2), base / "link",
              jobs=1, progress=False)  # fmt: skip
    return base


def _copy(folders: Path, tmp: Path, *names: str) -> list[Path]:
    out = []
    for n in names:
        shutil.copytree(folders / n, tmp / n)
        out.append(tmp / n)
    return out


def _means(rows: list[dict], alg: int, metric: str = "tracking_error_max_tail", **fixed) -> dict[float, float]:
    """Mean over seeds of ``metric`` by comm delay, for the rows of ``alg`` with the grid values ``fixed``."""
    by: dict[float, list[float]] = {}
    for r in rows:
        if r["algorithm"] == alg and all(r.get(k) == v for k, v in fixed.items()):
            by.setdefault(float(r[DELAY]), []).append(r[metric])
    return {d: float(np.mean(v)) for d, v in sorted(by.items())}


def test_folders_of_one_scenario_are_merged_and_the_report_says_which_were_not(folders, tmp_path):
    a, b, paper = _copy(folders, tmp_path, "a", "b", "paper")
    text = write_report([a, b, paper], tmp_path / "rep").read_text()
    assert f"Merged into one data set (same scenario, `--set` items and mode; they differ only in grid values " \
           f"and seeds): `{a}`, `{b}`" in text  # fmt: skip
    assert f"Not merged, and not used below: `{paper}`: its scenario and --set items differ from {a}'s." in text
    # every delay of both folders is in the delay figure's text: none dropped
    line = next(ln for ln in text.splitlines() if ln.startswith("- Algorithm 2, tail tracking error: 0 ms:"))
    assert re.findall(r"(\d+) ms:", line) == ["0", "2", "3", "5", "8", "10"]
    rows = read_results(a) + read_results(b)
    e2 = _means(rows, 2, **{LOSS: 0.0})
    assert line == "- Algorithm 2, tail tracking error: " + ", ".join(
        f"{d * 1e3:g} ms: {fmt(v)}" for d, v in e2.items()) + "."  # fmt: skip
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["merged"] == [str(a), str(b)]
    assert rep["not_merged"] == [{"folder": str(paper), "why": f"its scenario and --set items differ from {a}'s"}]


def test_the_crossover_is_interpolated_between_grid_points_and_bounded_by_the_seeds(folders, tmp_path):
    a, b = _copy(folders, tmp_path, "a", "b")
    write_report([a, b], tmp_path / "rep")
    text = (tmp_path / "rep" / "report.md").read_text()
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    rows = read_results(a) + read_results(b)
    for p in (0.0, 0.2):
        e1, e2 = _means(rows, 1, **{LOSS: p}), _means(rows, 2, **{LOSS: p})
        xs = list(e1)
        d = [e2[x] - e1[x] for x in xs]
        k = next(i for i in range(len(d) - 1) if (d[i] < 0) != (d[i + 1] < 0))
        want = xs[k] + (xs[k + 1] - xs[k]) * d[k] / (d[k] - d[k + 1])
        (got,) = [c for c in rep["crossovers"] if c["key"] == DELAY and c["held"] == {LOSS: p}]
        assert got["crosses"] and got["value"] == pytest.approx(want, rel=1e-12)
        assert xs[k] <= got["value"] <= xs[k + 1] and got["lower_first"] == 2
        assert got["low"] <= got["value"] <= got["high"] and got["range"] == [0.0, 0.01]
        assert f"| comm loss p {p:g} | crosses at {fmt(want * 1e3)} ms" in text.replace("p 0.0 ", "p 0 ")
    # the loss key: Algorithm 2 stays lower at every loss swept, and the JSON says it does not cross
    no = [c for c in rep["crossovers"] if c["key"] == LOSS]
    assert no and all(c["value"] is None and not c["crosses"] and c["range"] == [0.0, 0.2] for c in no)
    for c in rep["crossovers"]:
        assert {"held", "key", "value", "low", "high"} <= set(c)


def test_the_crossover_follows_the_rows(folders, tmp_path):
    (a,) = _copy(folders, tmp_path, "a")
    data = json.loads((a / "results.json").read_text())
    cols = data["columns"]
    alg, err = cols.index("algorithm"), cols.index("tracking_error_max_tail")
    for r in data["data"]:
        if r[alg] == 2:
            r[err] *= 0.01  # Algorithm 2 far below at every delay: no crossover left
    (a / "results.json").write_text(json.dumps(data))
    text = write_report([a], tmp_path / "rep").read_text()
    assert "| comm loss p 0.0 | does not cross in the range swept (0 ms to 10 ms) | Algorithm 2 is lower " \
           "throughout |" in text  # fmt: skip
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    (c,) = [c for c in rep["crossovers"] if c["key"] == DELAY and c["held"] == {LOSS: 0.0}]
    assert c["value"] is None and c["low"] is None and c["high"] is None and c["range"] == [0.0, 0.01]


def test_the_delay_by_loss_map_names_the_winner_at_every_pair(folders, tmp_path):
    (a,) = _copy(folders, tmp_path, "a")
    text = write_report([a], tmp_path / "rep").read_text()
    name = "map_comm_delay_value_x_comm_loss_p.png"
    assert f"]({name})" in text and (tmp_path / "rep" / name).read_bytes()[:4] == b"\x89PNG"
    rows = read_results(a)
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    (m,) = rep["comm_maps"]
    assert m["x_key"] == DELAY and m["y_key"] == LOSS
    for i, p in enumerate(m["y"]):
        e1, e2 = _means(rows, 1, **{LOSS: p}), _means(rows, 2, **{LOSS: p})
        assert m["winner"][i] == [2 if e2[x] < e1[x] else 1 for x in m["x"]]
        assert m["ratio_e1_over_e2"][i] == pytest.approx([e1[x] / e2[x] for x in m["x"]], rel=1e-9)


def test_one_lossy_link_is_measured_against_the_symmetric_baseline(folders, tmp_path):
    (link,) = _copy(folders, tmp_path, "link")
    text = write_report([link], tmp_path / "rep").read_text()
    rows = read_results(link)
    mean = {json.dumps(v): float(np.mean([r["mean_error_max_tail"] for r in rows if r[LINKS] == v]))
            for v in ([], LINK_23)}  # fmt: skip
    sym, one = mean["[]"], mean[json.dumps(LINK_23)]
    assert (
        f"Algorithm 2, the scenario's loss on every link: the tail mean error is {fmt(sym)} with both directions "
        f"alike and {fmt(one)} when one direction loses 0.9 instead." in text
    )
    assert "Link 2->3 (one direction only)" in text and "asymmetric_loss.png" in text
    (d,) = json.loads((tmp_path / "rep" / "report.json").read_text())["lossy_links"]
    assert d["link"] == "2->3" and d["one_way_loss"] == 0.9 and d["baseline"] == pytest.approx(sym, rel=1e-12)
    assert d["drift"] == pytest.approx(one - sym, rel=1e-9)


def test_a_link_swept_by_index_has_its_baseline_too(tmp_path):
    plain = _plain_copy(tmp_path)
    sets = [*SETS, "run.T=1.0", "run.tail_from=0.5", "algorithm.id=2",
            'network.links=[{from=2,to=3,channel="comm",loss={p=0.0}}]']  # fmt: skip
    run_sweep(make_plan(plain, sets, {"network.links.0.loss.p": [0.0, 0.5, 0.9]}), tmp_path / "sw", jobs=1,
              progress=False)  # fmt: skip
    text = write_report([tmp_path / "sw"]).read_text()
    assert "Link 2->3 (one direction only)" in text
    assert "loss 0 on every link" not in text and "the scenario's loss on every link: the tail mean error is" in text
    assert "(no symmetric run in the folders)" not in text


def test_the_report_names_this_team_and_nothing_of_the_papers(folders, tmp_path):
    a, link = _copy(folders, tmp_path, "a", "link")
    text = write_report([a, link], tmp_path / "rep").read_text()
    assert "The team: 5 agents (2 single, 2 double, 1 euler-lagrange), 6 edges." in text
    for paper_only in ("3->4", "six", "0.899", "139,371"):
        assert paper_only not in text


def test_a_folder_whose_unswept_values_are_unknown_is_not_merged_and_the_reason_given(tmp_path):
    plain = _plain_copy(tmp_path)
    short = [*SETS, "run.T=0.5", "run.tail_from=0.25"]
    run_sweep(make_plan(plain, short, {DELAY: [0.0, 0.005], "algorithm.id": [1, 2]}), tmp_path / "x", jobs=1,
              progress=False)  # fmt: skip
    run_sweep(make_plan(plain, short, {LOSS: [0.0, 0.2], "algorithm.id": [2]}), tmp_path / "y", jobs=1,
              progress=False)  # fmt: skip
    rep_dir = tmp_path / "rep"
    write_report([tmp_path / "x", tmp_path / "y"], rep_dir)
    rep = json.loads((rep_dir / "report.json").read_text())
    assert rep["merged"] == [str(tmp_path / "x"), str(tmp_path / "y")]
    assert rep["grid"] == {DELAY: [0.0, 0.005], "algorithm.id": [1, 2], LOSS: [0.0, 0.2]}
    # a folder from before sweep.json recorded the scenario: y's delay is unknown, so y stays out
    man = json.loads((tmp_path / "y" / "sweep.json").read_text())
    del man["scenario_raw"]
    (tmp_path / "y" / "sweep.json").write_text(json.dumps(man))
    text = write_report([tmp_path / "x", tmp_path / "y"], rep_dir).read_text()
    assert (
        f"Not merged, and not used below: `{tmp_path / 'y'}`: {tmp_path / 'y'} does not vary {DELAY} and its "
        "sweep.json does not record the scenario's value of it." in text
    )
