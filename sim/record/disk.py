"""What the live recorder checks and writes on the disk besides the recording itself.

Its disk budget (:class:`DiskBudget`: the recording's size, the free space kept for the
run's results), why it stopped (:class:`Ending`), the statistics file
``recorder-stats.json`` (:func:`write_json`, :func:`empty_stats`), and the errno of a
write that failed (:func:`write_failure`, :func:`reason`).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.wire.atomic import write_atomic
from sim.record.draw import RRD_NAME


@dataclass
class DiskBudget:
    """When a recording must stop: its file at its size budget, or the disk near too full for the results.

    Looked at every ``period_s`` (a ``stat`` and a ``statvfs``); the file is the
    recording as flushed so far, so it may overshoot by what rerun buffers (a
    fraction of a second of samples).
    """

    path: Path
    max_bytes: int
    reserve_bytes: int
    period_s: float = 0.5
    _next: float = 0.0

    def exceeded(self, now: float) -> str | None:
        """Why the recording must stop now, or None."""
        if now < self._next:
            return None
        self._next = now + self.period_s
        try:
            size = self.path.stat().st_size if self.path.exists() else 0
            free = shutil.disk_usage(self.path.parent).free
        except OSError as exc:
            return f"cannot check {self.path} ({exc.strerror or exc})"
        if size >= self.max_bytes:
            return f"{self.path.name} reached its budget of {self.max_bytes / 1e6:.3g} MB"
        if free <= self.reserve_bytes:
            return (
                f"{free / 1e6:.0f} MB left on the disk of {self.path.parent}, less than the "
                f"{self.reserve_bytes / 1e6:.0f} MB kept for the run's results"
            )
        return None


@dataclass
class Ending:
    """Why the live recorder stopped, as far as it got: what ``recorder-stats.json`` says of it.

    Attributes
    ----------
    stopped_by : str
        "signal" (until another reason is known), "all-done" or "disk-budget".
    budget_note : str, optional
        Why the disk budget stopped it (:meth:`DiskBudget.exceeded`).
    """

    stopped_by: str = "signal"
    budget_note: str | None = None


def empty_stats(run: str, stopped_by: str) -> dict[str, Any]:
    """What a recorder that recorded nothing reports: the keys of :meth:`sim.record.live.LiveRecorder.stats`, zero."""
    return {
        "run": run,
        "stopped_by": stopped_by,
        "received": 0,
        "rejected_total": 0,
        "rejected": {},
        "by_type": {},
        "by_key": {},
        "agents": [],
        "final": {},
        "lost": [],
        "wall_time_s": 0.0,
        "wall_start": time.time(),
        "telemetry_samples": 0,
        "router_outages": [],
        "rrd": RRD_NAME,
    }


def write_failure(path: Path, exc: BaseException) -> dict[str, Any]:
    """``{who, what, errno, error}`` of a failed write of ``path`` by the recorder.

    rerun reports a failed file as a ``RuntimeError`` whose text may carry ``(os error N)``;
    when it does not (its writer thread only says it stopped), the folder is probed with a
    small write of our own, which meets the same cause (a full disk: ENOSPC).
    """
    text = str(exc)
    m = re.search(r"\(os error (\d+)\)", text)
    code = int(m.group(1)) if m else _probe_errno(path.parent)
    name = errno.errorcode.get(code, None) if code else None
    why = os.strerror(code) if code else text
    return {"who": "recorder", "what": str(path), "errno": name, "error": f"{why} ({text})" if code else text}


def _probe_errno(folder: Path, size: int = 1 << 16) -> int | None:
    """The errno a small write in ``folder`` fails with now, or None if it succeeds."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".hetdat-probe-")
    except OSError as exc:
        return exc.errno
    try:
        os.write(fd, b"\0" * size)
        os.fsync(fd)
        return None
    except OSError as exc:
        return exc.errno
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(probe)


def reason(code: int | None, text: str | None) -> str:
    """``No space left on device, ENOSPC``: an errno's text and name."""
    name = errno.errorcode.get(code or 0)
    return f"{text or 'error'}, {name}" if name else (text or "error")


def write_json(path: Path, obj: dict[str, Any]) -> None:
    """Write ``obj`` as indented JSON to ``path``, atomically and readable by all; on failure say so on stderr."""
    try:
        write_atomic(path, json.dumps(obj, indent=2) + "\n", share=True)
    except OSError as exc:  # the stats are how the launcher learns why: failing that, stderr (its log) says it
        print(f"hetdat recorder: cannot write {path} ({reason(exc.errno, exc.strerror)})", file=sys.stderr)
