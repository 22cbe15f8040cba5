"""The recorder: ``hetdat record``, ``hetdat view`` and the live recorder over Zenoh."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.transport.session import zenoh_config
from agents.wire import messages as msg
from sim.cli import main as cli_main
from sim.record import convert, draw, live, view
from tests.npz import read_npz

ROOT = Path(__file__).resolve().parents[1]
RRD_MAGIC = b"RRF2"


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def read_rrd(path: Path) -> dict[str, list]:
    """Entity path -> temporal chunks' record batches (static chunks under 'static:<path>')."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        name = ("static:" if chunk.is_static else "") + chunk.entity_path
        out.setdefault(name, []).append(chunk.to_record_batch())
    return out


def column(batches: list, name: str) -> list:
    return [v for b in batches for v in b.column(name).to_pylist()]


def times(batches: list) -> np.ndarray:
    return np.concatenate([b.column(draw.TIMELINE).cast("int64").to_numpy() for b in batches]) * 1e-9


# --------------------------------------------------------------------------- after the fact
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    rc = cli_main(
        [
            "sim",
            str(ROOT / "examples/paper-filter.toml"),
            "--set",
            "run.T=5",
            "--set",
            "run.tail_from=2",
            "--out",
            str(out),
            "--no-figure",
        ]
    )
    assert rc == 0
    return out


def test_record_writes_a_recording_rerun_reads_back(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert convert.record_command(argparse.Namespace(dir=str(run_dir))) == 0
    assert "recording.rrd" in capsys.readouterr().out
    rrd = run_dir / "recording.rrd"
    assert rrd.stat().st_size > 10_000
    assert rrd.read_bytes()[:4] == RRD_MAGIC
    assert not list(run_dir.glob(".recording.rrd.*"))  # the temporary file is gone
    assert stat.S_IMODE(rrd.stat().st_mode) == 0o666 & ~current_umask()  # as any result: the umask's mode

    data = read_npz(run_dir / "trajectory.npz")
    t, x, r_avg = data["t"], data["x"], data["r_avg"]
    ids = data["ids"].tolist()
    ents = read_rrd(rrd)
    for i, agent in enumerate(ids):
        for path in (f"/world/agents/{agent}", f"/world/trails/{agent}", f"/tracking_error/{agent}"):
            assert path in ents, path
            assert f"static:{path}" in ents, path
        pos = ents[f"/world/agents/{agent}"]
        np.testing.assert_allclose(times(pos), t, atol=1e-9)
        np.testing.assert_allclose(np.array(column(pos, "Points2D:positions"))[:, 0, :], x[:, i, :2], rtol=1e-6)
        err = ents[f"/tracking_error/{agent}"]
        np.testing.assert_allclose(
            np.array(column(err, "Scalars:scalars"))[:, 0], np.linalg.norm(x[:, i] - r_avg, axis=-1), rtol=1e-12
        )
        trail = column(ents[f"/world/trails/{agent}"], "LineStrips2D:strips")
        assert len(trail) == len(t)
        assert all(1 <= len(row[0]) <= draw.TRAIL_POINTS + 1 for row in trail)
        np.testing.assert_allclose(trail[-1][0][-1], x[-1, i, :2], rtol=1e-6)  # the trail ends at the agent
    np.testing.assert_allclose(
        np.array(column(ents["/world/average"], "Points2D:positions"))[:, 0, :], r_avg, rtol=1e-6
    )
    kinds = data["kinds"].tolist()
    for agent, kind in zip(ids, kinds, strict=True):
        assert (f"/theta_hat/{agent}" in ents) == (kind == "euler-lagrange")
    el = ids[kinds.index("euler-lagrange")]
    theta = np.array(column(ents[f"/theta_hat/{el}"], "Scalars:scalars"))
    assert theta.shape == (len(t), 2) and np.all(np.isfinite(theta))


@pytest.mark.parametrize("p", [1, 3])
def test_record_plots_the_first_two_components(tmp_path: Path, p: int) -> None:
    S, N = 50, 3
    rng = np.random.default_rng(p)
    x = rng.normal(size=(S, N, p))
    r_avg = rng.normal(size=(S, p))
    theta = np.full((S, N, 2), np.nan)
    theta[:, 2, 0] = 1.5  # agent 3: one component, one NaN pad column
    np.savez(
        tmp_path / "trajectory.npz",
        t=np.arange(S) * 0.1,
        x=x,
        v=x,
        r=x,
        r_avg=r_avg,
        theta_hat=theta,
        ids=np.array([1, 2, 3]),
        kinds=np.array(["single", "double", "euler-lagrange"]),
    )
    assert convert.record_command(argparse.Namespace(dir=str(tmp_path))) == 0
    ents = read_rrd(tmp_path / "recording.rrd")
    pos = np.array(column(ents["/world/agents/2"], "Points2D:positions"))[:, 0, :]
    expect = x[:, 1, :2] if p >= 2 else np.concatenate([x[:, 1, :], np.zeros((S, 1))], axis=1)
    np.testing.assert_allclose(pos, expect, rtol=1e-6)
    np.testing.assert_allclose(
        np.array(column(ents["/tracking_error/1"], "Scalars:scalars"))[:, 0],
        np.linalg.norm(x[:, 0] - r_avg, axis=-1),
        rtol=1e-12,
    )
    assert np.array(column(ents["/theta_hat/3"], "Scalars:scalars")).shape == (S, 1)


def test_record_without_a_trajectory_is_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert convert.record_command(argparse.Namespace(dir=str(tmp_path))) == 2
    assert "trajectory.npz not found" in capsys.readouterr().err
    (tmp_path / "trajectory.npz").write_bytes(b"not a zip")
    assert convert.record_command(argparse.Namespace(dir=str(tmp_path))) == 2
    assert "not a trajectory file" in capsys.readouterr().err
    assert not (tmp_path / "recording.rrd").exists()


def test_trail_is_bounded_evenly_spaced_and_ends_at_the_point() -> None:
    trail = draw.Trail(max_points=16)
    pts = np.stack([np.arange(1000.0), np.zeros(1000)], axis=1)
    for k in range(1000):
        strip = trail.push(pts[k])
        assert len(strip) <= 17
        assert strip[0, 0] == 0 and strip[-1, 0] == k
        assert np.all(np.diff(strip[:, 0]) > 0)
    steps = np.diff(strip[:-1, 0])
    assert np.all(steps == steps[0])  # kept points evenly spaced
    assert len(trail) == 1000


# --------------------------------------------------------------------------- view
def test_view_without_display_prints_the_hint_and_spawns_nothing(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    convert.record_command(argparse.Namespace(dir=str(run_dir)))
    capsys.readouterr()
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)

    def no_spawn(*args: object, **kwargs: object) -> int:
        raise AssertionError("spawned a viewer without a display")

    monkeypatch.setattr(subprocess, "call", no_spawn)
    monkeypatch.setattr(subprocess, "Popen", no_spawn)
    assert view.view_command(argparse.Namespace(dir=str(run_dir))) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    assert f"`rerun {run_dir / 'recording.rrd'}`" in out


def test_view_names_the_installed_rerun_version(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib.metadata

    import rerun as rr

    convert.record_command(argparse.Namespace(dir=str(run_dir)))
    capsys.readouterr()
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    installed = importlib.metadata.version("rerun-sdk")
    assert installed == rr.__version__
    assert view.view_command(argparse.Namespace(dir=str(run_dir))) == 0
    series = ".".join(installed.split(".")[:2])
    assert f"rerun-sdk {installed}: pip install 'rerun-sdk=={series}.*'" in capsys.readouterr().out
    # Another installed version is named as it is, not a version written into the code.
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "9.8.7")
    assert view.view_command(argparse.Namespace(dir=str(run_dir))) == 0
    assert "rerun-sdk 9.8.7: pip install 'rerun-sdk==9.8.*'" in capsys.readouterr().out


def test_view_with_a_display_runs_the_viewer_on_the_file(run_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    convert.record_command(argparse.Namespace(dir=str(run_dir)))
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setenv("DISPLAY", ":0")
    calls: list[list[str]] = []
    assert view.view_command(argparse.Namespace(dir=str(run_dir)), spawn=lambda cmd: calls.append(cmd) or 0) == 0
    assert calls == [[sys.executable, "-m", "rerun", str(run_dir / "recording.rrd")]]


def test_view_without_a_recording_is_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert view.view_command(argparse.Namespace(dir=str(tmp_path)), spawn=lambda cmd: 1 / 0) == 2
    assert "recording.rrd not found" in capsys.readouterr().err


# --------------------------------------------------------------------------- live
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def telemetry(agent: int, step: int, kind: str = "euler-lagrange") -> bytes:
    t = step * 0.1
    return msg.encode(
        msg.Telemetry(
            sender=agent,
            step=step,
            t=t,
            kind=kind,
            x=(np.cos(t) + agent, np.sin(t)),
            v=(0.0, 0.0),
            r=(float(agent), 0.0),
            theta_hat=(0.1 * step, 0.2) if kind == "euler-lagrange" else (),
            tracking_error=0.5 / (1 + step),
            sent=step,
            received=2 * step,
            dropped=0,
        )
    )


def start_recorder(run: str, port: int, out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim.record",
            "live",
            "--run",
            run,
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--out",
            str(out),
            *extra,
        ],
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def stop_group(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=10)


def wait_recorder(session: object, run: str, timeout: float = 10.0) -> None:
    """Wait for the recorder's liveliness token (a publisher's matching status turns true too early)."""
    import zenoh

    deadline = time.monotonic() + timeout
    with session.liveliness().declare_subscriber(  # type: ignore[attr-defined]
        live.recorder_token_key(run), zenoh.handlers.FifoChannel(16), history=True
    ) as sub:
        while (sample := sub.try_recv()) is None or sample.kind != zenoh.SampleKind.PUT:
            assert time.monotonic() < deadline, "the recorder never subscribed"
            time.sleep(0.01)


@pytest.mark.multiprocess
def test_live_recorder_records_counts_rejects_and_stops_on_sigterm(tmp_path: Path) -> None:
    import zenoh

    port, run, out = free_port(), "t-live", tmp_path / "rec"
    with zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{port}"])) as session:
        proc = start_recorder(run, port, out)
        try:
            pub = session.declare_publisher(msg.key(run, 1, "telemetry"))
            wait_recorder(session, run)
            for step in range(20):
                pub.put(telemetry(1, step))
            pub.put(b"\xc1 not msgpack")
            session.put(msg.key(run, 1, "pos"), msg.encode(msg.Position(1, 3, 0.3, (1.0, 2.0))))
            time.sleep(0.5)  # let the samples cross the loopback before the signal
            os.killpg(proc.pid, signal.SIGTERM)
            _, err = proc.communicate(timeout=50)  # it ends on the signal (stopped_by, below), not on a timeout
            assert proc.returncode == 0, err
        finally:
            stop_group(proc)
    stats = json.loads((out / "recorder-stats.json").read_text())
    assert stats["stopped_by"] == "signal"
    assert stats["received"] == 22
    assert stats["rejected"] == {"malformed": 1} and stats["rejected_total"] == 1
    assert stats["by_type"] == {"telemetry": 20, "pos": 1}
    assert stats["by_key"][msg.key(run, 1, "telemetry")] == 21
    assert stats["agents"] == [1]
    rrd = out / "recording.rrd"
    assert rrd.read_bytes()[:4] == RRD_MAGIC
    ents = read_rrd(rrd)
    np.testing.assert_allclose(times(ents["/world/agents/1"]), np.arange(20) * 0.1, atol=1e-9)
    # One agent: r_avg = r_1 = (1, 0) and x_1 = r_1 + (cos t, sin t), so the true error is 1.
    np.testing.assert_allclose(np.array(column(ents["/tracking_error/1"], "Scalars:scalars"))[:, 0], 1.0, rtol=1e-6)
    np.testing.assert_allclose(
        np.array(column(ents["/agent_error/1"], "Scalars:scalars"))[:, 0], 0.5 / (1 + np.arange(20))
    )
    assert np.array(column(ents["/theta_hat/1"], "Scalars:scalars")).shape == (20, 2)
    assert np.array(column(ents["/network/1"], "Scalars:scalars")).shape == (20, 3)
    assert len(column(ents["/world/average"], "Points2D:positions")) == 20
    rates = ents["/messages/1/telemetry"]
    assert draw.WALL_TIMELINE in rates[0].schema.names
    assert sum(v[0] for v in column(rates, "Scalars:scalars")) > 0
    assert "/messages/1/pos" in ents


@pytest.mark.multiprocess
def test_live_recorder_stops_by_itself_when_every_agent_is_done_or_gone(tmp_path: Path) -> None:
    import zenoh

    port, run, out = free_port(), "t-done", tmp_path / "rec"
    with zenoh.open(zenoh_config("router", listen=[f"tcp/127.0.0.1:{port}"])) as session:
        token = session.liveliness().declare_token(msg.alive_key(run, 2))
        proc = start_recorder(run, port, out, "--agents", "2")
        try:
            pub = session.declare_publisher(msg.key(run, 1, "status"))
            wait_recorder(session, run)
            session.put(msg.key(run, 1, "telemetry"), telemetry(1, 0, "single"))
            session.put(msg.key(run, 2, "telemetry"), telemetry(2, 0, "double"))
            pub.put(msg.encode(msg.Status(1, 50, 5.0, "done")))
            time.sleep(0.3)
            assert proc.poll() is None  # agent 2 is still alive
            token.undeclare()
            _, err = proc.communicate(timeout=10)
            assert proc.returncode == 0, err
        finally:
            stop_group(proc)
    stats = json.loads((out / "recorder-stats.json").read_text())
    assert stats["stopped_by"] == "all-done"
    assert stats["agents"] == [1, 2] and stats["final"] == {"1": "done"} and stats["lost"] == [2]
    ents = read_rrd(out / "recording.rrd")
    assert column(ents["/status/1"], "TextLog:text") == [["done"]]
    np.testing.assert_allclose(np.array(column(ents["/world/average"], "Points2D:positions"))[:, 0, :], [[1.5, 0.0]])
    # r_avg = (1.5, 0); x_1 = (2, 0), x_2 = (3, 0).
    np.testing.assert_allclose(column(ents["/tracking_error/1"], "Scalars:scalars"), [[0.5]])
    np.testing.assert_allclose(column(ents["/tracking_error/2"], "Scalars:scalars"), [[1.5]])


def test_live_recorder_without_a_router_fails_cleanly(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim.record",
            "live",
            "--run",
            "x",
            "--connect",
            f"tcp/127.0.0.1:{free_port()}",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        start_new_session=True,
    )
    assert proc.returncode == 1
    assert "cannot open a Zenoh session" in proc.stderr
    assert json.loads((tmp_path / "recorder-stats.json").read_text())["stopped_by"] == "error"


def test_recorder_imports_nothing_heavy() -> None:
    code = (
        "import sys, sim.record.live; heavy = [m for m in ('matplotlib', 'sim.engine.batch', "
        "'sim.results.outputs', 'zenoh', 'rerun') "
        "if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.stdout.strip() == "[]", out.stderr


def test_disk_budget_stops_at_the_size_or_the_disk_reserve(tmp_path: Path) -> None:
    rrd = tmp_path / "recording.rrd"
    assert live.DiskBudget(rrd, max_bytes=100, reserve_bytes=0).exceeded(0.0) is None  # no file yet
    rrd.write_bytes(b"x" * 200)
    budget = live.DiskBudget(rrd, max_bytes=100, reserve_bytes=0, period_s=10.0)
    assert "reached its budget of 0.0001 MB" in (budget.exceeded(1.0) or "")
    assert budget.exceeded(2.0) is None  # looked at again only after period_s
    huge = live.DiskBudget(rrd, max_bytes=1 << 40, reserve_bytes=1 << 60)
    assert "kept for the run's results" in (huge.exceeded(0.0) or "")


@pytest.mark.multiprocess
def test_a_recording_over_its_budget_stops_and_the_summary_says_so(tmp_path: Path) -> None:
    from sim.net.launch import launch

    filt = Path(__file__).resolve().parent.parent / "examples" / "paper-filter.toml"
    # 10 s, not 3: a 3 s lockstep run could be over (every sample queued and then recorded) before the
    # recorder, still importing rerun, first found its file over the budget; coverage then read 1.0.
    sets = ["run.T=10", "run.tail_from=1", "run.telemetry_every=10"]
    summ = launch(filt, sets, out=tmp_path, figure=False, log=lambda m: None, record_max_mb=0.001)
    rec = summ["recording"]
    assert rec["stopped_by"] == "disk-budget" and "reached its budget" in rec["budget"]
    assert rec["coverage"] is not None and rec["coverage"] < 0.99
    assert any("disk budget" in w for w in summ["warnings"]), summ["warnings"]
    assert summ["complete"] is True  # the result is the agents' own files: whole; only the recording is short
    assert read_rrd(tmp_path / "recording.rrd")  # what was recorded reads back


# --------------------------------------------------------------------------- size, disk reserve, write errors
class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_live_recorder_batches_a_30_s_run_into_few_chunks(tmp_path: Path) -> None:
    """Six agents, 300 telemetry samples each, arriving over 30 s of wall time, as a realtime run sends them."""
    clock = FakeClock()
    rrd = tmp_path / "recording.rrd"
    rec = draw.open_recording(rrd, live=True)
    recorder = live.LiveRecorder(rec, "t-size", expected=6, clock=clock)
    kinds = ["single", "single", "double", "double", "euler-lagrange", "euler-lagrange"]
    for step in range(300):
        for agent, kind in enumerate(kinds, start=1):
            recorder.on_sample(msg.key("t-size", agent, "telemetry"), telemetry(agent, step, kind))
        clock.now += 0.1
        recorder.tick()
    recorder.tick(force=True)
    draw.close_recording(rec)
    ents = read_rrd(rrd)
    chunks = sum(len(v) for k, v in ents.items() if not k.startswith("static:"))
    flushes = 30 / live.LiveRecorder.FLUSH_PERIOD_S + 1
    # One chunk per entity and flush (the rates, too): ~7 entities of positions/trails, 4 series per agent, rates.
    entities = len([k for k in ents if not k.startswith("static:")])
    assert chunks <= entities * flushes, (chunks, entities)
    for agent in range(1, 7):
        np.testing.assert_allclose(times(ents[f"/world/agents/{agent}"]), np.arange(300) * 0.1, atol=1e-9)
        assert len(column(ents[f"/tracking_error/{agent}"], "Scalars:scalars")) == 300
        # One trail row per flush, each ending at the agent's position then.
        trail = column(ents[f"/world/trails/{agent}"], "LineStrips2D:strips")
        assert len(trail) <= flushes
        np.testing.assert_allclose(trail[-1][0][-1], [np.cos(29.9) + agent, np.sin(29.9)], rtol=1e-5)
    assert len(column(ents["/world/average"], "Points2D:positions")) == 300
    rate_rows = column(ents["/messages/1/telemetry"], "Scalars:scalars")
    assert len(rate_rows) >= 29 and len(ents["/messages/1/telemetry"]) <= flushes
    assert rrd.stat().st_size < 1_000_000, rrd.stat().st_size


def test_live_recorder_flushes_early_when_an_agent_has_many_rows_waiting(tmp_path: Path) -> None:
    clock = FakeClock()
    rec = draw.open_recording(tmp_path / "recording.rrd")
    recorder = live.LiveRecorder(rec, "t-rows", expected=1, clock=clock)
    recorder.tick()  # the first flush, at t = 0
    for step in range(live.LiveRecorder.MAX_BUFFERED_ROWS):
        recorder.on_sample(msg.key("t-rows", 1, "telemetry"), telemetry(1, step))
    assert len(recorder.agents[1].t) == live.LiveRecorder.MAX_BUFFERED_ROWS
    recorder.tick()  # no time has passed, but the rows are flushed
    assert recorder.agents[1].t == []
    draw.close_recording(rec)


def settings(out: Path, **kw: object) -> live.LiveSettings:
    # A peer with no endpoint: an isolated Zenoh session, no router, no process.
    return live.LiveSettings("t-disk", (), out, mode="peer", **kw)  # type: ignore[arg-type]


def test_below_the_reserve_from_the_start_no_byte_is_recorded(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    stop = __import__("threading").Event()
    stop.set()
    assert live.live(settings(out, reserve_bytes=1 << 60), stop) == 0
    assert not (out / "recording.rrd").exists()
    assert [p.name for p in out.iterdir()] == ["recorder-stats.json"]
    stats = json.loads((out / "recorder-stats.json").read_text())
    assert stats["stopped_by"] == "disk-budget" and "kept for the run's results" in stats["budget"]
    assert stats["telemetry_samples"] == 0 and stats["rrd"] is None and stats["run"] == "t-disk"


def test_a_recording_that_cannot_be_written_says_who_what_and_errno(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    (out / "recording.rrd").mkdir(parents=True)  # rerun cannot create its file where a folder is
    stop = __import__("threading").Event()
    stop.set()
    assert live.live(settings(out, reserve_bytes=0), stop) == 0
    stats = json.loads((out / "recorder-stats.json").read_text())
    assert stats["stopped_by"] == "write-error" and stats["rrd"] is None
    (err,) = stats["write_errors"]
    assert err["who"] == "recorder" and err["what"] == str(out / "recording.rrd")
    assert err["errno"] == "EISDIR" and "Is a directory" in err["error"]


def test_write_failure_finds_the_errno_in_rerun_s_text_or_by_probing(tmp_path: Path) -> None:
    rerun_text = "Failed to write: No space left on device (os error 28)"
    full = live.write_failure(tmp_path / "r.rrd", RuntimeError(rerun_text))
    assert full == {
        "who": "recorder",
        "what": str(tmp_path / "r.rrd"),
        "errno": "ENOSPC",
        "error": f"No space left on device ({rerun_text})",
    }
    # rerun's writer thread only says it stopped: the folder is probed (here it is gone: ENOENT).
    gone = live.write_failure(tmp_path / "gone" / "r.rrd", RuntimeError("File-writer thread shut down prematurely"))
    assert gone["errno"] == "ENOENT" and "prematurely" in gone["error"]
    # ... and where the probe succeeds, no errno is made up.
    fine = live.write_failure(tmp_path / "r.rrd", RuntimeError("File-writer thread shut down prematurely"))
    assert fine["errno"] is None and fine["error"] == "File-writer thread shut down prematurely"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".hetdat-probe")]


def test_a_discard_takes_back_the_samples_it_drops(tmp_path: Path) -> None:
    clock = FakeClock()
    rec = draw.open_recording(tmp_path / "recording.rrd")
    recorder = live.LiveRecorder(rec, "t-drop", expected=1, clock=clock)
    for step in range(5):
        recorder.on_sample(msg.key("t-drop", 1, "telemetry"), telemetry(1, step))
    recorder.tick(force=True)  # flushed: recorded
    for step in range(5, 8):
        recorder.on_sample(msg.key("t-drop", 1, "telemetry"), telemetry(1, step))
    assert recorder.telemetry_samples == 8
    recorder.discard()  # the disk budget was reached: these three never reach the file
    recorder.tick(force=True)
    draw.close_recording(rec)
    assert recorder.telemetry_samples == 5
    assert len(column(read_rrd(tmp_path / "recording.rrd")["/world/agents/1"], "Points2D:positions")) == 5
