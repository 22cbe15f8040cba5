"""A run's figure for a paper: every agent by id and kind, the errors against time, PNG and PDF, readable by others."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgba

from sim.engine.batch import simulate
from sim.results import figures
from sim.results.metrics import mean_error, tracking_error
from sim.results.outputs import write_outputs
from sim.results.summary import summary
from sim.scenario.model import load

# A team that is not the paper's: three single- and two double-integrators, ids not 1..N.
TEAM = """
name = "five-on-a-ring"
[run]
T = 2.0
dt = 1e-3
tail_from = 1.0
[algorithm]
id = 2
mode = "robust"
[graph]
kind = "ring"
[[agents]]
id = 10
kind = "single"
x0 = [0.0, 1.0]
reference = { kind = "constant", value = [1.0, 2.0] }
[[agents]]
id = 11
kind = "single"
x0 = [1.0, 0.0]
reference = { kind = "constant", value = [0.0, 1.0] }
[[agents]]
id = 12
kind = "single"
x0 = [2.0, 0.0]
reference = { kind = "sinusoid", amplitude = [1.0, 1.0], omega = [0.5, 0.5], phase = [0.0, 1.0] }
[[agents]]
id = 20
kind = "double"
x0 = [0.0, 3.0]
reference = { kind = "constant", value = [-1.0, 0.0] }
[[agents]]
id = 21
kind = "double"
x0 = [3.0, 3.0]
reference = { kind = "constant", value = [0.0, -2.0] }
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("team") / "team.toml"
    path.write_text(TEAM)
    scn = load(path)
    return scn, simulate(scn)


def test_every_agent_has_its_own_colour_and_is_named_by_id_and_kind(run) -> None:
    import matplotlib.pyplot as plt

    scn, res = run
    fig = figures.trajectory_figure(res, scn)
    try:
        top = fig.axes[0]
        labels = [t.get_text() for t in top.get_legend().get_texts()]
        assert labels == ["10 (single)", "11 (single)", "12 (single)", "20 (double)", "21 (double)",
                          "average of references"]  # fmt: skip
        colours = [to_rgba(line.get_color()) for line in top.get_lines()[:5]]
        assert len(set(colours)) == 5  # one colour per agent, not one per kind
        # Each agent's line is its own trajectory, in file order.
        for i, line in enumerate(top.get_lines()[:5]):
            np.testing.assert_array_equal(line.get_ydata(), res.x[:, i, 0])
        # Kinds keep the paper's hues: singles reddest, doubles bluest.
        assert all(c[0] > c[2] for c in colours[:3]) and all(c[2] > c[0] for c in colours[3:])
    finally:
        plt.close(fig)


def test_the_error_panel_plots_tracking_and_mean_error_against_time(run) -> None:
    import matplotlib.pyplot as plt

    scn, res = run
    fig = figures.trajectory_figure(res, scn)
    try:
        panel = fig.axes[2]  # two coordinates, then the errors
        assert panel.get_yscale() == "log" and panel.get_xlabel() == "t [s]"
        track, mean = panel.get_lines()
        assert "tracking error" in track.get_label() and "mean error" in mean.get_label()
        np.testing.assert_allclose(track.get_xdata(), res.t)
        np.testing.assert_allclose(track.get_ydata(), np.maximum(tracking_error(res.x, res.r_avg), 1e-12))
        np.testing.assert_allclose(mean.get_ydata(), np.maximum(mean_error(res.x, res.r_avg), 1e-12))
        # The units are said: the scenario file has none, so the axes say whose they are.
        for ax in fig.axes:
            assert "(scenario units)" in ax.get_ylabel()
        assert fig.axes[0].get_ylabel() == "x[0] (scenario units)"
    finally:
        plt.close(fig)


def test_chunked_errors_equal_the_metrics() -> None:
    rng = np.random.default_rng(0)
    x, r_avg = rng.normal(size=(7, 10, 3)), rng.normal(size=(7, 3))
    x[3, 4, 1] = np.nan
    old = figures._ERROR_CHUNK
    try:
        figures._ERROR_CHUNK = 3  # several chunks, the last one short
        track, mean = figures.error_series(x, r_avg)
    finally:
        figures._ERROR_CHUNK = old
    np.testing.assert_allclose(track, tracking_error(x, r_avg))
    np.testing.assert_allclose(mean, mean_error(x, r_avg))
    assert np.isnan(track[3]) and np.isnan(mean[3])


def test_a_large_team_is_drawn_as_a_sample_that_the_legend_states() -> None:
    drawn = figures.drawn_agents(1000, most=60)
    assert len(drawn) == 60 and drawn[0] == 0 and drawn[-1] == 999 and drawn == sorted(set(drawn))
    assert figures.drawn_agents(5) == [0, 1, 2, 3, 4]
    colours = figures.agent_colours(["single"] * 50 + ["double"] * 50)
    assert len({to_rgba(c) for c in colours}) == 100


def test_outputs_are_png_and_pdf_readable_by_others_under_the_umask(run, tmp_path: Path) -> None:
    scn, res = run
    old = os.umask(0o022)
    try:
        write_outputs(tmp_path / "a", scn, res, summary(scn, res))
    finally:
        os.umask(old)
    out = tmp_path / "a"
    assert (out / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "trajectories.pdf").read_bytes()[:5] == b"%PDF-"
    written = {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir()}
    assert {"trajectories.png", "trajectories.pdf", "trajectory.npz", "summary.json"} <= set(written)
    assert set(written.values()) == {0o644}, written
    # A stricter umask is followed too (results are the user's to share, not the code's).
    old = os.umask(0o077)
    try:
        write_outputs(tmp_path / "b", scn, res, summary(scn, res), figure=False)
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "b" / "summary.json").stat().st_mode) == 0o600
    assert not (tmp_path / "b" / "trajectories.pdf").exists()


def test_the_same_run_gives_the_same_pdf(run, tmp_path: Path) -> None:
    scn, res = run
    figures.plot_trajectories(res, scn, tmp_path / "1.png", tmp_path / "1.pdf")
    figures.plot_trajectories(res, scn, tmp_path / "2.png", tmp_path / "2.pdf")
    assert (tmp_path / "1.pdf").read_bytes() == (tmp_path / "2.pdf").read_bytes()


def test_a_team_of_100_draws_a_stated_sample_and_errors_over_everyone(tmp_path: Path) -> None:
    import matplotlib.pyplot as plt

    agents = "".join(
        f'[[agents]]\nid = {i}\nkind = "{"single" if i % 2 else "double"}"\nx0 = [{i % 7}.0]\n'
        f'reference = {{ kind = "constant", value = [{i % 5}.0] }}\n'
        for i in range(1, 101)
    )
    path = tmp_path / "big.toml"
    path.write_text(
        'name = "hundred"\n[run]\nT = 0.2\ndt = 1e-3\ntail_from = 0.1\nsample_dt = 0.01\n'
        '[algorithm]\nid = 1\nmode = "robust"\n[graph]\nkind = "ring"\n' + agents
    )
    scn = load(path)
    res = simulate(scn)
    fig = figures.trajectory_figure(res, scn)
    try:
        top = fig.axes[0]
        assert len(top.get_lines()) == figures.MAX_DRAWN + 1  # the sample and the average
        labels = [t.get_text() for t in top.get_legend().get_texts()]
        assert labels[0] == "1 (single)" and "100 (double)" in labels
        assert labels[-1] == f"({figures.MAX_DRAWN} of 100 agents drawn)"
        assert top.get_ylabel() == "x[0] (scenario units)" and len(fig.axes) == 2  # p = 1: one panel, errors
        track = fig.axes[1].get_lines()[0]
        np.testing.assert_allclose(track.get_ydata(), np.maximum(tracking_error(res.x, res.r_avg), 1e-12))
    finally:
        plt.close(fig)
