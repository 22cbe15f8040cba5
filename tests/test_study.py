"""hetdat report: figures exist, and the text's numbers are the results' numbers."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.study.plan import make_plan
from sim.study.report.text import fmt
from sim.study.report.write import figures_named, write_report
from sim.study.store import read_results
from sim.study.sweep import run_sweep

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
SHORT = ["algorithm.mode=robust", "run.T=1.0", "run.tail_from=0.5", "run.sample_dt=0.01"]
GRID = {
    "network.sensing.noise.std": [0.0, 0.0005],
    "network.sensing.every": [1, 5],
    "network.comm.delay.value": [0.0, 0.002],
    "network.comm.loss.p": [0.0, 0.3],
    "algorithm.id": [1, 2],
}
ASYM = {
    "algorithm.id": [2],
    "network.comm.loss.p": [0.0, 0.1],
    "network.links": [[], [{"from": 3, "to": 4, "channel": "comm", "loss": {"p": 0.5}}]],
}


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    base = tmp_path_factory.mktemp("study")
    run_sweep(make_plan(PAPER, SHORT, GRID, repeat=2), base / "main", jobs=1, progress=False)
    run_sweep(make_plan(PAPER, SHORT, ASYM, repeat=2), base / "asym", jobs=1, progress=False)
    return base


def _copy(sweeps: Path, tmp_path: Path) -> tuple[Path, Path]:
    shutil.copytree(sweeps / "main", tmp_path / "main")
    shutil.copytree(sweeps / "asym", tmp_path / "asym")
    return tmp_path / "main", tmp_path / "asym"


def _rows(d: Path) -> list[dict]:
    return read_results(d)


def _write_rows(d: Path, rows: list[dict]) -> None:
    data = json.loads((d / "results.json").read_text())
    data["data"] = [[r[c] for c in data["columns"]] for r in rows]
    (d / "results.json").write_text(json.dumps(data))


def _mean(rows: list[dict], metric: str = "tracking_error_max_tail", **fixed) -> float | None:
    want = {k.replace("__", "."): v for k, v in fixed.items()}
    sel = [r[metric] for r in rows if all(r[k] == v for k, v in want.items())]
    assert sel, fixed
    return None if any(v is None for v in sel) else float(np.mean(sel))


def _line(report: str, start: str) -> str:
    (line,) = [ln for ln in report.splitlines() if ln.startswith(start)]
    return line


def test_every_figure_the_report_names_exists(sweeps, tmp_path):
    main_dir, asym_dir = _copy(sweeps, tmp_path)
    path = write_report([main_dir, asym_dir], tmp_path / "rep")
    text = path.read_text()
    names = figures_named(text)
    expected = ["error_vs_delay.png", "error_vs_loss.png", "tradeoff_map.png", "asymmetric_loss.png", "cost.png",
                "map_comm_delay_value_x_comm_loss_p.png"]  # fmt: skip
    assert sorted(names) == sorted(expected)
    for n in names:
        assert (tmp_path / "rep" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "## Not drawn" not in text


def test_text_numbers_are_the_results_and_follow_them(sweeps, tmp_path):
    main_dir, asym_dir = _copy(sweeps, tmp_path)
    rows = _rows(main_dir)
    held = {"network__sensing__noise__std": 0.0, "network__sensing__every": 1, "network__comm__loss__p": 0.0}
    a2 = [_mean(rows, algorithm=2, network__comm__delay__value=d, **held) for d in (0.0, 0.002)]
    text = write_report([main_dir, asym_dir]).read_text()
    line = _line(text, "- Algorithm 2, tail tracking error: 0 ms:")
    assert line == f"- Algorithm 2, tail tracking error: 0 ms: {fmt(a2[0])}, 2 ms: {fmt(a2[1])}."

    # change one result: the text changes with it
    for r in rows:
        if r["algorithm"] == 2 and r["network.comm.delay.value"] == 0.002 and r["network.comm.loss.p"] == 0.0:
            r["tracking_error_max_tail"] *= 7.0
    _write_rows(main_dir, rows)
    new = _mean(rows, algorithm=2, network__comm__delay__value=0.002, **held)
    assert fmt(new) != fmt(a2[1])
    text2 = write_report([main_dir, asym_dir]).read_text()
    assert _line(text2, "- Algorithm 2, tail tracking error: 0 ms:").endswith(f"2 ms: {fmt(new)}.")


def test_map_counts_are_recomputed_from_the_rows(sweeps, tmp_path):
    main_dir, asym_dir = _copy(sweeps, tmp_path)
    rows = _rows(main_dir)

    def wins() -> tuple[int, int]:
        w1 = w2 = 0
        for n in GRID["network.sensing.noise.std"]:
            for e in GRID["network.sensing.every"]:
                for d in GRID["network.comm.delay.value"]:
                    for p in GRID["network.comm.loss.p"]:
                        fixed = {
                            "network__sensing__noise__std": n,
                            "network__sensing__every": e,
                            "network__comm__delay__value": d,
                            "network__comm__loss__p": p,
                        }
                        e1, e2 = _mean(rows, algorithm=1, **fixed), _mean(rows, algorithm=2, **fixed)
                        if e1 is None and e2 is None:
                            continue
                        if e1 is None or (e2 is not None and e2 < e1):
                            w2 += 1
                        else:
                            w1 += 1
        return w1, w2

    w1, w2 = wins()
    text = write_report([main_dir]).read_text()
    assert f"Algorithm 2 has the lower tail tracking error in {w2} and Algorithm 1 in {w1}" in text
    # make Algorithm 1 hopeless everywhere: every pair goes to Algorithm 2, and the text says so
    for r in rows:
        if r["algorithm"] == 1 and r["tracking_error_max_tail"] is not None:
            r["tracking_error_max_tail"] *= 1e6
    _write_rows(main_dir, rows)
    w1b, w2b = wins()
    assert (w1b, w2b) != (w1, w2) and w1b == 0
    text = write_report([main_dir]).read_text()
    assert f"Algorithm 2 has the lower tail tracking error in {w2b} and Algorithm 1 in 0" in text


def test_asymmetric_loss_numbers(sweeps, tmp_path):
    main_dir, asym_dir = _copy(sweeps, tmp_path)
    rows = _rows(asym_dir)
    text = write_report([main_dir, asym_dir]).read_text()
    for p in ASYM["network.comm.loss.p"]:
        sym = _mean(rows, "mean_error_max_tail", network__comm__loss__p=p, network__links=[])
        one = _mean(rows, "mean_error_max_tail", network__comm__loss__p=p, network__links=ASYM["network.links"][1])
        want = (
            f"Algorithm 2, loss {p:g} on every link: the tail mean error is {fmt(sym)} with both directions alike "
            f"and {fmt(one)} when one direction loses 0.5 instead."
        )
        assert want in text


def test_cost_numbers(sweeps, tmp_path):
    main_dir, _ = _copy(sweeps, tmp_path)
    rows = _rows(main_dir)
    text = write_report([main_dir]).read_text()
    a2 = next(r for r in rows if r["algorithm"] == 2)
    assert (
        f"| Algorithm 2 | 0 | {fmt(a2['comm_msgs_per_agent_s'], 4)} | {fmt(a2['comm_bytes_per_agent_s'], 4)} |" in text
    )
    every5 = next(r for r in rows if r["algorithm"] == 1 and r["network.sensing.every"] == 5)
    assert f"| Algorithm 1, sensing every (steps) 5 | {fmt(every5['sensing_msgs_per_agent_s'], 4)} | 0 | 0 |" in text


def test_a_sweep_without_the_keys_skips_the_figures_and_says_so(tmp_path):
    run_sweep(make_plan(PAPER, SHORT, {"algorithm.id": [1, 2]}), tmp_path / "plain", jobs=1, progress=False)
    text = write_report([tmp_path / "plain"]).read_text()
    skipped = text.split("## Not drawn", 1)[1]
    for fig in ("error_vs_delay.png", "error_vs_loss.png", "tradeoff_map.png", "asymmetric_loss.png"):
        assert fig in skipped
    for n in figures_named(text):
        assert (tmp_path / "plain" / n).exists()
    assert figures_named(text) == ["cost.png"]


def test_report_of_a_folder_that_is_no_sweep_is_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "not a sweep folder" in err


def test_report_command_prints_what_it_wrote(sweeps, tmp_path, capsys):
    main_dir, asym_dir = _copy(sweeps, tmp_path)
    assert main(["report", str(main_dir), str(asym_dir), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert re.search(r"wrote .*report\.md and 6 figures", out)
