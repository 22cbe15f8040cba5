"""The run's live recording: starting the recorder, waiting for it, and how much of the run it holds.

Through a router the recorder starts before the agents, which wait (at most 30 s,
:func:`wait_recorder`) for its liveliness token, so it misses nothing; peer to
peer it is a client of the agents' own endpoints, so it starts once they listen.
The summary's ``recording`` (:func:`recording_block`) says how much of the run's
telemetry the recording holds, with a warning when it is short (:func:`recording_warnings`).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.wire.messages import FINISHED
from sim.net.assemble import seconds_since
from sim.net.processes import ONE_WORKER_ENV, Child, spawn
from sim.scenario.model import Scenario

if TYPE_CHECKING:
    from agents.transport.session import Security

COVERAGE_WARN = 0.99
MEASURED_OVER = "telemetry samples recorded, of those the agents published (one per run.telemetry_every steps taken)"


def start_recorder(
    run_id: str,
    eps: list[str],
    out_dir: Path,
    log_dir: Path,
    n_agents: int,
    say: Callable[[str], None],
    security_args: Sequence[str] = (),
) -> Child | None:
    """Start the live recorder (``python -m sim.record live``) on ``eps``; None, with a warning, if it cannot start.

    A recorder that is absent or fails to start is a warning, never the run's failure.
    """
    import importlib.util

    try:
        found = importlib.util.find_spec("sim.record.live") is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        say("hetdat run: warning: no recorder (sim.record.live) installed; running without a recording")
        return None
    cmd = [sys.executable, "-m", "sim.record", "live", "--run", run_id, "--out", str(out_dir)]
    cmd += ["--agents", str(n_agents)]
    for ep in eps:
        cmd += ["--connect", ep]
    cmd += list(security_args)
    try:
        return spawn("recorder", cmd, log_dir, ONE_WORKER_ENV)
    except OSError as exc:
        say(f"hetdat run: warning: cannot start the recorder ({exc}); running without a recording")
        return None


def wait_recorder(
    run_id: str,
    ep: str,
    recorder: Child,
    stop: threading.Event,
    say: Callable[[str], None],
    security: Security | None = None,
) -> None:
    """Wait (at most 30 s) for the recorder's liveliness token, so it misses no message; warn if it never shows."""
    import zenoh

    from agents.transport.session import zenoh_config
    from sim.record.live import recorder_token_key

    key = recorder_token_key(run_id)
    deadline = time.monotonic() + 30.0
    with zenoh.open(zenoh_config("client", [ep], security=security)) as session:
        while not stop.is_set():
            if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
                return
            if not recorder.alive:
                say(f"hetdat run: warning: the recorder exited ({recorder.proc.returncode}): {recorder.tail(3)}")
                return
            if time.monotonic() > deadline:
                say("hetdat run: warning: the recorder is not subscribed after 30 s; starting the agents anyway")
                return
            time.sleep(0.05)


def expected_telemetry(scn: Scenario, processes: dict[str, Any]) -> int:
    """Telemetry samples the agents published: every ``telemetry_every`` steps from 0, of the steps they reached."""
    every, n = scn.run.telemetry_every, scn.run.n_steps
    total = 0
    for p in processes.values():
        k = int(p.get("steps_done", 0))
        # An agent that finished published at steps 0 .. n-1; one stopped at step k published at k too.
        reached = n if p.get("status") in FINISHED else min(n, k + 1)
        total += -(-reached // every)
    return total


def recording_block(
    scn: Scenario, out_dir: Path, run_id: str, processes: dict[str, Any], origin: float
) -> dict[str, Any]:
    """The summary's ``recording``: how much of the run the live recording covers, from ``recorder-stats.json``.

    Keys: ``samples`` (telemetry samples recorded), ``expected`` (published:
    :func:`expected_telemetry`), ``coverage`` (their ratio, None if nothing was
    expected), ``stopped_by`` and ``router_outages`` (the recorder's own
    intervals without a router, ``[start_s, end_s]`` in seconds since the run's
    start, end None if it never came back); ``samples`` is None when the recorder
    left no statistics of this run. ``agents_stepped_until_s`` is when the last agent
    stopped stepping (from ``processes``' ``stepping_s``): a recorder outage after it
    cannot have cost the recording a sample sent before it, only one still in transit.
    """
    expected = expected_telemetry(scn, processes)
    try:
        stats = json.loads((out_dir / "recorder-stats.json").read_text())
    except (OSError, ValueError):
        stats = {}
    block: dict[str, Any] = {"samples": None, "expected": expected, "coverage": None, "measured_over": MEASURED_OVER}
    ends = [p["stepping_s"][1] for p in processes.values() if p.get("stepping_s")]
    block["agents_stepped_until_s"] = max(ends) if ends else None
    block.update({"stopped_by": stats.get("stopped_by"), "router_outages": []})
    if stats.get("budget"):
        block["budget"] = stats["budget"]
    if stats.get("run") != run_id or "telemetry_samples" not in stats:
        return block
    samples = int(stats["telemetry_samples"])
    w0 = float(stats.get("wall_start", origin))
    spans = stats["router_outages"]
    outages = [[seconds_since(w0 + a, origin), seconds_since(None if b is None else w0 + b, origin)] for a, b in spans]
    block.update(samples=samples, router_outages=outages)
    block["coverage"] = round(min(1.0, samples / expected), 4) if expected else None
    return block


def recording_warnings(rec: dict[str, Any]) -> list[str]:
    """A warning when the recording is short of the run, saying why if the recorder knows."""
    if rec["samples"] is None:
        return ["the recorder left no statistics: the recording's coverage of the run is unknown"]
    c = rec["coverage"]
    if c is None or c >= COVERAGE_WARN:
        return []
    why = ""
    until = rec.get("agents_stepped_until_s")
    if rec["router_outages"]:
        spans = ", ".join(
            (f"from t = {max(a, 0.0):g} to {b:g} s" if b is not None else f"from t = {max(a, 0.0):g} s on")
            + (" (since before the run started)" if a < 0 else "")
            + (f" (after the agents stopped stepping at t = {until:g} s)" if until is not None and a > until else "")
            for a, b in rec["router_outages"]
        )
        why = f"; the recorder had no router {spans}"
    elif rec.get("budget"):
        why = f"; the recorder stopped at its disk budget: {rec['budget']}"
    elif rec["stopped_by"] != "all-done":
        why = f"; the recorder stopped by {rec['stopped_by']}"
    n = f"{rec['samples']} of the {rec['expected']} telemetry samples the agents published"
    return [f"the recording covers {100 * c:.0f} % of the run ({n}){why}"]
