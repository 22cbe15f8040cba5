"""The results' columns: what each one means (:data:`COLUMNS`) and how a run's summary fills them."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from functools import lru_cache
from typing import Any

from agents.channel.models import CHANNELS
from sim.scenario.model import Scenario
from sim.study.plan import Cell

METRICS = (
    "tracking_error_max_tail",
    "tracking_error_rms_tail",
    "mean_error_max_tail",
    "consensus_error_max_tail",
    "settling_time",
    "diverged",
)
# The numeric metrics that cells.* aggregate (diverged is counted instead).
AGGREGATED = METRICS[:-1]
_COUNTS = ("links", "offered", "delivered", "lost", "duplicated", "discarded_old", "stale_intervals", "stale_s")
_DELAYS = ("mean", "p50", "p99", "max")
# Columns that depend on the machine, not on the model: left out when two sweeps are compared.
TIMING_COLUMNS = ("wall_time_s", "batch_wall_time_s", "batch_runs", "worker")
# What a networked run measured of its processes (summary.json network and realtime blocks): None in process.
MEASURED_COLUMNS = (
    "net.messages_sent",
    "net.messages_received",
    "net.messages_dropped",
    "net.latency_s.p50",
    "net.latency_s.p99",
    "realtime.data_age_s.p50",
    "realtime.data_age_s.p99",
    "realtime.steps",
    "realtime.deadline_misses",
    "realtime.deadline_miss_fraction",
)


def _column_docs() -> dict[str, str]:
    docs = {
        "cell": "cell number: its place in the grid's product, keys in grid order, the last key fastest",
        "rep": "repeat index 0 .. repeat - 1",
        "<grid key>": "the cell's value of that grid key, as given (one column per key, named as the key)",
        "seed": "run.seed of this run: the cell's run.seed + rep",
        "engine": "in-process or networked",
        "stream_version": "the version of the channel's random stream the run drew its impairments from "
        "(summary.json stream_version; 1 for runs older than the field)",
        "algorithm": "1 (sensed positions) or 2 (communicated filter)",
        "mode": "paper, robust or custom",
        "eps": "boundary-layer width used (None for sgn)",
        "time_model": "continuous-time (every controller updates at every step) or digital (a controller holding "
        "its input between updates on a plant integrated at dt): summary.json time_model.model",
        "dt": "the integration step run.dt, s",
        "control_period_s": "the longest control period, s (time_model.control_period_s)",
    }
    docs.update({m: f"summary.json metrics.{m}" for m in METRICS})
    docs.update(
        {
            "diverged_at": "time of the first diverged sample, s (None if it did not diverge)",
            "complete": "whether the run reached T",
            "steps_done": "Euler steps run",
            "converged": "for a run the step check reran (by default the runs of each crossover and a seeded "
            "sample of the rest; every run with --converge): whether every tail metric moved by at most "
            "run.converge_tolerance (5 %) from dt to dt/2 (to dt/4 where rerun there), durations kept in seconds "
            "(check.json; summary.json convergence.converged); None when not checked",
            "converge_worst_change": "for a checked run: the largest relative change of a tail metric between "
            "consecutive steps (convergence.worst_relative_change)",
        }
    )
    for ch in CHANNELS:
        for c in _COUNTS:
            docs[f"impairments.{ch}.{c}"] = f"summary.json impairments.{ch}.{c}, over all directed links"
        for d in _DELAYS:
            docs[f"impairments.{ch}.delay_s.{d}"] = f"summary.json impairments.{ch}.delay_s.{d} (s)"
    docs.update(
        {
            "sensing_msgs_per_agent_s": "measurements offered per agent per second: impairments.sensing.offered / (N T)"
            " (one per neighbour every `every` steps)",
            "sensing_bytes_per_agent_s": "0: sensing puts nothing on a wire",
            "comm_msgs_per_agent_s": "filter messages offered per agent per second: impairments.comm.offered / (N T)"
            " (one per neighbour per control update)",
            "comm_bytes_per_agent_s": "comm_msgs_per_agent_s times the mean msgpack payload of a filter message"
            " (agents.wire.messages.encode_filter; transport framing not counted)",
            "net_msgs_per_agent_s": "networked runs: messages the agents sent per agent per second, as counted "
            "(a lockstep batch of several steps is one)",
            "net_bytes_per_agent_s": "networked runs: payload bytes the agents sent per agent per second, as counted",
            "twin_max_abs_diff": "lockstep networked runs: largest |x| difference from the in-process twin (None for "
            "a realtime run: it is measured against its twin in the report, metric by metric)",
            "run_mode": "networked runs: lockstep or realtime (summary.json network.mode); None in process",
            "net.messages_sent": "networked runs: messages the agents sent (summary.json network.messages_sent)",
            "net.messages_received": "networked runs: messages the agents received (network.messages_received)",
            "net.messages_dropped": "networked runs: messages the agents dropped (network.messages_dropped)",
            "net.latency_s.p50": "networked runs: median measured message latency, s (network.latency_s.p50)",
            "net.latency_s.p99": "networked runs: 99th percentile of the measured latency, s (network.latency_s.p99)",
            "realtime.data_age_s.p50": "realtime runs: median age of the neighbour data a step used, s "
            "(summary.json realtime.data_age_s.p50)",
            "realtime.data_age_s.p99": "realtime runs: 99th percentile of that age, s (realtime.data_age_s.p99)",
            "realtime.steps": "realtime runs: steps the agents took, summed (realtime.steps)",
            "realtime.deadline_misses": "realtime runs: step deadlines missed, summed (realtime.deadline_misses)",
            "realtime.deadline_miss_fraction": "realtime runs: deadline_misses / steps "
            "(realtime.deadline_miss_fraction)",
            "degraded": "networked runs: summary.json degraded (an outage, a lost agent, missed deadlines beyond "
            "run.max_miss_fraction, a divergence...); None in process",
            "degraded_why": "networked runs that degraded: the run's own warnings, a list (summary.json warnings "
            "other than the scenario's); None otherwise",
            "wall_time_s": "this run's share of its batch's wall time (batch wall time / runs in the batch), s",
            "batch_wall_time_s": "wall time of the engine batch (or networked run) that produced the row, s",
            "batch_runs": "distinct runs simulated in that batch",
            "worker": "process (host:pid) that ran the batch",
        }
    )
    return docs


COLUMNS = _column_docs()


@lru_cache(maxsize=64)
def _filter_bytes(ids: tuple[int, ...], dim: int, n_steps: int) -> float:
    from agents.wire.messages import encode_filter

    zeros = [0.0] * dim
    # msgpack writes a non-negative integer in 1, 2, 3, 5 or 9 bytes by magnitude, so the
    # step field's size changes only at these bounds; floats are always 9 bytes.
    bounds = (0, 128, 256, 1 << 16, 1 << 32, 1 << 64)
    total = 0.0
    for lo, hi in itertools.pairwise(bounds):
        count = max(0, min(hi, n_steps) - lo)
        total += count * len(encode_filter(0, lo, 0.0, zeros, zeros, 0.0))
    step_mean = total / max(1, n_steps)
    base = len(encode_filter(0, 0, 0.0, zeros, zeros, 0.0))
    id_extra = sum(len(encode_filter(i, 0, 0.0, zeros, zeros, 0.0)) - base for i in ids) / len(ids)
    return step_mean + id_extra


def filter_message_bytes(scn: Scenario) -> float:
    """Mean msgpack payload of one Algorithm 2 filter message of this scenario, bytes (over senders and steps)."""
    return _filter_bytes(scn.ids, scn.dim, scn.run.n_steps)


def columns(keys: Sequence[str]) -> list[str]:
    """The results' columns, in order, for grid keys ``keys``."""
    head = ["cell", "rep", *keys, "seed"]
    return head + [c for c in COLUMNS if c not in ("cell", "rep", "<grid key>", "seed")]


def summary_row(cell: Cell, scn: Scenario, summ: Mapping[str, Any]) -> dict[str, Any]:
    """The results row of one run from its ``summary.json`` dictionary (grid columns filled by the caller)."""
    row: dict[str, Any] = {"cell": cell.cell, "rep": cell.rep, "seed": cell.seed}
    row["_values"] = list(cell.values)
    row["engine"] = summ.get("engine", "in-process")
    row["stream_version"] = summ.get("stream_version", 1)
    row["algorithm"] = summ["algorithm"]
    row["mode"] = summ["mode"]
    row["eps"] = summ["options"]["eps"]
    tm = summ.get("time_model") or {}
    row["time_model"] = tm.get("model")
    row["dt"] = tm.get("dt", scn.run.dt)
    row["control_period_s"] = max(tm["control_period_s"]) if tm.get("control_period_s") else None
    for m in METRICS:
        row[m] = summ["metrics"][m]
    row["diverged_at"] = summ["diverged_at"]
    row["complete"] = summ["complete"]
    row["steps_done"] = summ["steps_done"]
    conv = summ.get("convergence")
    row["converged"] = None if conv is None else conv["converged"]
    row["converge_worst_change"] = None if conv is None else conv["worst_relative_change"]
    imp = summ["impairments"]
    for ch in CHANNELS:
        for c in _COUNTS:
            row[f"impairments.{ch}.{c}"] = imp[ch][c]
        for d in _DELAYS:
            row[f"impairments.{ch}.delay_s.{d}"] = imp[ch]["delay_s"][d]
    n, t_run = len(scn.agents), summ["steps_done"] * scn.run.dt
    per = (lambda v: v / (n * t_run)) if t_run > 0 else (lambda v: None)
    row["sensing_msgs_per_agent_s"] = per(imp["sensing"]["offered"])
    row["sensing_bytes_per_agent_s"] = 0.0
    comm = per(imp["comm"]["offered"])
    row["comm_msgs_per_agent_s"] = comm
    row["comm_bytes_per_agent_s"] = None if comm is None else comm * filter_message_bytes(scn)
    net = summ.get("network")
    if net is not None and t_run > 0:
        row["net_msgs_per_agent_s"] = net.get("messages_sent", 0) / (n * t_run)
        row["net_bytes_per_agent_s"] = net.get("bytes_sent", 0) / (n * t_run)
    else:
        row["net_msgs_per_agent_s"] = row["net_bytes_per_agent_s"] = None
    row["twin_max_abs_diff"] = None
    row.update(measured_fields(scn, summ))
    return row


def measured_fields(scn: Scenario, summ: Mapping[str, Any]) -> dict[str, Any]:
    """A networked run's measured columns (:data:`MEASURED_COLUMNS`, run mode, degraded); None in process.

    Read with ``get``: an older summary, or a block a run did not write, leaves its columns None.
    """
    net = summ.get("network")
    out: dict[str, Any] = dict.fromkeys((*MEASURED_COLUMNS, "run_mode", "degraded", "degraded_why"))
    if net is None:
        return out
    out["run_mode"] = net.get("mode")
    for c in ("messages_sent", "messages_received", "messages_dropped"):
        out[f"net.{c}"] = net.get(c)
    lat = net.get("latency_s") or {}
    out["net.latency_s.p50"], out["net.latency_s.p99"] = lat.get("p50"), lat.get("p99")
    rt = summ.get("realtime") or {}
    age = rt.get("data_age_s") or {}
    out["realtime.data_age_s.p50"], out["realtime.data_age_s.p99"] = age.get("p50"), age.get("p99")
    for c in ("steps", "deadline_misses", "deadline_miss_fraction"):
        out[f"realtime.{c}"] = rt.get(c)
    out["degraded"] = bool(summ.get("degraded"))
    own = [w for w in summ.get("warnings", []) if w not in scn.warnings]  # the run's, not the scenario's
    out["degraded_why"] = own if out["degraded"] else None
    return out
