"""``hetdat`` whose sweep runs its first batch and holds every later one until it is stopped.

A test stops a sweep that is still running whatever the machine's speed:
``python -m tests.held_sweep HOLD_DIR sweep ...`` is ``hetdat sweep ...`` except that
``run_task`` lets only the first batch started (in any process) run; each later one
creates a file in ``HOLD_DIR`` and waits, for the stop (``--jobs 1``) or to be killed
with its pool (``--jobs`` > 1), so the sweep cannot end before the test's signal.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from sim.cli import main
from sim.study import executors
from sim.study.plan import Task

HOLD_LIMIT_S = 900.0  # a held batch gives up (and fails the sweep) if no stop ever comes
_run_task = executors.run_task


def held_run_task(task: Task, stop: threading.Event | None = None) -> list[dict[str, Any]] | None:
    """The first batch of the sweep run as usual; any later one held until ``stop`` is set (then None)."""
    hold = Path(os.environ["HELD_SWEEP_DIR"])
    try:
        os.close(os.open(hold / "first", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        pass
    else:
        return _run_task(task, stop)
    (hold / f"held-{os.getpid()}-{time.monotonic_ns()}").touch()
    deadline = time.monotonic() + HOLD_LIMIT_S
    while time.monotonic() < deadline:
        # in a pool's worker stop is None: the pool's terminate() ends this process
        if stop is None:
            time.sleep(0.05)
        elif stop.wait(0.05):
            return None  # as a batch that saw the stop
    raise RuntimeError(f"held batch: no stop came within {HOLD_LIMIT_S:g} s")


if __name__ == "__main__":
    os.environ["HELD_SWEEP_DIR"] = sys.argv[1]
    # forked workers share this module, so the pool sends them this function by reference
    executors.run_task = held_run_task
    sys.exit(main(sys.argv[2:]))
