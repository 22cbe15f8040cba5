"""The parts of a networked run, each alone: options, run folder, the processes' teardown, the start retry."""

from __future__ import annotations

import json
import os
import stat
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

import sim.net.start as start_mod
from sim.net import launch as launch_mod
from sim.net.folder import PRIVATE_MODE, RUN_MANIFEST, RunFolder, begin_run, prepare_run_folder
from sim.net.lifecycle import RunProcesses
from sim.net.options import SECURE_DEFAULT, RunOptions
from sim.net.processes import Child, spawn
from sim.net.start import PEER_START_RETRIES, retry_peer_start, start_retry_notes
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parent.parent
FILTER = ROOT / "examples" / "paper-filter.toml"


# --------------------------------------------------------------------------- options
def test_options_take_launchs_keywords_and_defaults() -> None:
    opts = RunOptions(FILTER, ["run.T=1"], out="x", topology="peer", record=False)
    assert opts.overrides == ("run.T=1",) and opts.peer and not opts.record
    assert opts.router_listen == "tcp/127.0.0.1:0" and opts.router_restarts == 1 and opts.figure
    assert opts.authenticated is SECURE_DEFAULT
    with pytest.raises(AttributeError):
        opts.topology = "router"  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"topology": "mesh"}, "--topology 'mesh'"), ({"tls": True, "secure": False}, "--tls: not with --insecure")],
)
def test_options_reject_what_launch_rejected(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ScenarioError, match=match):
        RunOptions(FILTER, **kw)


def test_options_say_how_the_run_is_protected() -> None:
    assert RunOptions(FILTER, secure=False).security_label == "none"
    assert RunOptions(FILTER, secure=True).security_label == "usrpwd+acl"
    assert RunOptions(FILTER, tls=True).security_label == "usrpwd+mtls+acl"
    assert RunOptions(FILTER, tls=True, topology="peer").security_label == "usrpwd+mtls"
    said: list[str] = []
    RunOptions(FILTER, log=said.append).say("hello")
    assert said == ["hello"]


def test_launch_builds_the_options_from_its_keywords(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[RunOptions] = []
    monkeypatch.setattr(launch_mod, "run", lambda opts: seen.append(opts) or {"ok": True})
    assert launch_mod.launch(FILTER, ["run.T=1"], topology="peer", record_max_mb=5) == {"ok": True}
    assert seen == [RunOptions(FILTER, ("run.T=1",), topology="peer", record_max_mb=5)]
    with pytest.raises(TypeError):
        launch_mod.launch(FILTER, no_such_option=1)
    with pytest.raises(ScenarioError, match="--topology"):
        launch_mod.launch(FILTER, topology="mesh")


# --------------------------------------------------------------------------- run folder
def test_the_run_folder_is_made_cleared_of_old_agent_files_and_has_a_manifest(tmp_path: Path) -> None:
    scn = load(FILTER)
    (tmp_path / "agents").mkdir()
    for name in ("agent-1.npz", "agent-2.part-000003.msgpack", "keep.txt"):
        (tmp_path / "agents" / name).write_text("old")
    opts = RunOptions(FILTER, ["run.T=1"], out=tmp_path, topology="peer")
    folder = prepare_run_folder(opts, scn, "r-1")
    kept = ["agent-1.npz", "agent-2.part-000003.msgpack", "keep.txt"]
    assert sorted(p.name for p in folder.agents.iterdir()) == kept  # nothing removed before the run has its router
    assert not (tmp_path / RUN_MANIFEST).exists()
    begin_run(folder, opts, "r-1")
    assert folder == RunFolder(tmp_path, tmp_path / "agents", tmp_path / "logs")
    assert folder.logs.is_dir() and folder.secrets == tmp_path / "secrets"
    assert sorted(p.name for p in folder.agents.iterdir()) == ["keep.txt"]
    body = json.loads((tmp_path / RUN_MANIFEST).read_text())
    assert body["scenario"] == str(FILTER.resolve()) and body["overrides"] == ["run.T=1"]
    assert body["run_id"] == "r-1" and body["topology"] == "peer"


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.fixture
def umask_027() -> Any:
    """The process's umask set to 027 for the test (0640 files, 0750 folders), then put back."""
    old = os.umask(0o027)
    try:
        yield
    finally:
        os.umask(old)


@pytest.mark.usefixtures("umask_027")
@pytest.mark.parametrize(
    ("secure", "share", "want"), [(True, False, PRIVATE_MODE), (True, True, 0o750), (False, False, 0o750)]
)
def test_a_secure_run_folder_is_private_unless_shared(tmp_path: Path, secure: bool, share: bool, want: int) -> None:
    from sim.net.credentials import write_secrets

    scn = load(FILTER)
    out = tmp_path / "run"
    opts = RunOptions(FILTER, out=out, secure=secure, share=share)
    folder = prepare_run_folder(opts, scn, "r")
    assert mode(out) == want and mode(folder.logs) == 0o750 and mode(folder.agents) == 0o750
    begin_run(folder, opts, "r")
    assert mode(out / RUN_MANIFEST) == 0o600  # private in every run
    if secure:
        sec = write_secrets(scn, "r", folder.secrets)
        assert mode(sec.folder) == 0o700 and {mode(p) for p in sec.folder.iterdir()} == {0o600}


def test_an_existing_out_folder_is_made_private_and_given_its_mode_back_when_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    os.chmod(out, 0o755)
    (out / "summary.json").write_text("an earlier run's")
    (out / RUN_MANIFEST).write_text("an earlier run's")
    folder = prepare_run_folder(RunOptions(FILTER, out=out), load(FILTER), "r")
    assert mode(out) == PRIVATE_MODE and folder.mode_before == 0o755
    (folder.logs / "router.log").write_text("Address already in use")
    (folder.secrets).mkdir()
    (folder.secrets / "users").write_text("x")
    folder.discard()
    assert mode(out) == 0o755
    assert sorted(p.name for p in out.iterdir()) == ["logs", RUN_MANIFEST, "summary.json"]  # the earlier run's
    assert (out / RUN_MANIFEST).read_text() == "an earlier run's" and not list((out / "logs").iterdir())


def test_a_refused_run_in_a_new_folder_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    folder = prepare_run_folder(RunOptions(FILTER, out=out), load(FILTER), "r")
    (folder.logs / "router.log").write_text("Address already in use")
    folder.discard()
    assert not out.exists() and folder.made[0] == out


# --------------------------------------------------------------------------- the processes' teardown
def _procs(tmp_path: Path) -> RunProcesses:
    folder = RunFolder(tmp_path, tmp_path / "agents", tmp_path / "logs")
    folder.logs.mkdir(parents=True)
    opts = RunOptions(FILTER, out=tmp_path, record=False, secure=False, log=lambda m: None)
    return RunProcesses(load(FILTER), opts, folder, "r", None, threading.Event())


@pytest.mark.usefixtures("no_process_left_behind")
def test_leaving_on_an_exception_stops_every_child_and_lets_it_through(tmp_path: Path) -> None:
    procs = _procs(tmp_path)
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    with pytest.raises(KeyboardInterrupt), procs:
        for name in ("agent-1", "agent-2"):
            procs.handle.children.append(spawn(name, sleeper, procs.folder.logs))
        raise KeyboardInterrupt
    assert not any(c.alive for c in procs.handle.children)


@pytest.mark.usefixtures("no_process_left_behind")
def test_leaving_an_interrupted_run_stops_what_still_runs(tmp_path: Path) -> None:
    procs = _procs(tmp_path)
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    with procs:
        procs.handle.children.append(spawn("agent-1", sleeper, procs.folder.logs))
        procs.interrupted = True
    assert not procs.handle.children[0].alive


def test_leaving_before_anything_started_does_nothing(tmp_path: Path) -> None:
    with _procs(tmp_path) as procs:
        pass
    assert procs.handle.children == [] and procs.router is None


# --------------------------------------------------------------------------- the start retry
class FakeStart:
    """What :func:`retry_peer_start` uses of :class:`RunProcesses`: agents, folder, stop, say, restart and stop."""

    def __init__(self, tmp_path: Path) -> None:
        self.scn = load(FILTER, ["run.timeout_s=1"])
        self.folder = RunFolder(tmp_path, tmp_path, tmp_path)
        self.stop = threading.Event()
        self.agents: dict[int, Child] = {}
        self.start_retries: list[dict[str, Any]] = []
        self.said: list[str] = []
        self.restarts: list[int] = []
        self.stopped = False

    def say(self, m: str) -> None:
        self.said.append(m)

    def restart_agents(self, attempt: int) -> None:
        self.restarts.append(attempt)

    def stop_running(self) -> None:
        self.stopped = True


def test_a_start_that_does_not_come_up_is_made_again_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    answers = iter([[3], []])
    monkeypatch.setattr(start_mod, "await_start", lambda *a: next(answers))
    monkeypatch.setattr(start_mod, "start_details", lambda agent_dir, agents, ids: {str(i): "hung" for i in ids})
    procs = FakeStart(tmp_path)
    retry_peer_start(procs)  # type: ignore[arg-type]
    assert procs.restarts == [1] and not procs.stopped
    assert procs.start_retries == [{"attempt": 1, "not_up": [3], "details": {"3": "hung"}}]
    assert start_retry_notes(procs.start_retries) == [
        "start 1: agent(s) [3] did not pass the start barrier; started again"
    ]


def test_a_start_that_fails_every_time_is_stopped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(start_mod, "await_start", lambda *a: [2])
    monkeypatch.setattr(start_mod, "start_details", lambda agent_dir, agents, ids: {})
    procs = FakeStart(tmp_path)
    retry_peer_start(procs)  # type: ignore[arg-type]
    assert procs.stopped and procs.restarts == list(range(1, PEER_START_RETRIES + 1))
    assert [r["attempt"] for r in procs.start_retries] == list(range(1, PEER_START_RETRIES + 2))
    assert start_retry_notes(procs.start_retries)[-1].endswith("; the run was stopped")


def test_hetdat_run_share_reaches_the_options(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import sim.net.commands as commands_mod
    from sim.cli import build_parser

    seen: list[dict[str, Any]] = []

    def fake_launch(scenario: Any, overrides: Any, **kw: Any) -> dict[str, Any]:
        seen.append(kw)
        raise ScenarioError("stop here")

    monkeypatch.setattr(commands_mod, "launch", fake_launch)
    for extra, want in (([], False), (["--share"], True)):
        args = build_parser().parse_args(["run", str(FILTER), "--out", str(tmp_path), *extra])
        with pytest.raises(ScenarioError):
            commands_mod.run_command(args)
        assert seen[-1]["share"] is want
