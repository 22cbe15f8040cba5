"""Where an agent's step goes: a counter-based breakdown, off unless ``HETDAT_STEP_PROFILE=1``.

When the environment variable :data:`ENV` is ``1`` an agent process wraps the
few calls of its step loop in timers (:meth:`StepProfile.install`): decoding,
the receiver's bookkeeping and channel schedule, the laws (the
:class:`~agents.model.stepper.AgentStepper` call, less the plant), the plant,
recording (the per-step state check too), telemetry, publishing (encoding, checks), the transport's put, the
drain of the inboxes and the wait. Each part counts its *exclusive* wall time
and this thread's CPU time (a nested part's time is its own, not its caller's),
so the parts add up to the loop's. The agent's file then holds them
(:meth:`StepProfile.arrays`). When the variable is unset nothing is wrapped: the
loop runs the very calls it runs without it, at no cost.

The timers themselves cost: two clock reads per entry and exit, the thread's CPU
clock a system call each, about a microsecond per wrapped call; a profiled run
is slower than an unprofiled one, and its breakdown is read as shares.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

ENV = "HETDAT_STEP_PROFILE"
PARTS = (
    "decode",
    "receiver",
    "laws",
    "plant",
    "recording",
    "telemetry",
    "publish",
    "put",
    "drain",
    "wait",
)
"""The parts of a step, in the order the agent's file lists them."""


def enabled(environ: dict[str, str] | None = None) -> bool:
    """Whether :data:`ENV` asks for the breakdown (``1``); anything else, or unset, is off."""
    return (os.environ if environ is None else environ).get(ENV, "") == "1"


class StepProfile:
    """Exclusive wall and thread-CPU time per part of an agent's step (see the module docstring).

    Attributes
    ----------
    wall_ns, cpu_ns, calls : dict of str to int
        Per part of :data:`PARTS`.
    """

    def __init__(self) -> None:
        self.wall_ns = dict.fromkeys(PARTS, 0)
        self.cpu_ns = dict.fromkeys(PARTS, 0)
        self.calls = dict.fromkeys(PARTS, 0)
        # The open timers' children's time, innermost last: [wall, cpu] each.
        self._stack: list[list[int]] = []
        self._t0 = (0, 0)
        self.loop_wall_ns = 0
        self.loop_cpu_ns = 0

    def timed(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` wrapped to count its exclusive time under ``part``."""
        if part not in self.wall_ns:
            raise ValueError(f"unknown step part {part!r}; one of {PARTS}")
        wall, cpu, calls, stack = self.wall_ns, self.cpu_ns, self.calls, self._stack
        clock, tclock = time.perf_counter_ns, time.thread_time_ns

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            inner = [0, 0]
            stack.append(inner)
            w0, c0 = clock(), tclock()
            try:
                return fn(*args, **kwargs)
            finally:
                dw, dc = clock() - w0, tclock() - c0
                stack.pop()
                wall[part] += dw - inner[0]
                cpu[part] += dc - inner[1]
                calls[part] += 1
                if stack:  # our whole time is our caller's children's
                    outer = stack[-1]
                    outer[0] += dw
                    outer[1] += dc

        return wrapper

    def wrap(self, obj: Any, name: str, part: str) -> None:
        """Replace ``obj.name`` (a bound method, or a function attribute) by its timed version, on ``obj`` alone."""
        setattr(obj, name, self.timed(part, getattr(obj, name)))

    def install(self, node: Any) -> None:
        """Wrap the calls of ``node``'s step loop (an :class:`agents.node.process.Node` before it runs)."""
        rx, st, rec, ex = node.receiver, node.stepper, node.trajectory, node.executor
        self.wrap(rx, "decode_record", "decode")
        for name in ("take", "begin", "values", "waiting_for", "pending_inbox"):
            self.wrap(rx, name, "receiver")
        for name in ("step_alg1", "step_alg2"):
            self.wrap(st, name, "laws")
        self.wrap(st, "_integrate", "plant")
        for name in ("sample", "maybe_flush"):
            self.wrap(rec, name, "recording")
        self.wrap(rec.watch, "check", "recording")
        self.wrap(node, "telemetry", "telemetry")
        self.wrap(node, "publish_step", "publish")
        self.wrap(node.transport, "publish", "put")
        self.wrap(ex, "drain", "drain")
        self.wrap(ex, "wait", "wait")

    def start(self) -> None:
        """Stepping starts: the loop's clocks from now."""
        self._t0 = (time.perf_counter_ns(), time.thread_time_ns())

    def stop(self) -> None:
        """Stepping ended: the loop's wall and thread-CPU time since :meth:`start`."""
        self.loop_wall_ns = time.perf_counter_ns() - self._t0[0]
        self.loop_cpu_ns = time.thread_time_ns() - self._t0[1]

    def arrays(self) -> dict[str, np.ndarray]:
        """The agent file's keys: ``step_profile_parts`` and, per part, ``..._wall_ns``, ``..._cpu_ns``, ``..._calls``.

        ``step_profile_loop_wall_ns`` and ``..._loop_cpu_ns`` are the whole loop's
        (this thread's CPU; the process's other threads, zenoh's, are the rest of
        the file's ``cpu_time_s``).
        """
        return {
            "step_profile_parts": np.array(PARTS),
            "step_profile_wall_ns": np.array([self.wall_ns[p] for p in PARTS], dtype=np.int64),
            "step_profile_cpu_ns": np.array([self.cpu_ns[p] for p in PARTS], dtype=np.int64),
            "step_profile_calls": np.array([self.calls[p] for p in PARTS], dtype=np.int64),
            "step_profile_loop_wall_ns": np.int64(self.loop_wall_ns),
            "step_profile_loop_cpu_ns": np.int64(self.loop_cpu_ns),
        }


def breakdown_us(f: dict[str, Any]) -> dict[str, float] | None:
    """One agent file's breakdown per step, microseconds: each part's thread CPU, the loop's rest, zenoh's threads.

    ``other`` is the loop's thread CPU outside every part (the loop itself),
    ``threads`` the process's CPU outside the stepping thread (zenoh's runtime, the
    watchdog); ``total`` is the file's ``cpu_time_s`` per step. None when the file
    has no breakdown (the run was not profiled).
    """
    if "step_profile_parts" not in f:
        return None
    steps = max(1, int(f["steps_done"]))
    parts = [str(p) for p in f["step_profile_parts"]]
    cpu = [int(c) for c in f["step_profile_cpu_ns"]]
    out = {p: c / steps / 1e3 for p, c in zip(parts, cpu, strict=True)}
    loop = int(f["step_profile_loop_cpu_ns"])
    out["other"] = (loop - sum(cpu)) / steps / 1e3
    total = float(f["cpu_time_s"]) * 1e6 / steps
    out["threads"] = total - loop / steps / 1e3
    out["total"] = total
    return out
