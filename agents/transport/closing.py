"""The close guard: a process whose Zenoh session close hangs is ended, with its outcome, after a grace.

The router and the agent call :func:`guard_close` just before closing their
session; once their work is done, a close that hangs must not keep the process.
"""

from __future__ import annotations

import os
import sys
import threading

# What a process gives its session close once its work is done: zenoh 1.10's close can hang when a run stops.
CLOSE_GRACE_S = 3.0


def exit_unless_closed(closed: threading.Event, grace_s: float, code: list[int], who: str) -> None:
    """End the process with ``code[0]`` unless ``closed`` is set within ``grace_s``: a session close that hangs.

    Run in a daemon thread started just before the close (:func:`guard_close`);
    the caller sets ``closed`` once the close returned (or failed), so a process,
    or a test running the code in-process, that closed in time is never ended by it.
    """
    if not closed.wait(grace_s):
        print(f"hetdat {who}: the Zenoh session did not close within {grace_s:g} s; exiting", file=sys.stderr)
        sys.stderr.flush()
        os._exit(code[0])


def guard_close(closed: threading.Event, code: list[int], who: str) -> None:
    """Start :func:`exit_unless_closed` with :data:`CLOSE_GRACE_S` in a daemon thread: call it just before a close."""
    guard = (closed, CLOSE_GRACE_S, code, who)
    threading.Thread(target=exit_unless_closed, args=guard, name="close-grace", daemon=True).start()
