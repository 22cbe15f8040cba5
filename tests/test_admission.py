"""Realtime admission by measured capacity: the capacity file, the rule, the refusal, ``--force``, ``hetdat check``.

The capacity is injected (``HETDAT_REALTIME_CAPACITY_HZ``, or a capacity file of
this test's own through ``HETDAT_CAPACITY_FILE``) and the calibration's probe is
replaced by a made-up one, so no test depends on how loaded the machine is. One
forced realtime run of three agents starts processes, to see the summary's block.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import sim.net.admission as admission
import sim.net.launch as launch_module
from sim.bench.load import keep_capacity
from sim.net.admission import admit
from sim.scenario import capacity
from sim.scenario.capacity import LINK_WEIGHT, MAX_SCALE_UP, Point, estimate_from, read_points, store_points
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load
from tests.clirun import run_cli

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "paper-filter.toml"
REALTIME = ["run.mode=realtime", "run.T=0.3", "run.tail_from=0"]  # 1 kHz, the file's dt


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No injected capacity, and a capacity file of this test's own (not yet written)."""
    monkeypatch.delenv(capacity.ENV_CAPACITY_HZ, raising=False)
    path = tmp_path / "cache" / "capacity.json"
    monkeypatch.setenv(capacity.ENV_CAPACITY_FILE, str(path))
    return path


def ring_team(path: Path, n: int = 3) -> Path:
    """``n`` single integrators on a ring, 1 kHz realtime for 0.3 s, seed 0."""
    head = 'name = "ring"\n[run]\nT = 0.3\ndt = 1e-3\ntail_from = 0.0\nmode = "realtime"\n[algorithm]\nid = 2\n'
    body = "".join(
        f'[[agents]]\nid = {i}\nkind = "single"\nx0 = [{i}.0, 0.0]\n'
        'reference = { kind = "constant", value = [1.0, 1.0] }\n'
        for i in range(1, n + 1)
    )
    path.write_text(head + '[graph]\nkind = "ring"\n' + body)
    return path


def no_calibration(*a: Any, **k: Any) -> float:
    raise AssertionError("a calibration probe ran")


# --------------------------------------------------------------------------- the rule and the file
def test_the_estimate_holds_rate_times_agents_plus_half_the_links_from_the_nearest_point() -> None:
    pts = [Point(32, 128, 100.0, "bench load", "2026-12-25T07:00:00"), Point(6, 12, 900.0, "bench load", "d")]
    # 8 agents and 22 links (weight 19) are nearest the six (weight 12): 900 x 12 / 19.
    est = estimate_from(pts, 8, 22, "FILE of DATE")
    assert est.point == pts[1] and est.hz == pytest.approx(900.0 * (6 + LINK_WEIGHT * 12) / (8 + LINK_WEIGHT * 22))
    assert "6 agents and 12 links held 900 Hz" in est.source and "FILE of DATE" in est.source
    assert "agents + 0.5 links" in est.source  # scaled, and it says how
    # The same team as a point: its rate as measured, unscaled.
    same = estimate_from(pts, 32, 128, "F")
    assert same.hz == 100.0 and "scaled" not in same.source
    # A bigger team: lower without bound; a much smaller one: at most MAX_SCALE_UP times the point's.
    assert estimate_from(pts[:1], 320, 1280, "F").hz == pytest.approx(10.0)
    assert estimate_from(pts[:1], 2, 2, "F").hz == pytest.approx(100.0 * MAX_SCALE_UP)
    assert estimate_from([], 8, 22, "no file").hz is None


def test_the_capacity_file_keeps_points_per_machine_and_one_from_another_cpu_is_not_used(cache: Path) -> None:
    assert read_points() == ([], f"no capacity file ({cache})")
    store_points([Point(6, 12, 400.0, "calibration", "2026-12-25T07:00:00")])
    store_points([Point(6, 12, 500.0, "calibration", "2026-12-25T08:00:00"), Point(32, 128, 100.0, "bench load", "x")])
    body = json.loads(cache.read_text())
    assert body["cpu"] == capacity.cpu_model() and body["cores"] == capacity.cores() and body["date"]
    points, note = read_points()
    # The newer point of the same team and source replaced the older one.
    assert sorted((p.agents, p.capacity_hz, p.source) for p in points) == [
        (6, 500.0, "calibration"),
        (32, 100.0, "bench load"),
    ]
    assert note.startswith(f"{cache} of ")
    for key, value in (("cpu", "Another CPU 9000"), ("cores", body["cores"] + 6)):
        cache.write_text(json.dumps({**body, key: value}))
        points, note = read_points()
        assert points == [] and "measured on another machine" in note and "not used" in note
    cache.write_text("{ not json")
    assert read_points()[0] == [] and "not a capacity file" in read_points()[1]


def test_an_injected_capacity_must_be_a_rate(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(capacity.ENV_CAPACITY_HZ, "fast")
    with pytest.raises(ScenarioError, match="HETDAT_REALTIME_CAPACITY_HZ='fast': give a rate in Hz"):
        capacity.env_capacity()


def test_bench_load_stores_its_two_capacities_and_skips_a_search_that_found_none(cache: Path) -> None:
    lines: list[str] = []
    big, paper = load(PAPER, ["graph.kind=complete"]), load(PAPER)
    assert keep_capacity([(big, 150.0), (paper, None)], lines.append) == str(cache)
    points, _ = read_points()
    assert [(p.agents, p.links, p.capacity_hz, p.source) for p in points] == [(6, 30, 150.0, "bench load")]
    assert any(str(cache) in line for line in lines)
    assert keep_capacity([(paper, None)], lines.append) is None


# --------------------------------------------------------------------------- the verdict
def test_a_lockstep_run_is_not_judged_and_a_run_within_the_estimate_is_admitted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv(capacity.ENV_CAPACITY_HZ, "1000")
    lock = admit(load(PAPER), runner=no_calibration)
    assert (lock.realtime, lock.admitted, lock.verdict) == (False, True, "lockstep")
    ok = admit(load(PAPER, ["run.mode=realtime"]), runner=no_calibration)
    assert (ok.rate_hz, ok.estimate_hz, ok.verdict, ok.forced) == (1000.0, 1000.0, "admitted", False)
    no = admit(load(PAPER, ["run.mode=realtime", "run.dt=5e-4"]), runner=no_calibration)
    assert (no.admitted, no.verdict) == (False, "refused")
    forced = admit(load(PAPER, ["run.mode=realtime", "run.dt=5e-4"]), runner=no_calibration, force=True)
    assert (forced.admitted, forced.verdict, forced.forced) == (True, "forced", True)


def test_a_run_beyond_the_estimate_is_refused_before_anything_is_made(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(capacity.ENV_CAPACITY_HZ, "250")
    monkeypatch.setattr(launch_module, "prepare_run_folder", lambda *a: pytest.fail("a run folder was made"))
    out = tmp_path / "o"
    code, stdout, err = run_cli(["run", str(PAPER), "--out", str(out), *sum((["--set", s] for s in REALTIME), [])])
    assert code == 2 and stdout == "" and not out.exists()
    assert err.count("\n") == 1 and "Traceback" not in err
    for needle in (
        "hetdat run: run.dt: 0.001 s is a realtime rate of 1000 Hz",
        "beyond the 250 Hz (run.dt >= 0.004 s)",
        "for 6 agents and 12 links",
        "from HETDAT_REALTIME_CAPACITY_HZ=250",
        "--force to run anyway",
    ):
        assert needle in err, (needle, err)


def test_a_forced_run_goes_ahead_and_its_summary_says_the_admission_was_forced(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_process_left_behind: None
) -> None:
    monkeypatch.setenv(capacity.ENV_CAPACITY_HZ, "50")
    team = ring_team(tmp_path / "ring.toml")
    summ = launch_module.launch(team, out=tmp_path / "o", record=False, figure=False, force=True, log=lambda m: None)
    assert summ["complete"]
    assert summ["realtime"]["admission"] == {
        "estimate_hz": 50.0,
        "source": "HETDAT_REALTIME_CAPACITY_HZ=50",
        "forced": True,
        "verdict": "forced",
        "calibrated": False,
    }
    on_disk = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert on_disk["realtime"]["admission"] == summ["realtime"]["admission"]


# --------------------------------------------------------------------------- the calibration
def fake_probe(capacity_hz: float, seen: list[float]) -> Any:
    """A probe whose team misses 5 % of its deadlines above ``capacity_hz``, none at or below it."""

    def probe(runner: Any, path: Path, rate_hz: float, seconds: float, work: Path) -> float:
        seen.append(rate_hz)
        assert len(load(path).agents) == 6 and seconds == admission.CALIBRATION_PROBE_S  # a team of the user's size
        return 0.0 if rate_hz <= capacity_hz else 0.05

    return probe


def test_with_no_file_a_short_calibration_measures_the_team_stores_the_point_and_says_so(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[float] = []
    monkeypatch.setattr(admission, "probe_rate", fake_probe(700.0, seen))
    lines: list[str] = []
    scn = load(PAPER, ["run.mode=realtime"])
    adm = admit(scn, runner=no_calibration, say=lines.append)
    # From the run's rate (1 kHz, failed) down by half (passed), then one bisection.
    assert seen[:2] == [1000.0, 500.0] and len(seen) <= admission.CALIBRATION_PROBES
    assert adm.calibrated and adm.verdict == "refused" and adm.estimate_hz is not None
    assert 500.0 <= adm.estimate_hz <= 700.0
    assert "a calibration just now" in adm.source and str(cache) in adm.source
    assert "realtime admission: no capacity file" in lines[0] and "calibrating" in lines[0]
    assert any("probe at 1000 Hz" in line for line in lines)
    points, _ = read_points()
    assert [(p.agents, p.links, p.capacity_hz, p.source) for p in points] == [(6, 12, adm.estimate_hz, "calibration")]
    assert f"{adm.estimate_hz:.4g} Hz" in adm.message() and "a calibration just now" in adm.message()
    # The next run reads the file: no probe.
    monkeypatch.setattr(admission, "probe_rate", no_calibration)
    again = admit(scn, runner=no_calibration)
    assert not again.calibrated and again.estimate_hz == adm.estimate_hz and str(cache) in again.source


def test_a_file_of_another_cpu_is_ignored_and_the_run_calibrates(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store_points([Point(6, 12, 5000.0, "bench load", "2026-12-24T07:00:00")])
    body = json.loads(cache.read_text())
    cache.write_text(json.dumps({**body, "cpu": "Another CPU 9000"}))
    seen: list[float] = []
    monkeypatch.setattr(admission, "probe_rate", fake_probe(2000.0, seen))
    lines: list[str] = []
    adm = admit(load(PAPER, ["run.mode=realtime"]), runner=no_calibration, say=lines.append)
    assert seen and adm.calibrated and adm.verdict == "admitted" and 1000.0 <= adm.estimate_hz <= 2000.0
    assert "measured on another machine (Another CPU 9000" in lines[0]


def test_a_calibration_that_no_probe_passes_refuses_and_forcing_never_calibrates(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[float] = []
    monkeypatch.setattr(admission, "probe_rate", fake_probe(1.0, seen))
    scn = load(PAPER, ["run.mode=realtime"])
    adm = admit(scn, runner=no_calibration)
    assert adm.estimate_hz is None and adm.verdict == "refused" and len(seen) == admission.CALIBRATION_PROBES
    assert "no rate is known" in adm.message() and "no probe down to" in adm.message() and "--force" in adm.message()
    assert not cache.exists()  # nothing measured, nothing stored
    monkeypatch.setattr(admission, "probe_rate", no_calibration)
    forced = admit(scn, runner=no_calibration, force=True)
    assert (forced.estimate_hz, forced.verdict, forced.calibrated) == (None, "forced", False)


# --------------------------------------------------------------------------- hetdat check
def test_check_prints_the_estimate_from_the_cache_only(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(admission, "probe_rate", no_calibration)
    realtime = ["--set", "run.mode=realtime"]
    code, out, _ = run_cli(["check", str(PAPER), *realtime])
    line = [ln for ln in out.splitlines() if "realtime admission" in ln]
    assert code == 0 and len(line) == 1 and "no measured capacity" in line[0]
    assert "the first realtime hetdat run will calibrate it" in line[0] and "hetdat bench load" in line[0]
    assert not cache.exists()
    store_points([Point(6, 12, 400.0, "bench load", "2026-12-25T07:00:00")])
    code, out, _ = run_cli(["check", str(PAPER), *realtime])
    line = [ln for ln in out.splitlines() if "realtime admission" in ln]
    assert len(line) == 1 and "1000 Hz would be refused (--force runs it anyway)" in line[0]
    assert "about 400 Hz (run.dt >= 0.0025 s)" in line[0] and str(cache) in line[0]
    code, out, _ = run_cli(["check", str(PAPER), *realtime, "--set", "run.dt=4e-3"])
    assert "realtime admission: 250 Hz fits" in out
    code, out, _ = run_cli(["check", str(PAPER)])  # lockstep: no admission
    assert "realtime admission" not in out
    code, out, _ = run_cli(["check", str(PAPER), *realtime, "--json"])
    doc = json.loads(out)["realtime_admission"]
    assert (doc["estimate_hz"], doc["fits"], doc["agents"], doc["links"]) == (400.0, False, 6, 12)
