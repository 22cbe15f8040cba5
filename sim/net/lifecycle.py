"""The processes of one networked run, started in order and torn down on leaving: :class:`RunProcesses`.

Each child runs in its own process group (``start_new_session=True``):

- a router, ``hetdat router --listen ENDPOINT`` (``--topology router``, the
  default), or none (``--topology peer``: every agent listens on its own loopback
  port and connects to the agents started before it);
- one ``hetdat agent SCENARIO --id I`` per agent;
- the recorder ``python -m sim.record live`` (unless ``record`` is off), before
  the agents through a router, once they listen peer to peer (:mod:`sim.net.recording`).

Leaving the ``with`` block stops them all: an exception (Ctrl-C included) stops
every child at once; an interrupted run stops the agents and recorder within
:data:`~sim.net.processes.STOP_GRACE_S`, then the router; a finished run first
gives the recorder a moment to end by itself.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

from agents.wire.agentfile import agent_path, parts_of
from sim.net.cmdline import agent_argv
from sim.net.credentials import LAUNCHER_USER, RECORDER_USER, RunSecrets
from sim.net.folder import RunFolder, begin_run, clear_agent_files
from sim.net.options import RunOptions
from sim.net.ports import peer_endpoints
from sim.net.processes import ONE_WORKER_ENV, STOP_GRACE_S, Child, RunHandle, spawn, stop_children, wait_listening
from sim.net.recording import start_recorder, wait_recorder
from sim.net.router import RouterSupervisor, start_router
from sim.scenario.model import Scenario


class RunProcesses:
    """The router, recorder and agents of one run; a context manager whose exit is the teardown.

    Parameters
    ----------
    scn : Scenario
    opts : RunOptions
    folder : RunFolder
    run_id : str
    secrets : RunSecrets, optional
        The run's credentials (None: an insecure run).
    stop : threading.Event
        Set to stop the run early.

    Attributes
    ----------
    handle : RunHandle
        Every child started (a start made again replaces its ``children``).
    agents : dict of int to Child
    recorder : Child or None
    supervisor : RouterSupervisor or None
    interrupted : bool
        Whether :meth:`wait` was stopped by ``stop``.
    start_retries : list of dict
        The peer starts that did not come up (:func:`sim.net.start.retry_peer_start`).
    """

    def __init__(
        self,
        scn: Scenario,
        opts: RunOptions,
        folder: RunFolder,
        run_id: str,
        secrets: RunSecrets | None,
        stop: threading.Event,
    ) -> None:
        self.scn, self.opts, self.folder, self.run_id = scn, opts, folder, run_id
        self.secrets, self.stop = secrets, stop
        self.say: Callable[[str], None] = opts.say
        self.handle = RunHandle(run_id, folder.out)
        self.router: Child | None = None
        self.supervisor: RouterSupervisor | None = None
        self.recorder: Child | None = None
        self.agents: dict[int, Child] = {}
        self.interrupted = False
        self.close_progress: Callable[[], None] | None = None
        self.start_retries: list[dict[str, Any]] = []
        self.launcher_security = secrets.security(LAUNCHER_USER) if secrets is not None else None
        self.proto = "tls" if opts.tls else "tcp"
        self.mode = "peer" if opts.peer else "client"
        self.agent_eps: dict[int, tuple[list[str], list[str]]] = {}
        self.recorder_eps: list[str] = []
        self._sets = [a for o in opts.overrides for a in ("--set", o)]
        self._scenario_path = str(Path(opts.scenario).resolve())

    # ----------------------------------------------------------------- starting
    def start(self) -> None:
        """Start the router (and its supervisor), begin the run's folder, start the recorder; then the agents."""
        if not self.opts.peer:
            self._start_router()
        else:
            self.agent_eps, self.recorder_eps = peer_endpoints(self.scn.ids, self.proto)
        begin_run(self.folder, self.opts, self.run_id)  # not before: a run refused its port leaves --out alone
        if self.opts.record and not self.opts.peer:
            self.recorder = self._start_recorder()
            if self.recorder is not None:
                wait_recorder(
                    self.run_id, self.recorder_eps[0], self.recorder, self.stop, self.say, self.launcher_security
                )
        self.start_agents()

    def _start_router(self) -> None:
        router_args = self.secrets.router_args() if self.secrets else ()
        self.router, router_ep = start_router(self.opts.router_listen, self.folder.logs, router_args, self.opts.tls)
        self.handle.children.append(self.router)
        self.supervisor = RouterSupervisor(
            self.router,
            router_ep,
            self.folder.logs,
            router_args,
            self.opts.tls,
            self.opts.router_restarts,
            self.handle,
            self.say,
        )
        self.agent_eps = {i: ([router_ep], []) for i in self.scn.ids}
        self.recorder_eps = [router_ep]

    def _start_recorder(self) -> Child | None:
        args = self.secrets.args(RECORDER_USER) if self.secrets is not None else []
        if self.opts.record_max_mb is not None:
            args += ["--max-mb", repr(float(self.opts.record_max_mb))]
        rec = start_recorder(
            self.run_id, self.recorder_eps, self.folder.out, self.folder.logs, len(self.scn.ids), self.say, args
        )
        if rec is not None:
            self.handle.children.append(rec)
        return rec

    def start_agents(self) -> None:
        """Start every agent; peer to peer, then the recorder and the progress line once the agents listen."""
        for i in self.scn.ids:
            connect, listen = self.agent_eps[i]
            cmd = agent_argv(
                self._scenario_path, self._sets, i, self.run_id, str(self.folder.agents), self.mode, connect, listen,
                self.secrets,
            )  # fmt: skip
            self.agents[i] = spawn(f"agent-{i}", cmd, self.folder.logs, ONE_WORKER_ENV)
            self.handle.children.append(self.agents[i])
        peer, record = self.opts.peer, self.opts.record
        if peer and (record or self.opts.progress):
            # The recorder and the progress line are clients of the agents' own endpoints:
            # the agents must listen first.
            for i, ep in zip(self.scn.ids, self.recorder_eps, strict=True):
                wait_listening(ep, self.agents[i], timeout=30.0)
        if record and peer:
            self.recorder = self._start_recorder()
        if self.opts.progress:
            from sim.net.progress import watch

            label = f"{self.scn.name}, slowest agent"
            self.close_progress = watch(
                self.run_id, self.recorder_eps, self.scn.ids, self.scn.run.n_steps, label, self.launcher_security
            )

    def restart_agents(self, attempt: int) -> None:
        """Stop every child, keep their logs in ``logs/start-<attempt>/``, and start the agents on fresh ports."""
        if self.close_progress is not None:
            self.close_progress()
            self.close_progress = None
        stop_children(self.handle.children, STOP_GRACE_S)
        attempt_dir = self.folder.logs / f"start-{attempt}"
        attempt_dir.mkdir(exist_ok=True)
        for f in self.folder.logs.glob("*.log"):
            f.replace(attempt_dir / f.name)
        clear_agent_files(self.folder.agents)
        self.handle.children.clear()
        self.recorder = None
        self.agent_eps, self.recorder_eps = peer_endpoints(self.scn.ids, self.proto)
        self.start_agents()

    def stop_running(self) -> None:
        """Stop every child still running (a run given up on)."""
        stop_children([c for c in self.handle.children if c.alive], STOP_GRACE_S)

    # ----------------------------------------------------------------- waiting
    def wait(self) -> bool:
        """Wait for the agents (and any that rejoined); return (and keep in :attr:`interrupted`) whether stopped."""
        scn = self.scn
        go_on = scn.run.on_agent_loss == "continue"
        self.interrupted = wait_agents(self.agents, self.stop, scn.run.timeout_s, self.folder.agents, go_on)
        if not self.interrupted:
            wait_rejoined(self.folder.agents, scn, self.stop)
        return self.interrupted

    # ----------------------------------------------------------------- teardown
    def __enter__(self) -> RunProcesses:
        """Return itself; nothing is started until :meth:`start`."""
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """Stop every child by process group; on an exception (Ctrl-C too) at once, and let it propagate."""
        if exc_type is not None:
            if self.supervisor is not None:
                self.supervisor.close()  # before the router is stopped, or it would be restarted
            stop_children(self.handle.children, STOP_GRACE_S)
        self._teardown()

    def _teardown(self) -> None:
        router_gone = self.supervisor is not None and self.supervisor.gone
        router = self.router
        if self.supervisor is not None:
            router = self.router = self.supervisor.close()
        if self.close_progress is not None:
            self.close_progress()
        children = self.handle.children
        if not self.interrupted and not children:
            return
        if not self.interrupted:
            # Without its router the recorder cannot hear the agents finish: stop it now.
            rec = self.recorder
            if rec is not None and rec.alive and not router_gone:
                try:
                    rec.proc.wait(timeout=5.0)  # it stops by itself once every agent is done
                except subprocess.TimeoutExpired:
                    self.say("hetdat run: warning: the recorder did not stop by itself; stopping it")
        stop_children([c for c in children if c is not router], STOP_GRACE_S)
        if router is not None:
            stop_children([router], 0.5)


def wait_agents(
    agents: dict[int, Child], stop: threading.Event, timeout_s: float, agent_dir: Path, go_on: bool = False
) -> bool:
    """Wait for every agent to exit; True if stopped by ``stop``. Agents left hanging after a failure are ended.

    After an agent failed, the others are given ``timeout_s`` (plus 5 s) to end
    by themselves; with ``go_on`` (``run.on_agent_loss = "continue"``) they go on
    without it, and are ended only once none of them has flushed its file (about
    once a second while it steps) for that long.
    """
    failed_at: float | None = None
    while any(c.alive for c in agents.values()):
        if stop.wait(0.05):
            return True
        now = time.monotonic()
        if failed_at is None and any(c.proc.returncode not in (None, 0) for c in agents.values()):
            failed_at = now
        if failed_at is not None and now - failed_at > timeout_s + 5.0:
            if go_on and _flushed_within(agent_dir, timeout_s + 5.0):
                failed_at = now - 5.0  # still stepping: look again in a while
                continue
            stop_children([c for c in agents.values() if c.alive], STOP_GRACE_S)
    return False


def wait_rejoined(agent_dir: Path, scn: Scenario, stop: threading.Event) -> None:
    """Wait (up to ``run.timeout_s``) for the whole files of agents not started here that still flush parts.

    An agent that rejoined a realtime run (``hetdat agent --rejoin``) is not a
    child of the launcher; it ends with the others, and its whole file follows.
    """
    deadline = time.monotonic() + scn.run.timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        busy = [
            i
            for i in scn.ids
            if not agent_path(agent_dir, i).exists()
            and any(time.time() - _mtime(p) < 2.0 for _, p in parts_of(agent_dir, i))
        ]
        if not busy:
            return
        time.sleep(0.1)


def _flushed_within(agent_dir: Path, seconds: float) -> bool:
    """Whether any agent file in ``agent_dir`` was written in the last ``seconds``."""
    cutoff = time.time() - seconds
    return any(_mtime(p) > cutoff for p in agent_dir.glob("agent-*"))


def _mtime(p: Path) -> float:
    """When ``p`` was last written; 0 if it is gone (an agent's parts go when its whole file is written)."""
    try:
        return p.stat().st_mtime
    except OSError:
        return 0.0
