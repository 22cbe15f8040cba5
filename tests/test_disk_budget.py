"""A run that cannot fit on the disk does not start: the estimate of the bytes it writes, and the refusal.

The free space is made up (``shutil.disk_usage`` replaced), so no test needs a small
disk; the estimate is checked against the bytes a real in-process run writes.
"""

from __future__ import annotations

import shutil
from collections import namedtuple
from pathlib import Path

import pytest

import sim.net.launch as launch_module
from sim.scenario import diskspace
from sim.scenario.diskspace import RECORD_RESERVE_BYTES, estimate, free_bytes
from sim.scenario.model import load
from tests.clirun import run_cli

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "paper-filter.toml"
SHORT = ["--set", "run.T=5", "--set", "run.tail_from=0"]
Usage = namedtuple("Usage", "total used free")


@pytest.fixture
def small_disk(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """A disk with 270 kB free (the folders asked about are listed)."""
    asked: list[str] = []

    def usage(path: str | Path) -> Usage:
        asked.append(str(path))
        return Usage(3 << 20, (3 << 20) - 270_000, 270_000)

    monkeypatch.setattr(shutil, "disk_usage", usage)
    return asked


def test_the_estimate_grows_with_the_samples_and_steps_and_knows_the_recorders_rules() -> None:
    scn = load(PAPER, ["run.T=5", "run.tail_from=0"])
    base = estimate(scn, free=10**12)
    longer = estimate(load(PAPER, ["run.T=10", "run.tail_from=0"]), free=10**12)
    assert longer.parts["agent files"] > 1.5 * base.parts["agent files"] - 200_000
    assert longer.parts["recording"] > base.parts["recording"] and longer.peak > base.peak
    coarse = estimate(load(PAPER, ["run.T=5", "run.tail_from=0", "run.sample_dt=0.5"]), free=10**12)
    assert coarse.parts["outputs"] < base.parts["outputs"]
    rt = estimate(load(PAPER, ["run.T=5", "run.tail_from=0", "run.mode=realtime"]), free=10**12)
    assert rt.parts["agent files"] > base.parts["agent files"]  # lateness, start errors and data ages
    # The part files live until each whole file is written: the peak counts them, what stays does not.
    assert base.peak > base.final - base.parts["outputs"] + base.parts["agent part files"] - 1
    # The recorder opens no recording with less than its reserve free, and keeps within its budget.
    assert estimate(scn, free=RECORD_RESERVE_BYTES - 1).parts["recording"] == 0
    assert estimate(scn, record_max_mb=0.1, free=10**12).parts["recording"] == 100_000
    assert estimate(scn, record=False, free=10**12).parts["recording"] == 0
    assert estimate(scn, figure=False).parts["outputs"] < base.parts["outputs"]
    assert set(estimate(scn, mode="sim").parts) == {"outputs"}


def test_the_free_space_is_that_of_the_nearest_folder_that_exists(tmp_path: Path, small_disk: list[str]) -> None:
    free, where = free_bytes(tmp_path / "a" / "b" / "c")
    assert (free, where) == (270_000, tmp_path) and small_disk == [str(tmp_path)]


def test_a_networked_run_that_cannot_fit_is_refused_before_anything_is_made(
    tmp_path: Path, small_disk: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(launch_module, "prepare_run_folder", lambda *a: pytest.fail("a run folder was made"))
    out = tmp_path / "o"
    code, stdout, err = run_cli(["run", str(PAPER), *SHORT, "--out", str(out)])
    assert code == 2 and stdout == "" and not out.exists()
    assert err.count("\n") == 1 and "Traceback" not in err
    est = estimate(load(PAPER, ["run.T=5", "run.tail_from=0"]), free=270_000)
    for needle in (
        f"hetdat run: out: the run will write about {diskspace.human(est.peak)} at its peak (agent files ",
        f"but {tmp_path} has 264 KiB free",
        "raise run.sample_dt, shorten run.T, give another --out",
        "--force to run anyway",
    ):
        assert needle in err, (needle, err)
    assert "recording" not in err and "the part files are gone before the outputs" in err  # no recording: no room


def test_forced_the_run_goes_past_the_disk_check(
    tmp_path: Path, small_disk: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    class Reached(Exception):
        pass

    def made(*a: object) -> None:
        raise Reached

    monkeypatch.setattr(launch_module, "prepare_run_folder", made)
    with pytest.raises(Reached):
        launch_module.launch(PAPER, ["run.T=5", "run.tail_from=0"], out=tmp_path / "o", force=True)
    assert diskspace.check(load(PAPER), tmp_path, force=True) is None


def test_an_in_process_run_that_cannot_fit_is_refused_and_the_estimate_is_near_what_it_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "sim"
    code, _, err = run_cli(["sim", str(PAPER), *SHORT, "--out", str(out)])
    assert code == 0, err
    written = sum(f.stat().st_size for f in out.iterdir() if f.is_file())
    est = estimate(load(PAPER, ["run.T=5", "run.tail_from=0"]), mode="sim")
    assert 1 / 1.5 <= est.peak / written <= 1.5, (est.peak, written)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**6, 10**6 - 1000, 1000))
    again = tmp_path / "again"
    code, stdout, err = run_cli(["sim", str(PAPER), *SHORT, "--out", str(again)])
    assert code == 2 and not again.exists()
    assert err.count("\n") == 1 and "hetdat sim: out: the run will write about" in err and "1000 B free" in err
