"""Peer to peer, the start with its retry: a start whose agents do not all pass the start barrier is made again.

Zenoh can wedge a peer while its links come up (:data:`agents.transport.session.PEER_RETRY`),
and a listen port can be taken, so a start that does not come up is never left to
hang: it is stopped and started again, on fresh ports, :data:`PEER_START_RETRIES`
time(s), and reported in the summary's ``faults.start_retries``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.node.startline import parse_up_line
from agents.wire.agentfile import load_agent_file
from sim.net.processes import Child

if TYPE_CHECKING:
    from sim.net.lifecycle import RunProcesses

PEER_START_RETRIES = 1


def retry_peer_start(procs: RunProcesses) -> None:
    """Wait until the agents of ``procs`` pass the start barrier; start them again, or stop them, if they do not.

    Each start that did not come up is one entry of ``procs.start_retries``
    (``attempt``, ``not_up``: the ids, ``details``: :func:`start_details`).
    """
    retries = procs.start_retries
    while True:
        not_up = await_start(procs.agents, procs.folder.logs, procs.stop, procs.scn.run.timeout_s)
        if not not_up:
            return
        details = start_details(procs.folder.agents, procs.agents, not_up)
        final = len(retries) >= PEER_START_RETRIES
        retries.append({"attempt": len(retries) + 1, "not_up": not_up, "details": details})
        if final:
            procs.say(f"hetdat run: agent(s) {not_up} did not pass the start barrier again; stopping the run")
            procs.stop_running()
            return
        procs.say(f"hetdat run: agent(s) {not_up} did not pass the start barrier; starting the agents again, once")
        procs.restart_agents(len(retries))


def start_retry_notes(retries: Sequence[dict[str, Any]]) -> list[str]:
    """The summary's warning for each start that did not come up: started again, or the run was stopped."""
    return [
        f"start {r['attempt']}: agent(s) {r['not_up']} did not pass the start barrier"
        + ("; started again" if r["attempt"] <= PEER_START_RETRIES else "; the run was stopped")
        for r in retries
    ]


def await_start(agents: dict[int, Child], log_dir: Path, stop: threading.Event, timeout_s: float) -> list[int]:
    """Peer to peer: wait until every agent says it passed the start barrier; the ids of those that did not.

    An agent that has not said so is given up on once another agent has failed (it
    gives up on the barrier after ``timeout_s`` itself), or after ``timeout_s`` plus
    15 s in all (a whole mesh that hangs, where no agent gets as far as failing).
    Agents that ended well (a zero-step run) count as up; a stop request returns at once.
    """
    deadline = time.monotonic() + timeout_s + 15.0
    up: set[int] = set()
    while not stop.wait(0.05):
        for i, c in agents.items():
            if i not in up:
                try:
                    said = parse_up_line(c.log.read_text(errors="replace")) is not None
                except OSError:
                    said = False
                if said or c.proc.poll() == 0:
                    up.add(i)
        if len(up) == len(agents):
            return []
        failed = any(c.proc.poll() not in (None, 0) for c in agents.values())
        if failed or time.monotonic() > deadline:
            return sorted(set(agents) - up)
    return []


def start_details(agent_dir: Path, agents: dict[int, Child], ids: Sequence[int]) -> dict[str, str]:
    """What each agent of ``ids`` said of its failed start: its file's detail, or the last line of its log."""
    out: dict[str, str] = {}
    for i in ids:
        f = load_agent_file(agent_dir, i)
        detail = str(f.get("detail", "")) if f is not None else ""
        out[str(i)] = detail or ("still running (hung)" if agents[i].alive else agents[i].tail(1))
    return out
