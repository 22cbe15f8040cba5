"""``hetdat bench net``'s lookahead case: lockstep agents sending several steps' states per message.

The paper's example through the router at the study's step (:data:`STUDY_DT`) with a
constant comm delay of the study's grid (:data:`LOOKAHEAD_DELAYS_MS`): every link's
smallest delay is D = d / dt steps, so each agent sends D states per message
(:mod:`agents.node.lockstep`). Measured batched and unbatched (``run.lookahead =
false``), alternating, and against the bare message pattern made to batch the same
way (:func:`pattern_batched`); the figures are :func:`lookahead_figures`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from functools import partial
from typing import Any

from sim.bench.common import EXAMPLES
from sim.net.cmdline import node_settings
from sim.scenario.model import load

STUDY_DT = 1.25e-4  # the study's step (examples/study-sensing-vs-comm.toml)
LOOKAHEAD_DELAYS_MS = (1, 5)  # comm delays of the study's grid: D = 8 and 40 steps at its step
AHEAD_SERIES = tuple(
    f"{what}_{d}ms" for d in LOOKAHEAD_DELAYS_MS for what in ("batched", "unbatched", "p_batched", "b")
)
"""The series of runs (:data:`sim.bench.net.SERIES`) of this case."""
AHEAD_RUNS_OF = {
    **{f"lockstep_steps_per_s_{d}ms_batched": f"batched_{d}ms" for d in LOOKAHEAD_DELAYS_MS},
    **{f"lockstep_steps_per_s_{d}ms_unbatched": f"unbatched_{d}ms" for d in LOOKAHEAD_DELAYS_MS},
    **{f"pattern_steps_per_s_{d}ms_batched": f"p_batched_{d}ms" for d in LOOKAHEAD_DELAYS_MS},
    **{f"states_per_message_{d}ms": f"b_{d}ms" for d in LOOKAHEAD_DELAYS_MS},
}
"""Each figure key of this case and its series (:data:`sim.bench.net.RUNS_OF`)."""
STAMP = struct.Struct("<d")  # the attachment the agents and the pattern send: the send time


def lookahead_runs(
    runs: dict[str, list[float]],
    repeat: tuple[int, int],
    steps: int,
    rate: Callable[[str, Callable[[], Any]], Any],
    say: Callable[[str], None],
    lockstep: Callable[..., Any],
    pattern: Callable[..., float],
) -> None:
    """One repeat of this case, ``steps`` steps per run at :data:`STUDY_DT`, appended to ``runs``.

    Parameters
    ----------
    runs : dict
        The series of :data:`AHEAD_SERIES` (and the others).
    repeat : (int, int)
        This repeat (from 0) and how many there are.
    steps : int
    rate : callable
        ``rate(what, run)`` calls ``run`` with one retry of a failed start (:func:`sim.bench.net.retry_start`).
    say : callable
    lockstep, pattern : callable
        :func:`sim.bench.net.lockstep_rate` and :func:`sim.bench.net.pattern_rate` with their
        work folder bound: ``lockstep(scenario, overrides, topology)``, ``pattern(n, topology, steps, batch=B)``.
    """
    r, rep = repeat
    paper = EXAMPLES / "paper-filter.toml"
    for d in LOOKAHEAD_DELAYS_MS:
        sets = [f"run.T={steps * STUDY_DT!r}", "run.tail_from=0", f"run.dt={STUDY_DT!r}"]
        sets.append(f"network.comm.delay.value={d / 1000!r}")
        b = node_settings(load(paper, sets), "bench").batch_of(1)
        runs[f"b_{d}ms"].append(float(b))
        for on in (True, False) if r % 2 == 0 else (False, True):
            what = "batched" if on else "unbatched"
            say(f"[{r + 1}/{rep}] paper example, comm delay {d} ms at dt = {STUDY_DT:g} s, router, {what} ...")
            one = partial(lockstep, paper, sets + ([] if on else ["run.lookahead=false"]), "router")
            runs[f"{what}_{d}ms"].append(rate(f"paper, {d} ms, {what}", one)[0])
        say(f"[{r + 1}/{rep}] message pattern alone, 6 processes on a ring, router, {b} steps per message ...")
        one = partial(pattern, 6, "router", steps, batch=b)
        runs[f"p_batched_{d}ms"].append(rate(f"pattern, 6 processes, {b} per message", one))


def lookahead_figures(med: dict[str, float]) -> dict[str, Any]:
    """The lookahead figures from the medians of their series: steps per second both ways, their ratios, B."""
    out: dict[str, Any] = {}
    for d in LOOKAHEAD_DELAYS_MS:
        on, off, pat = med[f"batched_{d}ms"], med[f"unbatched_{d}ms"], med[f"p_batched_{d}ms"]
        out[f"lockstep_steps_per_s_{d}ms_batched"] = on
        out[f"lockstep_steps_per_s_{d}ms_unbatched"] = off
        out[f"pattern_steps_per_s_{d}ms_batched"] = pat
        out[f"states_per_message_{d}ms"] = round(med[f"b_{d}ms"])
        out[f"lookahead_{d}ms_batched_over_unbatched"] = on / off
        out[f"lookahead_{d}ms_over_pattern_batched"] = on / pat
    return out


def pattern_batched(i: int, pub: Any, subs: list[Any], steps: int, batch: int) -> None:
    """The bare pattern's lockstep steps with ``batch`` states per message (a pattern process of :mod:`sim.bench.net`).

    Each process sends its states ``batch`` at a time, as one
    :class:`agents.wire.messages.FilterStates`, and its step k waits for its neighbours'
    step ``k - batch + 1``, as lookahead agents do.
    """
    import time

    import msgpack

    from agents.wire import messages as wire

    p, q = [1.0, 2.0], [0.5, 0.25]
    bufs: list[set[int]] = [set() for _ in subs]
    pending: list[Any] = []
    for k in range(steps):
        pending.append([p, q, 3.0])
        if len(pending) == batch or k == steps - 1:
            k0 = k - len(pending) + 1
            pub.put(wire.encode_filters(i, k0, k0 * 1e-3, pending), attachment=STAMP.pack(time.time()))
            pending = []
        need = k - batch + 1
        if need < 0:
            continue
        for sub, buf in zip(subs, bufs, strict=True):
            while need not in buf:
                msg = msgpack.unpackb(sub.recv().payload.to_bytes(), use_list=False)
                buf.update(range(msg[3], msg[3] + len(msg[5])))
            buf.discard(need)
