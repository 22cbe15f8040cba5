"""Peer to peer, a start that does not come up is started again, once, and reported (``sim.net.start``).

The retry is ``sim.net.start.retry_peer_start`` (``PEER_START_RETRIES``, ``await_start``), reported as
``faults.start_retries``.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

import sim.net.start as sl
from sim.net.launch import launch
from sim.net.processes import RunHandle

FILTER = Path(__file__).resolve().parent.parent / "examples" / "paper-filter.toml"
SHORT = ["run.T=0.3", "run.tail_from=0", "run.timeout_s=5"]

pytestmark = [
    pytest.mark.multiprocess,
    pytest.mark.usefixtures("no_process_left_behind"),
]


def kill_agent_3(handle: RunHandle) -> None:
    """``on_start``: agent 3 dies before it can pass the start barrier."""
    next(c for c in handle.children if c.name == "agent-3").proc.send_signal(signal.SIGKILL)


def run(out: Path) -> dict:
    return launch(
        FILTER, SHORT, out=out, topology="peer", record=False, figure=False, log=lambda m: None, on_start=kill_agent_3
    )


def test_a_peer_start_that_fails_is_started_again_once_and_reported(tmp_path: Path) -> None:
    summ = run(tmp_path)
    assert summ["complete"], summ["processes"]
    (retry,) = summ["faults"]["start_retries"]
    assert retry["attempt"] == 1 and 3 in retry["not_up"]
    assert any("did not pass the start barrier; started again" in w for w in summ["warnings"])
    assert (tmp_path / "logs" / "start-1" / "agent-3.log").is_file()  # the failed start's logs are kept


def test_a_peer_start_that_fails_twice_stops_the_run_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = sl.await_start

    def every_start_fails(agents, log_dir, stop, timeout_s):
        kill_agent_3(RunHandle("", tmp_path, list(agents.values())))
        return real(agents, log_dir, stop, timeout_s)

    monkeypatch.setattr(sl, "await_start", every_start_fails)
    summ = run(tmp_path)
    assert not summ["complete"]
    assert [r["attempt"] for r in summ["faults"]["start_retries"]] == [1, 2]
    assert any("the run was stopped" in w for w in summ["warnings"])
