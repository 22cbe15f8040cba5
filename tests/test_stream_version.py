"""The random stream is versioned and keyed by what a draw belongs to: every result says which stream it drew from.

A draw is keyed by its message's ordinal on its link, so a link carrying the same
messages per second at dt / 2 draws the same realization; every summary and sweep
row records the stream version and what produced it; a merge of folders of two
versions says so, and a sweep folder of another version is not resumed into.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from agents.channel.fates import message_fates
from agents.channel.models import ChannelModel, Delay, Link, Loss
from agents.channel.streams import STREAM_VERSION
from agents.channel.table import link_table
from sim.engine.batch import simulate
from sim.results.provenance import provenance
from sim.results.summary import summary
from sim.scenario.model import load
from sim.study.plan import make_plan
from sim.study.report.write import write_report
from sim.study.store import SweepError, read_results
from sim.study.sweep import run_sweep

ROOT = Path(__file__).resolve().parents[1]
OWN = ROOT / "examples" / "study-own-team.toml"
SHORT = ["run.T=0.4", "run.tail_from=0.2", "run.sample_dt=0.01"]
MODEL = ChannelModel(
    delay=Delay("normal", mean=0.004, std=0.002), loss=Loss("gilbert-elliott", p=0.1, r=0.3), duplicate=0.2
)


def test_a_link_at_half_the_step_draws_the_same_realization_for_the_same_messages():
    # A sender updating every 2 ms: period 2 at dt = 1 ms, period 4 at dt = 0.5 ms.
    coarse = link_table([Link("comm", 1, 2, MODEL, 5, src_period=2, src_offset=0)], 1e-3)
    fine = link_table([Link("comm", 1, 2, MODEL, 5, src_period=4, src_offset=0)], 5e-4)
    a, b = message_fates(coarse, 0, 2000, 1e-3), message_fates(fine, 0, 4000, 5e-4)
    for name in ("lost", "delay", "duplicate", "dup_delay"):
        got_a, got_b = getattr(a, name)[0][a.offered[0]], getattr(b, name)[0][b.offered[0]]
        assert len(got_a) == 1000 and np.array_equal(got_a, got_b), name
    assert a.lost.any() and a.duplicate.any()


def test_a_summary_records_the_stream_and_what_produced_it():
    scn = load(OWN, SHORT)
    summ = summary(scn, simulate(scn))
    assert summ["stream_version"] == STREAM_VERSION == 2
    prov = summ["provenance"]
    assert prov == provenance() and prov["stream_version"] == STREAM_VERSION
    for key in ("hetdat", "commit", "python", "numpy", "numba", "zenoh", "cpu", "simd", "machine"):
        assert key in prov, key
    assert prov["numpy"] == np.__version__ and isinstance(prov["simd"], list)
    json.dumps(summ)  # it is written as JSON


@pytest.fixture(scope="module")
def sweep_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("sv") / "a"
    run_sweep(make_plan(OWN, SHORT, {"network.comm.delay.value": [0.0, 0.004], "algorithm.id": [2]}), out,
              jobs=1, progress=False)  # fmt: skip
    return out


def test_every_sweep_row_and_the_sweep_identity_name_the_stream(sweep_folder):
    rows = read_results(sweep_folder)
    assert rows and {r["stream_version"] for r in rows} == {STREAM_VERSION}
    ident = json.loads((sweep_folder / "sweep.json").read_text())["identity"]
    assert ident["stream_version"] == STREAM_VERSION


def test_a_folder_of_another_stream_is_not_resumed_into(sweep_folder, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(sweep_folder, old)
    man = json.loads((old / "sweep.json").read_text())
    man["identity"]["stream_version"] = 1
    (old / "sweep.json").write_text(json.dumps(man))
    plan = make_plan(OWN, SHORT, {"network.comm.delay.value": [0.0, 0.004], "algorithm.id": [2]})
    with pytest.raises(SweepError, match="random stream"):
        run_sweep(plan, old, jobs=1, progress=False)


def test_a_report_of_folders_of_two_streams_says_so(sweep_folder, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(sweep_folder, old)
    res = json.loads((old / "results.json").read_text())
    col = res["columns"].index("stream_version")
    for row in res["data"]:
        row[col] = 1
    (old / "results.json").write_text(json.dumps(res))
    text = write_report([sweep_folder, old], tmp_path / "rep").read_text()
    assert "different random streams (versions 1, 2)" in text
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["stream_versions"] == [1, 2]
    alone = json.loads((write_report([sweep_folder], tmp_path / "one").parent / "report.json").read_text())
    assert alone["stream_versions"] == [STREAM_VERSION]


def test_the_converge_note_says_when_the_levels_draw_the_same_realization():
    from sim.results.convergence import step_notes

    noisy = [*SHORT, "network.sensing.noise.std=0.01", "algorithm.id=1"]
    per_step = step_notes(load(OWN, [*noisy, "network.sensing.every=1"]))
    assert any("compare different draws" in n for n in per_step)
    in_seconds = step_notes(load(OWN, [*noisy, "run.control_period_s=0.002", "network.sensing.every_s=0.002"]))
    assert not any("draws" in n for n in in_seconds), in_seconds
