"""What one networked run is asked to do: :class:`RunOptions`, the keywords of :func:`sim.net.launch.launch`."""

from __future__ import annotations

import re
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from sim.scenario.fields import ScenarioError

if TYPE_CHECKING:
    from sim.net.processes import RunHandle

TOPOLOGIES = ("router", "peer")
# Authenticated runs with the router's access control, unless --insecure: its cost is small (docs/decisions.md).
SECURE_DEFAULT = True
_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_run_id(run_id: str, flag: str = "--run-id") -> str:
    """Return ``run_id`` if it is one key chunk (letters, digits, ``_ . -``); else a ScenarioError naming ``flag``."""
    if not _RUN_ID.match(run_id or ""):
        raise ScenarioError(f"{flag} {run_id!r}: use letters, digits, '_', '.' or '-' (it is one key chunk)")
    return run_id


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class RunOptions:
    """The options of one networked run (:func:`sim.net.launch.launch` takes them as keywords).

    Attributes
    ----------
    scenario : str or Path
    overrides : sequence of str
        ``--set`` items, passed on to every agent.
    out : str or Path, optional
        Output folder (default ``out/<name>-run``).
    topology : {"router", "peer"}
    run_id : str, optional
        Key prefix; default a fresh random id.
    router_listen : str
        Router endpoint; port 0 picks a free port.
    record : bool
        Start the recorder.
    stop : threading.Event, optional
        Set to stop the run early (the command line sets it on SIGINT/SIGTERM).
    figure : bool
        Write ``trajectories.png``.
    on_start : callable, optional
        Called with the :class:`~sim.net.processes.RunHandle` once every child is started.
    log : callable, optional
        Progress and warnings (default: stderr).
    progress : bool
        Show the slowest agent's step on stderr while the run goes (:mod:`sim.net.progress`).
    secure : bool, optional
        Authenticate every process and, through the router, enforce the run's
        access control (:func:`sim.net.credentials.write_secrets`, secrets in
        ``out/secrets``). Default :data:`SECURE_DEFAULT`. Peer to peer there is
        no router to enforce it: every link is authenticated (each agent admits
        the run's users), and any agent may publish anything.
    tls : bool
        Mutual TLS on every link as well (implies ``secure``).
    router_restarts : int
        How many times a router that dies during the run is restarted on the
        same endpoint with the same configuration (:class:`sim.net.router.RouterSupervisor`); 0: never.
    record_max_mb : float, optional
        The recording's size budget (the recorder's ``--max-mb``; default 1024):
        it stops recording there, or when the disk is nearly full, and the
        summary's ``recording`` says so.
    share : bool
        Leave the run's folder to the umask (``hetdat run --share``); otherwise a
        secure run's folder is 0700 (:func:`sim.net.folder.prepare_run_folder`).

    Raises
    ------
    ScenarioError
        For a topology not in :data:`TOPOLOGIES`, or ``tls`` with ``secure=False``.
    """

    scenario: str | Path
    overrides: Sequence[str] = ()
    out: str | Path | None = None
    topology: str = "router"
    run_id: str | None = None
    router_listen: str = "tcp/127.0.0.1:0"
    record: bool = True
    stop: threading.Event | None = None
    figure: bool = True
    force: bool = False  # try a team the machine likely cannot run (sim.scenario.budget.check_team)
    on_start: Callable[[RunHandle], None] | None = None
    log: Callable[[str], None] | None = None
    progress: bool = False
    secure: bool | None = None
    tls: bool = False
    router_restarts: int = 1
    record_max_mb: float | None = None
    share: bool = False

    def __post_init__(self) -> None:
        """Check the topology and the security flags, as the run did before it loaded the scenario."""
        object.__setattr__(self, "overrides", tuple(self.overrides))  # frozen: a caller's list cannot change it
        if self.topology not in TOPOLOGIES:
            raise ScenarioError(f"--topology {self.topology!r}: allowed: {', '.join(TOPOLOGIES)}")
        if self.tls and self.secure is False:
            raise ScenarioError("--tls: not with --insecure (TLS runs authenticate every process)")

    @property
    def authenticated(self) -> bool:
        """Whether every process authenticates: ``tls``, else ``secure``, else :data:`SECURE_DEFAULT`."""
        return self.tls or (SECURE_DEFAULT if self.secure is None else self.secure)

    @property
    def say(self) -> Callable[[str], None]:
        """Where progress and warnings go: ``log``, or stderr."""
        return self.log or _stderr

    @property
    def peer(self) -> bool:
        """Whether the agents connect to each other (no router)."""
        return self.topology == "peer"

    @property
    def security_label(self) -> str:
        """The summary's ``network.security``: user/password, mutual TLS and the router's ACL, joined by ``+``."""
        secure = self.authenticated
        parts = ["usrpwd"] * bool(secure) + ["mtls"] * self.tls + ["acl"] * (bool(secure) and not self.peer)
        return "+".join(parts) or "none"
