"""A run's child processes: each in its own process group, with its log, reaped at once, stopped by group.

Children get SIGTERM if the launcher itself dies (``PR_SET_PDEATHSIG`` on Linux), so
no process outlives a run; :func:`stop_children` sends SIGTERM to each group, then
SIGKILL after a grace period.
"""

from __future__ import annotations

import ctypes
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from sim.net.ports import host_port
from sim.scenario.fields import ScenarioError

STOP_GRACE_S = 1.2  # SIGTERM -> SIGKILL for agents and recorder; the router gets the rest of the 2 s
# Zenoh's thread pools (ZENOH_RUNTIME) for every process of a run (router, agents, recorder), unless
# the caller's environment sets its own: every pool handed over to one worker thread, since small
# messages on a few links need no more and extra workers only add wake-ups (docs/decisions.md).
ONE_WORKER_ZENOH_RUNTIME = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"
)
ONE_WORKER_ENV = {"ZENOH_RUNTIME": ONE_WORKER_ZENOH_RUNTIME}  # spawn()'s env_defaults for those processes


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@dataclass
class Child:
    """A child process in its own process group, with its log file."""

    name: str
    proc: subprocess.Popen
    log: Path
    exited_at: float = math.nan  # wall-clock time it ended, as its reaper saw it

    def _reap(self) -> None:
        self.proc.wait()
        self.exited_at = time.time()

    @property
    def alive(self) -> bool:
        """Whether it is still running."""
        return self.proc.poll() is None

    def tail(self, n: int = 5) -> str:
        """Return the last ``n`` lines of its log, for error messages."""
        try:
            lines = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


@dataclass
class RunHandle:
    """What :func:`sim.net.launch.launch` started, for tests and benchmarks that look inside."""

    run_id: str
    out: Path
    children: list[Child] = field(default_factory=list)


def child_env(env_defaults: dict[str, str] | None = None) -> dict[str, str]:
    """A child's environment: ``env_defaults`` where this process's environment does not set them, unbuffered."""
    return {**(env_defaults or {}), **os.environ, "PYTHONUNBUFFERED": "1"}


def spawn(name: str, cmd: list[str], log_dir: Path, env_defaults: dict[str, str] | None = None) -> Child:
    """Start ``cmd`` in a new session (its own process group), output to ``log_dir/<name>.log``.

    ``env_defaults`` are environment variables set for the child unless this
    process's environment already sets them.
    """
    log = log_dir / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            env=child_env(env_defaults),
        )
    child = Child(name, proc, log)
    # Waited on at once, so the time an agent died is known to the millisecond (agent loss is timed from it).
    threading.Thread(target=child._reap, name=f"reap-{name}", daemon=True).start()
    return child


def stop_children(children: Sequence[Child], grace: float) -> None:
    """SIGTERM every child's process group, wait up to ``grace`` s, then SIGKILL what is left, and reap."""
    for c in children:
        _signal_group(c, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for c in children:
        try:
            c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for c in children:
        _signal_group(c, signal.SIGKILL)  # also reaps grandchildren left in the group
        try:
            c.proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:  # pragma: no cover - a process that survives SIGKILL
            pass


def _signal_group(c: Child, sig: int) -> None:
    try:
        os.killpg(c.proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def wait_listening(ep: str, child: Child, timeout: float) -> None:
    """Wait until ``ep`` accepts TCP connections; ScenarioError if the child dies or time runs out."""
    host, port = host_port(ep)
    deadline = time.monotonic() + timeout
    while True:
        if not child.alive:
            raise ScenarioError(
                f"{child.name} exited ({child.proc.returncode}) before listening on {ep}: {child.tail()}"
            )
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise ScenarioError(
                    f"{child.name} is not listening on {ep} after {timeout:g} s: {child.tail()}"
                ) from None
            time.sleep(0.02)
