"""The run's Zenoh router: started, confirmed by its own log line, watched and restarted once if it dies.

The router is confirmed by its own log line (:func:`wait_router`), not by a
connection to its port: a fixed ``--router-listen`` port that another process
holds (another run's router, say) is one line and exit 2, where it used to let
the agents join that other router; port 0 picks a free port and retries.
Every client reconnects to its router by itself (:func:`agents.transport.session.zenoh_config`);
if the router dies during the run, :class:`RouterSupervisor` restarts it on the
same endpoint with the same credentials and ACL.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from sim.net.assemble import seconds_since
from sim.net.cmdline import hetdat_argv
from sim.net.ports import host_port, port_holder, resolve_endpoint
from sim.net.processes import ONE_WORKER_ENV, Child, RunHandle, spawn, stop_children
from sim.scenario.fields import ScenarioError


class PortTaken(ScenarioError):
    """The router could not listen: another process holds the port."""


def wait_router(ep: str, child: Child, timeout: float) -> None:
    """Wait until the router ``child`` says it listens on ``ep``; PortTaken or ScenarioError if it cannot.

    A TCP connection to the port is no proof: with the port taken, it reaches the
    process that holds it (another run's router, say) while ours has exited with
    "address in use". So the proof is our own router's log line, printed once
    zenoh has bound its listeners (``router.server.LISTENING``).
    """
    from router.server import LISTENING

    deadline = time.monotonic() + timeout
    while True:
        try:
            text = child.log.read_text(errors="replace")
        except OSError:
            text = ""
        if LISTENING in text:
            return
        if not child.alive:
            if "in use" in text.lower():  # zenoh: "Address already in use (os error 98)"
                raise PortTaken(f"--router-listen {ep}: the port is taken")
            raise ScenarioError(
                f"{child.name} exited ({child.proc.returncode}) before listening on {ep}: {child.tail()}"
            )
        if time.monotonic() > deadline:
            raise ScenarioError(f"{child.name} is not listening on {ep} after {timeout:g} s: {child.tail()}")
        time.sleep(0.02)


def start_router(
    router_listen: str,
    log_dir: Path,
    extra: Sequence[str] = (),
    tls: bool = False,
    attempts: int = 3,
    name: str = "router",
) -> tuple[Child, str]:
    """Start ``hetdat router`` and confirm it is the one listening; return it and its endpoint.

    Port 0 picks a free port, and another if it is taken by the time the router
    binds it (up to ``attempts``); a fixed port that is taken is a ScenarioError
    (exit 2) naming it. ``name`` names the child and its log (``<name>.log``).
    """
    resolve_endpoint(router_listen)  # a malformed endpoint is a ScenarioError before anything starts
    fixed = host_port(router_listen)[1] != 0
    for attempt in range(attempts):
        ep = resolve_endpoint(router_listen)
        if tls:
            ep = "tls/" + ep.split("/", 1)[1]
        router = spawn(name, hetdat_argv("router", "--listen", ep, *extra), log_dir, ONE_WORKER_ENV)
        try:
            wait_router(ep, router, timeout=15.0)
            return router, ep
        except ScenarioError as exc:
            stop_children([router], 0.5)
            if isinstance(exc, PortTaken) and fixed:
                raise PortTaken(
                    f"{exc} (another process listens there, perhaps another run's router); "
                    "choose another port, or 0 for a free one"
                ) from None
            if attempt == attempts - 1 or fixed:
                raise
    raise AssertionError("unreachable")  # pragma: no cover


class RouterSupervisor:
    """Watch the run's router; if it dies while the run goes on, restart it on the same endpoint.

    The new router gets the same command line (endpoint, users file, ACL and
    certificates of a secure run), so every client reconnects to it by itself
    and logs in with the credentials it has (:func:`agents.transport.session.zenoh_config`).
    Each death is one entry of :attr:`events`, restarted or not. The watching
    thread lives until :meth:`close`: a child gets ``PR_SET_PDEATHSIG`` from the
    thread that started it, so a restarted router would be sent SIGTERM the
    moment that thread ended.

    Parameters
    ----------
    router : Child
        The router started first.
    endpoint : str
        Its endpoint (``tcp/127.0.0.1:PORT``, port resolved).
    log_dir : Path
    extra : sequence of str
        The router's flags (:meth:`sim.net.credentials.RunSecrets.router_args`).
    tls : bool
    restarts : int
        How many deaths to restart (0: none).
    handle : RunHandle
        Its ``children`` follow the restarts, so whoever stops them stops the router that runs.
    say : callable
        Where the lines on the restart go (stderr).

    Attributes
    ----------
    events : list of dict
        ``died_wall`` (``time.time()``), ``exit_code``, ``restarted_wall`` (None if not restarted),
        ``why_not`` (None if restarted).
    """

    PORT_RETRY_S = 10.0  # the dead router's port can stay taken a moment (sockets closing)

    def __init__(
        self,
        router: Child,
        endpoint: str,
        log_dir: Path,
        extra: Sequence[str],
        tls: bool,
        restarts: int,
        handle: RunHandle,
        say: Callable[[str], None],
    ) -> None:
        self.router, self.endpoint, self.log_dir, self.extra, self.tls = router, endpoint, log_dir, list(extra), tls
        self.restarts, self.handle, self.say = restarts, handle, say
        self.events: list[dict[str, Any]] = []
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="hetdat-router-watch", daemon=True)
        self._thread.start()

    @property
    def gone(self) -> bool:
        """Whether the router is dead and will not be restarted."""
        return not self.router.alive and len(self.events) > self.restarts

    def report(self, origin: float) -> list[dict[str, Any]]:
        """The summary's ``faults.router_restarts``: each death, seconds since ``origin`` (wall clock).

        Entries are ``died_s``, ``exit_code``, ``restarted_s`` (None: not restarted), ``why_not`` (why
        not: restarts off or used up, its port taken and by whom if this user can see it, a start that
        failed; None if restarted) and ``endpoint``.
        """
        return [
            {
                "died_s": seconds_since(e["died_wall"], origin),
                "exit_code": e["exit_code"],
                "restarted_s": seconds_since(e["restarted_wall"], origin),
                "why_not": e.get("why_not"),
                "endpoint": self.endpoint,
            }
            for e in self.events
        ]

    def close(self) -> Child:
        """Stop watching (a restart under way finishes first); return the router that runs now, or ran last."""
        self._closing.set()
        self._thread.join(timeout=2 * self.PORT_RETRY_S + 15.0)
        return self.router

    def _watch(self) -> None:
        while not self._closing.wait(0.05):
            if self.router.alive:
                continue
            died, code = time.time(), self.router.proc.returncode
            event: dict[str, Any] = {"died_wall": died, "exit_code": code, "restarted_wall": None, "why_not": None}
            self.events.append(event)
            ep = self.endpoint
            if len(self.events) > self.restarts:
                more = f"restarted {self.restarts} time(s) already" if self.restarts else "restarts are off"
                event["why_not"] = more
                self.say(f"hetdat run: the router on {ep} died (exit {code}); not restarting it ({more})")
                break
            self.say(f"hetdat run: the router on {ep} died (exit {code}); restarting it on the same endpoint")
            new = self._restart(len(self.events), event)
            if new is None:
                break
            children = self.handle.children
            if self.router in children:
                children[children.index(self.router)] = new
            else:
                children.append(new)
            self.router = new
            event["restarted_wall"] = time.time()
            self.say(f"hetdat run: the router is back on {ep}, {event['restarted_wall'] - died:.1f} s after it died")
        self._closing.wait()

    def _restart(self, n: int, event: dict[str, Any]) -> Child | None:
        """Start the router again (retrying a taken port for :attr:`PORT_RETRY_S`); None, and ``why_not``, if not."""
        deadline = time.monotonic() + self.PORT_RETRY_S
        while not self._closing.is_set():
            try:
                return start_router(self.endpoint, self.log_dir, self.extra, self.tls, 1, f"router-restart-{n}")[0]
            except PortTaken:
                if time.monotonic() > deadline:
                    holder = port_holder(host_port(self.endpoint)[1])
                    by = f" by {holder}" if holder else " by another process (this user cannot see which)"
                    event["why_not"] = (
                        f"its port was taken{by} and stayed taken for {self.PORT_RETRY_S:g} s after it died"
                    )
                    self.say(f"hetdat run: cannot restart the router on {self.endpoint}: {event['why_not']}")
                    return None
                self._closing.wait(0.2)
            except ScenarioError as exc:
                event["why_not"] = f"the new router did not start: {exc}"
                self.say(f"hetdat run: cannot restart the router: {exc}")
                return None
        event["why_not"] = "the run ended first"
        return None
