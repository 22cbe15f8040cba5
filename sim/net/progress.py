"""Progress of a networked run, as the launcher shows it: the slowest agent's step.

The agents already publish telemetry every ``run.telemetry_every`` steps; a
:class:`RunProgress` thread subscribes to ``hetdat/<run>/agent/*/telemetry``
with its own client session and reports the smallest step any agent has
reached, so a long run is never silent. On a terminal it redraws one line; in a
log (not a terminal) it writes a line every 10 %.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, TextIO

from agents.wire import messages as wire

if TYPE_CHECKING:
    from agents.transport.session import Security


class RunProgress(threading.Thread):
    """A daemon thread reporting the slowest agent's progress until :meth:`close`.

    Parameters
    ----------
    run_id : str
    endpoints : sequence of str
        Where to connect (the router, or the agents' own endpoints peer to peer).
    ids : sequence of int
        Every agent of the run.
    n_steps : int
    label : str
        Shown before the percentage.
    stream : text stream, optional
        Default ``sys.stderr``.
    security : agents.transport.session.Security, optional
        The launcher's credentials, in an authenticated run.
    """

    def __init__(
        self,
        run_id: str,
        endpoints: Sequence[str],
        ids: Sequence[int],
        n_steps: int,
        label: str,
        stream: TextIO | None = None,
        security: Security | None = None,
    ) -> None:
        super().__init__(name="hetdat-progress", daemon=True)
        self.run_id, self.endpoints, self.ids, self.n_steps, self.label = (
            run_id,
            list(endpoints),
            list(ids),
            n_steps,
            label,
        )
        self.stream = stream or sys.stderr
        self.security = security
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.steps: dict[int, int] = {}
        self.rejected = 0
        self._halt = threading.Event()
        self._shown = -1.0

    def fraction(self) -> float:
        """Smallest step any agent has reported, over n_steps (0 until every agent has reported)."""
        if len(self.steps) < len(self.ids):
            return 0.0
        return min(self.steps.values()) / max(1, self.n_steps)

    def handle(self, payload: bytes) -> None:
        """Take one telemetry payload; a bad one is counted and ignored."""
        msg = wire.decode(payload)
        if not isinstance(msg, wire.Telemetry):
            self.rejected += 1
            return
        if msg.sender in self.ids:
            self.steps[msg.sender] = max(self.steps.get(msg.sender, 0), msg.step)
        self._show()

    def _show(self, final: bool = False) -> None:
        frac = self.fraction()
        if self.tty:
            if final or frac - self._shown >= 0.001:
                end = "\n" if final else ""
                print(f"\r  {self.label}: {100 * frac:5.1f} %", end=end, file=self.stream, flush=True)
                self._shown = frac
        elif int(10 * frac + 1e-9) > int(10 * self._shown + 1e-9) or self._shown < 0 or (final and frac > self._shown):
            # In a log, a line per decile reached (compared as whole deciles: 0.3 - 0.2 < 0.1 in floats).
            print(f"  {self.label}: {100 * frac:.0f} %", file=self.stream, flush=True)
            self._shown = frac

    def run(self) -> None:
        """Subscribe and report until closed; a session that cannot open only loses the progress line."""
        try:
            import zenoh

            from agents.transport.session import zenoh_config

            with zenoh.open(zenoh_config("client", self.endpoints, security=self.security)) as session:
                key = f"{wire.KEY_ROOT}/{self.run_id}/agent/*/telemetry"
                with session.declare_subscriber(key, zenoh.handlers.FifoChannel(1024)) as sub:
                    while not self._halt.is_set():
                        sample = sub.try_recv()
                        if sample is None:
                            self._halt.wait(0.05)
                            continue
                        self.handle(sample.payload.to_bytes())
        except Exception as exc:
            print(f"  (no progress display: {type(exc).__name__}: {exc})", file=self.stream, flush=True)

    def close(self, timeout: float = 2.0) -> None:
        """Stop the thread, close its session, print the last line."""
        self._halt.set()
        if self.is_alive():
            self.join(timeout)
        if self.steps:
            self._show(final=True)


def watch(
    run_id: str,
    endpoints: Sequence[str],
    ids: Sequence[int],
    n_steps: int,
    label: str,
    security: Security | None = None,
) -> Callable[[], None]:
    """Start a :class:`RunProgress` and return the function that stops it."""
    prog = RunProgress(run_id, endpoints, ids, n_steps, label, security=security)
    prog.start()
    return prog.close
