"""hetdat report on a team that is not the paper's: merged folders, crossovers with intervals, lossy links, JSON."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from sim.study.plan import make_plan
from sim.study.report.text import fmt
from sim.study.report.write import write_report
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


# --------------------------------------------------------------------------- figures at any grid size
EVERY = "network.sensing.every"
RATIO_TEXT = re.compile(r"^x\d[\d,]*(\.\d+)?$")  # fmt_ratio's one format: x1.0, x0.42, x12, x1,300


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """One tiny real sweep of the five-agent team: the manifest and a row of each algorithm to build grids from."""
    base = tmp_path_factory.mktemp("tiny")
    sets = ["run.T=0.2", "run.tail_from=0.1", "run.sample_dt=0.01"]
    run_sweep(make_plan(_plain_copy(base), sets, {"algorithm.id": [1, 2]}), base / "t", jobs=1, progress=False)
    return base / "t"


def _synthetic(template: Path, dest: Path, delays: list[float], losses: list[float], every: list[int]) -> Path:
    """A sweep folder of delay x loss x sensing x lossy link x algorithm with made-up errors that cross.

    Algorithm 2's error grows with delay and loss, Algorithm 1's with ``every``; one cell of Algorithm 1
    diverged when the grid is large, so the maps show that too.
    """
    from sim.study.columns import columns

    man = json.loads((template / "sweep.json").read_text())
    rows = read_results(template)
    row0 = {a: next(r for r in rows if r["algorithm"] == a) for a in (1, 2)}
    grid = {EVERY: every, DELAY: delays, LOSS: losses, LINKS: [[], LINK_23], "algorithm.id": [1, 2]}
    man["identity"] = {**man["identity"], "grid": grid}
    man["keys"] = list(grid)
    cols = columns(list(grid))
    data, cell = [], 0
    for e in every:
        for d in delays:
            for p in losses:
                for link in grid[LINKS]:
                    for a in (1, 2):
                        for rep in range(2):
                            r = {**row0[a], EVERY: e, DELAY: d, LOSS: p, LINKS: link, "algorithm.id": a}
                            r.update(cell=cell, rep=rep, seed=rep, diverged=False)
                            err = 0.3 * e if a == 1 else 0.05 + 60.0 * d + 0.8 * p
                            err *= 1.0 + 0.05 * rep
                            if a == 1 and len(delays) * len(losses) > 20 and e == every[-1] and d == delays[-1]:
                                err, r["diverged"] = None, True
                            r["tracking_error_max_tail"] = err
                            r["mean_error_max_tail"] = None if err is None else 0.1 * err + 0.2 * bool(link)
                            data.append([r.get(c) for c in cols])
                        cell += 1
    dest.mkdir(parents=True)
    (dest / "sweep.json").write_text(json.dumps(man))
    (dest / "results.json").write_text(json.dumps({"schema": 1, "columns": cols, "data": data}))
    return dest


def _layout_problems(fig, name: str) -> list[str]:
    """Every tick label that leaves the figure or overlaps another of its axis, and any title or label cut off."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)  # the report closed the figure; draw it again as it was saved
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    inside = fig.bbox.padded(0.5)  # half a pixel of rounding
    problems = []

    def out_of(t, what: str) -> None:
        b = t.get_window_extent(renderer)
        if not (inside.x0 <= b.x0 and b.x1 <= inside.x1 and inside.y0 <= b.y0 and b.y1 <= inside.y1):
            problems.append(f"{name}: {what} {t.get_text()!r} leaves the figure")

    for n, ax in enumerate(fig.axes):
        for axis in ("x", "y"):
            ax_ = ax.xaxis if axis == "x" else ax.yaxis
            lo, hi = sorted(ax_.get_view_interval())
            tol = 1e-9 * max(abs(lo), abs(hi))
            # the labels drawn: those of ticks inside the view (the locator also places some beyond it)
            locs = ax_.get_majorticklocs()
            shown = [tick.label1 for x, tick in zip(locs, ax_.get_major_ticks(len(locs)), strict=True)
                     if lo - tol <= x <= hi + tol and tick.label1.get_visible() and tick.label1.get_text()]  # fmt: skip
            for t in shown:
                out_of(t, f"axes {n} {axis} tick label")
            boxes = [t.get_window_extent(renderer) for t in shown]
            problems += [f"{name}: axes {n} {axis} tick labels {shown[i].get_text()!r} and {shown[k].get_text()!r} "
                         "overlap" for i in range(len(boxes)) for k in range(i + 1, len(boxes))
                         if boxes[i].overlaps(boxes[k])]  # fmt: skip
        for t in (ax.xaxis.label, ax.yaxis.label, ax.title):
            if t.get_text():
                out_of(t, f"axes {n} label")
    if fig._suptitle is not None:
        out_of(fig._suptitle, "title")
    for lg in fig.legends:
        b = lg.get_window_extent(renderer)
        if not (inside.x0 <= b.x0 and b.x1 <= inside.x1 and inside.y0 <= b.y0 and b.y1 <= inside.y1):
            problems.append(f"{name}: the legend leaves the figure")
    return problems


@pytest.mark.parametrize("shape", [(1, 1, [1]), (1, 4, [1]), (4, 1, [1]), (8, 6, [1, 5])],
                         ids=["1x1", "1x4", "4x1", "8x6"])  # fmt: skip
def test_every_figure_has_readable_labels_and_one_ratio_format_at_any_grid_size(template, tmp_path, monkeypatch,
                                                                                shape):  # fmt: skip
    from sim.study import figures

    n_d, n_l, every = shape
    delays = [round(0.0005 * k, 6) for k in range(n_d)]
    losses = [round(0.1 * k, 3) for k in range(n_l)]
    folder = _synthetic(template, tmp_path / "sw", delays, losses, every)
    drawn: dict[str, object] = {}
    real = figures.save

    def keep(fig, dest, name, cells=()):
        out = real(fig, dest, name, cells)
        drawn[name] = fig
        return out

    monkeypatch.setattr(figures, "save", keep)
    text = write_report([folder], tmp_path / "rep").read_text()
    names = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(drawn) == sorted(names) and "tradeoff_map.png" in names and "cost.png" in names
    assert ("map_comm_delay_value_x_comm_loss_p.png" in names) == (n_d > 1 and n_l > 1)
    problems = [p for n, fig in drawn.items() for p in _layout_problems(fig, n)]
    assert problems == [], "\n".join(problems)
    for n in names:
        assert (tmp_path / "rep" / n).read_bytes()[:4] == b"\x89PNG"
        assert (tmp_path / "rep" / n).with_suffix(".pdf").read_bytes()[:5] == b"%PDF-"
    # the ratio in the map cells: one format, never "1x" or "1/1"
    for n in ("tradeoff_map.png", "map_comm_delay_value_x_comm_loss_p.png"):
        if n not in drawn:
            continue
        ax = drawn[n].axes[0 if n == "tradeoff_map.png" else 1]
        cells = [t.get_text() for t in ax.texts]
        ratios = [c for c in cells if c[:1].isdigit() or c.startswith("x") or "/" in c]
        assert ratios and all(RATIO_TEXT.match(c) for c in ratios), ratios
    assert not re.search(r"\b1/\d|\d(\.\d+)?x\b", text)
    # axis labels carry units: ms for delays, probability for loss
    labels = {t for fig in drawn.values() for ax in fig.axes for t in (ax.get_xlabel(), ax.get_ylabel())}
    assert "comm delay [ms]" in labels
    if n_l > 1:
        assert "comm loss probability" in labels


def test_a_one_row_map_labels_in_the_ratio_format_and_the_pdf_is_the_same_each_time(template, tmp_path):
    folder = _synthetic(template, tmp_path / "sw", [0.0, 0.001, 0.002], [0.0], [1])
    write_report([folder], tmp_path / "a")
    write_report([folder], tmp_path / "b")
    for n in ("tradeoff_map.pdf", "cost.pdf", "error_vs_delay.pdf", "asymmetric_loss.pdf"):
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n
        assert b"CreationDate" not in (tmp_path / "a" / n).read_bytes()


def test_fmt_ratio_is_one_format():
    from sim.study.figures import fmt_ratio

    got = [fmt_ratio(r) for r in (1.0, 0.42, 0.0123, 12.0, 99.4, 1234.0, None, float("inf"), float("nan"))]
    assert got == ["x1.0", "x0.42", "x0.012", "x12", "x99", "x1,234", "n/a", "n/a", "n/a"]
