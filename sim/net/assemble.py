"""Assembling a networked run: the agents' own files into a :class:`sim.engine.batch.Result` and summary blocks.

:func:`assemble` builds the result and the summary's ``network``, ``processes``,
``faults`` (router outages merged from the agents' records,
:func:`merge_router_outages`; lost agents, :mod:`sim.net.faults`) and, in
realtime mode, ``realtime`` blocks, and what the agents kept of every step (the run's first
value beyond the divergence bound, the largest ``|theta_hat|``: :func:`stepped_records`);
:func:`degradation` says whether the faults degraded the run. A realtime run with an
outage is ``degraded``; a lockstep run that completed is not (it waited the outage out:
its result is the in-process one).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.node.trajectory import read_end_record
from agents.wire.agentfile import LOST, load_agent_file
from agents.wire.messages import FINISHED
from sim.net.faults import (
    agents_lost,
    conflict_warnings,
    conflicts,
    loss_warnings,
    remaining_block,
    write_errors,
    write_warnings,
)
from sim.scenario.model import Scenario


def sample_times(scn: Scenario) -> np.ndarray:
    """Return the engine's sample times: every ``sample_every`` steps from 0, plus the final state."""
    n, every, dt = scn.run.n_steps, scn.run.sample_every, scn.run.dt
    n_samples = n // every + 1 + (1 if n % every else 0)
    return np.minimum(np.arange(n_samples) * every, n) * dt


def assemble(
    scn: Scenario,
    agent_dir: Path,
    wall_time_s: float,
    interrupted: bool = False,
    exited_at: dict[int, float] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Build a :class:`sim.engine.batch.Result` and the summary's extra blocks from the agents' own files.

    Samples an agent did not reach (it stopped, failed or never wrote a file) are
    NaN. If an agent diverged, every sample from its divergence time on is NaN
    for every agent, as in the engine.

    ``exited_at`` (agent id -> wall time its process ended, the launcher's) times
    the detection of lost agents (:func:`sim.net.faults.agents_lost`).

    Returns
    -------
    result : Result
    extra : dict
        ``network``, ``processes``, ``faults`` (``router_outages``,
        ``agents_lost`` and, after a loss, ``remaining``: :mod:`sim.net.faults`;
        ``diverged``: :func:`diverged_agents`; ``agent_file_fields``: :func:`stepped_records`) and,
        in realtime mode, ``realtime``.
    """
    from agents.model.references import bank_of, evaluate_bank
    from sim.engine.batch import Result
    from sim.results.impairments import links_from_agent_files

    t = sample_times(scn)
    files = {a.id: f for a in scn.agents if (f := load_agent_file(agent_dir, a.id)) is not None}
    ends = {a.id: rec for a in scn.agents if (rec := read_end_record(agent_dir, a.id)) is not None}
    _apply_end_records(files, ends)
    x, v, th, pf, qf = _sample_arrays(scn, t, files)
    diverged_at, steps_done = _divergence(files)
    theta_hat_max, first_bad, file_notes = stepped_records(scn, files)
    diverged = diverged_at is not None
    if diverged:
        bad = t >= diverged_at - 1e-12  # type: ignore[operator]
        for arr in (x, v, th, pf, qf):
            if arr is not None:
                arr[bad] = np.nan
    statuses = {i: str(f["status"]) for i, f in files.items()}
    complete = not interrupted and len(files) == len(scn.agents) and all(s in FINISHED for s in statuses.values())
    r_s, _, _ = evaluate_bank(bank_of([a.reference for a in scn.agents]), t)
    links, link_counts, stale_log = links_from_agent_files(scn, files)
    res = Result.of_run(
        scn,
        r_s,
        t=t,
        x=x,
        v=v,
        theta_hat=th,
        p=pf,
        q=qf,
        diverged=diverged,
        diverged_at=diverged_at,
        complete=complete,
        steps_done=steps_done,
        wall_time_s=wall_time_s,
        links=links,
        link_counts=link_counts,
        stale_log=stale_log,
        theta_hat_max=theta_hat_max,
        first_bad=first_bad,
    )
    extra: dict[str, Any] = {"network": network_stats(scn, files), "processes": processes_block(scn, files)}
    if scn.run.mode == "realtime":
        extra["realtime"] = realtime_stats(scn, files)
    faults = extra.setdefault("faults", {})
    faults["router_outages"] = merge_router_outages(files)
    faults["router_outages_after_stepping"] = outages_after_stepping(files)
    faults["agents_lost"] = agents_lost(scn, files, exited_at)
    faults["conflicts"] = conflicts(files)
    faults["write_errors"] = write_errors(ends, _recorder_stats(agent_dir.parent), files)
    faults["diverged"] = diverged_agents(files)
    faults["agent_file_fields"] = file_notes
    if any(e["who"].startswith("agent ") for e in faults["write_errors"]):
        res = dataclasses.replace(res, complete=False)  # what came after an agent's last part is lost
    if faults["agents_lost"]:
        faults["remaining"] = remaining_block(scn, res, faults["agents_lost"])
        # Even if every agent ended well (a lost one rejoined), the run is not the scenario's.
        res = dataclasses.replace(res, complete=False)
    return res, extra


def _apply_end_records(files: dict[int, dict[str, Any]], ends: dict[int, dict[str, Any]]) -> None:
    """An agent whose whole file failed ended as its end record says, not ``lost``: its parts hold its run."""
    for i, rec in ends.items():
        f = files.get(i)
        if f is None or str(f.get("status")) != LOST:
            continue
        f["status"] = np.str_(str(rec["status"]))
        detail = str(rec.get("detail", ""))
        f["detail"] = np.str_(f"{detail}; " if detail else "") + np.str_(
            "its file could not be written: assembled from its part files"
        )


def _recorder_stats(out: Path) -> dict[str, Any] | None:
    """``recorder-stats.json`` of the run folder ``out``, or None."""
    try:
        stats = json.loads((out / "recorder-stats.json").read_text())
    except (OSError, ValueError):
        return None
    return stats if isinstance(stats, dict) else None


def _sample_arrays(
    scn: Scenario, t: np.ndarray, files: dict[int, dict[str, Any]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``x``, ``v``, ``theta_hat`` and (Algorithm 2) ``p``, ``q`` at the times ``t``: NaN where no file has a sample."""
    S, N, P = len(t), len(scn.agents), scn.dim
    n_theta = max((len(a.theta_hat0) for a in scn.agents), default=0) or 1
    x = np.full((S, N, P), np.nan)
    v = np.full_like(x, np.nan)
    th = np.full((S, N, n_theta), np.nan)
    alg2 = scn.algorithm == 2
    pf = np.full_like(x, np.nan) if alg2 else None
    qf = np.full_like(x, np.nan) if alg2 else None
    for n, a in enumerate(scn.agents):
        f = files.get(a.id)
        if f is None:
            continue
        # Each sample at its time: a rejoined agent's file has a gap, a lost one's stops early.
        at = np.searchsorted(t, f["t"] - 1e-9 * scn.run.dt)
        ok = at < S
        ok[ok] = np.abs(t[at[ok]] - f["t"][ok]) <= 1e-6 * scn.run.dt
        at = at[ok]
        x[at, n] = f["x"][ok]
        v[at, n] = f["v"][ok]
        k = f["theta_hat"].shape[1]
        if k:
            th[at, n, :k] = f["theta_hat"][ok]
        if alg2 and "p" in f:
            pf[at, n] = f["p"][ok]  # type: ignore[index]
            qf[at, n] = f["q"][ok]  # type: ignore[index]
    return x, v, th, pf, qf


def _divergence(files: dict[int, dict[str, Any]]) -> tuple[float | None, int]:
    """When the first agent diverged (None: none did) and the steps done: of the diverged agents, or of all."""
    div_times = [float(f["diverged_at"]) for f in files.values() if math.isfinite(float(f["diverged_at"]))]
    if div_times:
        steps = min(int(f["steps_done"]) for f in files.values() if math.isfinite(float(f["diverged_at"])))
        return min(div_times), steps
    return None, min((int(f["steps_done"]) for f in files.values()), default=0)  # of the agents that wrote a file


def stepped_records(scn: Scenario, files: dict[int, dict[str, Any]]) -> tuple[np.ndarray | None, Any, list[str]]:
    """The engine's two per-step records from the agents' files: the largest ``|theta_hat|``, the first bad value.

    The run's first value beyond the bound is the earliest of the agents' own
    (:mod:`agents.node.stepwatch`), of two at one step the one the engine's loop finds
    first (:func:`sim.engine.records.engine_order`). Each Euler-Lagrange agent's largest
    ``|theta_hat|`` is then its running max one step before that state (its log of the max's
    rises), as the engine freezes every agent's there; over all its steps when none was.

    Returns
    -------
    theta_hat_max : ndarray, shape (N, n_theta_max), or None
        NaN for agents that are not Euler-Lagrange; None when some file lacks what it needs (a
        missing, older or malformed file, or a log that does not reach that step): then the
        summary reads the samples and says so.
    first_bad : sim.engine.batch.FirstBad or None
        None when no agent found one, or some file does not say.
    notes : list of str
        One per malformed file (the field and what is wrong) or file that cannot give the max.
    """
    from agents.model.stepper import QUANTITIES
    from agents.wire.agentfile import stepped_fields
    from sim.engine.batch import FirstBad
    from sim.engine.records import engine_order

    notes: list[str] = []
    read = {}
    for a in scn.agents:
        if a.id in files:
            got = stepped_fields(files[a.id], len(a.theta_hat0), scn.dim, scn.algorithm)
            if got.problem is not None:
                notes.append(f"agent {a.id}'s file: {got.problem}: refused (its samples are used instead)")
            read[a.id] = got
    if len(read) < len(scn.agents) or any(r.theta_hat_max is None for r in read.values()):
        return None, None, notes
    rank = {scn.agents[n].id: r for r, n in enumerate(engine_order(scn.agents))}
    found = [(r.first_bad, rank[i], i) for i, r in read.items() if r.first_bad is not None]
    first, before = None, -1
    if found:
        (step, qty, comp), _, who = min(found, key=lambda c: (c[0][0], c[1]))
        first = FirstBad(agent=who, quantity=QUANTITIES[qty], component=comp, t=step * scn.run.dt)
        before = step - 1  # the last state the engine's max takes in
    n_theta = max((len(a.theta_hat0) for a in scn.agents), default=0) or 1
    out = np.full((len(scn.agents), n_theta), np.nan)
    for n, a in enumerate(scn.agents):
        r = read[a.id]
        if a.kind != "euler-lagrange" or not len(r.theta_hat_max):
            continue
        if first is None:
            out[n, : len(r.theta_hat_max)] = r.theta_hat_max
            continue
        rows = r.log[r.log[:, 0] <= before] if r.log is not None else ()
        if not len(rows) or int(files[a.id]["steps_done"]) < before:
            notes.append(
                f"agent {a.id}'s file does not give its largest |theta_hat| up to step {before}, the state "
                "before the run's first value beyond the bound: the summary's is over the samples"
            )
            return None, first, notes
        out[n, : len(r.theta_hat_max)] = rows[-1, 1:]
    return out, first, notes


def diverged_agents(files: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """The agents whose files say they diverged, each ``agent`` and ``t`` (its divergence time), earliest first.

    An agent checks its own state at its samples, so by then a neighbour's divergence may
    have reached it: several agents at the earliest time do not say which one began.
    """
    found = [
        {"agent": int(i), "t": float(f["diverged_at"])}
        for i, f in files.items()
        if math.isfinite(float(f["diverged_at"]))
    ]
    return sorted(found, key=lambda d: (d["t"], d["agent"]))


def stepping_spans(files: dict[int, dict[str, Any]]) -> dict[int, list[float] | None]:
    """Each agent's stepping, ``[start, end]`` in seconds since the first agent started (None: it never started).

    From its file's ``wall_start`` for ``wall_time_s``: the run's time, outside which
    no fault of the run is reported.
    """
    starts = [w for f in files.values() if math.isfinite(w := _wall_start(f))]
    t0 = min(starts, default=math.nan)
    out: dict[int, list[float] | None] = {}
    for i, f in files.items():
        a, took = seconds_since(_wall_start(f), t0), float(f.get("wall_time_s", math.nan))
        out[i] = None if a is None or not math.isfinite(took) else [a, round(a + took, 3)]
    return out


def processes_block(scn: Scenario, files: dict[int, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The summary's ``processes``: each agent's status, detail, steps done and stepping span, from its file.

    ``stepping_s`` is :func:`stepping_spans`'s; an agent without a file is ``missing``.
    """
    spans = stepping_spans(files)
    return {
        str(a.id): (
            {
                "status": str(files[a.id]["status"]),
                "detail": str(files[a.id]["detail"]),
                "steps_done": int(files[a.id]["steps_done"]),
                "stepping_s": spans[a.id],
            }
            if a.id in files
            else {"status": "missing", "detail": "no trajectory file", "steps_done": 0}
        )
        for a in scn.agents
    }


OUTAGE_JOIN_S = 0.5  # agents see one router death a few ms apart (up to a lease apart across hosts)


def seconds_since(wall: float | None, origin: float) -> float | None:
    """``wall - origin`` in seconds, to the millisecond; None for a ``wall`` that is None or not finite."""
    return None if wall is None or not math.isfinite(wall) else round(wall - origin, 3)


def _wall_start(f: dict[str, Any]) -> float:
    return float(f.get("wall_start", math.nan))


def run_start_wall(agent_dir: Path, ids: Sequence[int]) -> float:
    """The run's time origin: the wall-clock time the first agent started stepping (now, if none did)."""
    starts = [_wall_start(f) for i in ids if (f := load_agent_file(agent_dir, i)) is not None]
    starts = [w for w in starts if math.isfinite(w)]
    return min(starts) if starts else time.time()


def merge_router_outages(files: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """The summary's ``faults.router_outages``: every agent's intervals without a router, merged.

    Each agent's file holds ``router_outages`` (shape (n, 2), seconds since
    ``router_outages_origin``, wall clock; end NaN for one that lasted to its
    end). Only the part of an interval inside the agent's stepping (from
    ``wall_start`` for ``wall_time_s``) is the run's: one that began after the
    agent's last step (its farewell, its file, the teardown) is left out
    (:func:`outages_after_stepping` counts them), and one still on when it
    stopped stepping never came back within the run. Intervals that overlap, or
    lie within :data:`OUTAGE_JOIN_S` of each other, are one outage.

    Returns
    -------
    list of dict
        ``start_s``, ``end_s`` (None: the router never came back), ``duration_s``
        (for one that never came back, until the last of its agents stopped
        stepping: a lower bound) and ``agents`` (ids that saw it), in seconds
        since the first agent started stepping.
    """
    spans: list[tuple[float, float, int, float]] = []  # start, end (inf: open), agent, last time it was seen
    for i, f in files.items():
        ivs = np.asarray(f.get("router_outages", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        origin = float(f.get("router_outages_origin", _wall_start(f)))
        if not math.isfinite(origin):
            continue
        # Only what the agent saw while it stepped is the run's: after its last step it waits for its neighbours'
        # ends and writes its file, and a router that drops it then (a teardown, a congested link closed) is not.
        stopped = _wall_start(f) + float(f.get("wall_time_s", math.nan))
        for a, b in ivs:
            a, b = origin + a, origin + b
            if math.isfinite(stopped) and a > stopped:
                continue  # counted apart: outages_after_stepping
            if math.isfinite(stopped) and not b <= stopped:
                b = math.nan  # still on when the agent stopped stepping: it never came back within the run
            last = b if math.isfinite(b) else (stopped if math.isfinite(stopped) and stopped > a else a)
            spans.append((a, b if math.isfinite(b) else math.inf, int(i), last))
    starts = [_wall_start(f) for f in files.values()]
    t0 = min((w for w in starts if math.isfinite(w)), default=min((s[0] for s in spans), default=0.0))
    groups: list[list[Any]] = []
    for a, b, who, last in sorted(spans):
        if groups and a <= groups[-1][1] + OUTAGE_JOIN_S:
            g = groups[-1]
            g[1], g[3] = max(g[1], b), max(g[3], last)
            g[2].add(who)
        else:
            groups.append([a, b, {who}, last])
    return [
        {
            "start_s": round(a - t0, 3),
            "end_s": round(b - t0, 3) if math.isfinite(b) else None,
            "duration_s": round((b if math.isfinite(b) else last) - a, 3),
            "agents": sorted(who),
        }
        for a, b, who, last in groups
    ]


def outages_after_stepping(files: dict[int, dict[str, Any]]) -> int:
    """How many of the agents' router outages began after the agent had stopped stepping (not the run's)."""
    n = 0
    for f in files.values():
        ivs = np.asarray(f.get("router_outages", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        origin = float(f.get("router_outages_origin", _wall_start(f)))
        stopped = _wall_start(f) + float(f.get("wall_time_s", math.nan))
        n += int(np.sum(origin + ivs[:, 0] > stopped)) if math.isfinite(stopped) else 0
    return n


def degradation(
    scn: Scenario, complete: bool, faults: dict[str, Any], realtime_block: dict[str, Any] | None = None
) -> tuple[bool, list[str]]:
    """Whether router outages, lost agents, impostors, failed writes, missed deadlines or divergence degraded a run.

    Returns whether, and the notes that say why (a diverged agent is counted and named:
    ``faults["diverged"]``, :func:`diverged_agents`).

    A realtime run that had an outage is degraded: its agents went on stepping
    with what they last heard. A lockstep run that completed waited the outage
    out and is not (it equals the in-process result); one that did not complete
    is. A realtime run whose agents missed more than ``run.max_miss_fraction`` of
    their deadlines is degraded too: its steps used data older than the model says.
    """
    missed, miss_notes = _deadline_misses(scn, realtime_block or {})
    outages = faults.get("router_outages", [])
    realtime = scn.run.mode == "realtime"
    notes = []
    for o in outages:
        if o["end_s"] is not None:
            span = f"to {o['end_s']:g} s ({o['duration_s']:g} s)"
        else:
            span = f"on, for at least {o['duration_s']:g} s (it never came back)"
        what = f"router outage from t = {o['start_s']:g} s {span}, agents {o['agents']}"
        if realtime:
            notes.append(f"{what}: their realtime steps went on with the neighbour data they last had")
        elif complete:
            notes.append(f"{what}: lockstep waited it out; the result is unaffected")
        else:
            notes.append(what)
    for r in faults.get("router_restarts", []):
        if r["restarted_s"] is not None:
            back = f"restarted at t = {r['restarted_s']:g} s"
        else:
            back = f"not restarted: {r['why_not']}" if r.get("why_not") else "not restarted"
        notes.append(f"the router on {r['endpoint']} died (exit {r['exit_code']}) at t = {r['died_s']:g} s; {back}")
    lost = faults.get("agents_lost", [])
    notes += loss_warnings(lost, faults.get("remaining"))
    found, failed = faults.get("conflicts", []), faults.get("write_errors", [])
    notes += conflict_warnings(found) + write_warnings(failed)
    spoilt = bool(found) or bool(failed)
    diverged = faults.get("diverged", [])
    if diverged:
        first = diverged[0]["t"]
        at_first = [d["agent"] for d in diverged if d["t"] == first]
        shown = ", ".join(str(i) for i in at_first)
        notes.append(
            f"{len(diverged)} of {len(scn.agents)} agents diverged, the first at t = {first:g} s "
            f"(agent{'s' if len(at_first) > 1 else ''} {shown}): the result is degraded"
        )
    spoilt = spoilt or bool(diverged)
    notes += faults.get("agent_file_fields", [])  # named, not degrading: the samples stand in for them
    return (bool(outages) and (realtime or not complete)) or missed or bool(lost) or spoilt, notes + miss_notes


def _deadline_misses(scn: Scenario, rt: dict[str, Any]) -> tuple[bool, list[str]]:
    """Whether a realtime run missed more than ``run.max_miss_fraction`` of its deadlines, and the warnings.

    The warning gives the counts (steps due in the run's time, taken, missed) and what
    an agent behind its clock does (it runs late, it skips no step), with the slowest
    agent's steps over its stepping time; a second line says how many of the
    neighbours' messages were received, when some were not.
    """
    notes = _message_notes(rt)
    frac = rt.get("deadline_miss_fraction")
    if frac is None or not frac > scn.run.max_miss_fraction:  # not "<=": a NaN fraction is no miss
        return False, notes
    steps, due = rt.get("steps"), rt.get("steps_due")
    counts = f" ({rt.get('deadline_misses')} of {steps} steps taken; {due} due in T = {scn.run.T:g} s)" if due else ""
    per = {i: a for i, a in rt.get("per_agent_steps", {}).items() if a.get("steps_per_s") is not None}
    slow = ""
    if per:
        i, a = min(per.items(), key=lambda kv: kv[1]["steps_per_s"])
        behind = a.get("behind_at_end_s")
        end = f", its last step {behind:.3g} s behind its clock" if behind is not None else ""
        slow = (
            f"; behind its clock an agent skips no step, it runs late (every step taken, back to back, until it is "
            f"on time again): the slowest, agent {i}, took {a['steps_taken']} of its {a['steps_due']} steps in "
            f"{a['stepping_s']:.3g} s of stepping ({a['steps_per_s']:.0f} steps/s), {a['missed']} of them missed{end}"
        )
    return True, [
        f"realtime: {100 * frac:.1f} % of step deadlines missed at {1 / scn.run.dt:g} Hz{counts}, more than "
        f"run.max_miss_fraction = {scn.run.max_miss_fraction:g}{slow}: the result is degraded",
        *notes,
    ]


MESSAGES_WARN = 0.99  # a realtime run that received fewer of its neighbours' messages than this says so


def _message_notes(rt: dict[str, Any]) -> list[str]:
    """A realtime note when the agents received less than :data:`MESSAGES_WARN` of what their neighbours published."""
    m = rt.get("neighbour_messages")
    if not m or not m["expected"] or m["received"] >= MESSAGES_WARN * m["expected"]:
        return []
    age = rt.get("data_age_s", {}).get("p50")
    used = f" (data age p50 {age:.3g} s over {rt.get('data_age_values')} values used)" if age is not None else ""
    return [
        f"realtime: {m['received']} of the {m['expected']} messages the neighbours published reached their "
        f"receiver before it stopped ({100 * m['received'] / m['expected']:.1f} %; {m['sent']} messages sent in all, "
        f"telemetry included); each step used the newest it had{used}"
    ]


def _dist(a: np.ndarray) -> dict[str, float | None]:
    a = a[np.isfinite(a)]
    if not a.size:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def network_stats(scn: Scenario, files: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Sum the agents' files into the summary's ``network`` block."""

    def total(key: str) -> int:
        return int(sum(int(f.get(key, 0)) for f in files.values()))  # an older agent file may lack a count

    lat = np.concatenate([f["latency"].astype(float) for f in files.values()]) if files else np.zeros(0)
    published, expected = neighbour_messages(scn, files)
    return {
        "mode": scn.run.mode,
        # Messages on the wire (a lockstep batch is one), and the data states they carried (a batch counts each
        # step, as the engine counts messages per link, and as messages_received does).
        "messages_sent": total("sent"),
        "data_messages_sent": published,
        "deliveries_expected": expected,
        "states_sent": total("states_sent"),
        "messages_received": total("received"),
        "messages_dropped": total("dropped"),
        "bytes_sent": total("bytes_sent"),
        "malformed": total("malformed"),
        "stale": total("stale"),
        "foreign": total("foreign"),
        "duplicate": total("duplicate"),
        "resent": total("resent"),
        "resend_copies": total("resend_copies"),
        "implausible": total("implausible"),
        "conflict": total("conflict"),
        "inconsistent": total("inconsistent"),
        "latency_s": _dist(lat),
        # Lockstep lookahead: the agents sending several steps' states per message, and how many (run.lookahead).
        "states_per_message": {str(i): int(f["batch"]) for i, f in files.items() if int(f.get("batch", 1)) > 1},
    }


def neighbour_messages(scn: Scenario, files: dict[int, dict[str, Any]]) -> tuple[int | None, int | None]:
    """Data messages the agents published (one per update) and the deliveries they owe their neighbours' links.

    An agent publishes once per update, to every neighbour: link j -> i expects
    agent j's ``updates_done``. (None, None) when a file does not say (an older one).
    """
    if not all("updates_done" in f for f in files.values()):
        return None, None
    done = {i: int(f["updates_done"]) for i, f in files.items()}
    expected = sum(done.get(j, 0) for a in scn.agents if a.id in files for j in a.neighbours)
    return sum(done.values()), expected


def _agent_steps(f: dict[str, Any]) -> dict[str, Any]:
    """One agent's realtime steps: due in the run's time, taken, missed, over how long, how far behind at the end."""
    taken, wall = len(f["lateness"]), float(f["wall_time_s"])
    err = f.get("start_error", ())
    return {
        "steps_due": int(f["n_steps"]),
        "steps_taken": taken,
        "missed": int(f["deadline_misses"]),
        "stepping_s": wall,
        "steps_per_s": taken / wall if taken and wall > 0 else None,
        "behind_at_end_s": float(err[-1]) if len(err) else None,
    }


WHEN_BEHIND = "runs late: every step is taken, back to back, until the agent is on time again; none is skipped"


def realtime_stats(scn: Scenario, files: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Gather the summary's ``realtime`` block: steps due, taken and missed, data ages, lateness, message counts.

    ``steps`` are the steps taken (one ``lateness`` entry each), ``steps_due`` those the
    agents' clocks made due in ``run.T``; ``per_agent_steps`` (:func:`_agent_steps`) has
    each agent's, with its steps over its stepping time (``wall_time_s``, from its start
    to its last step's end). ``data_age_s`` is over ``data_age_values``: every neighbour
    value used, at every step taken. ``neighbour_messages``: the data messages the
    neighbours published to the agents' links (``expected``), those received, all sent.
    """
    ages = np.concatenate([f["ages"].astype(float) for f in files.values()]) if files else np.zeros(0)
    late = np.concatenate([f["lateness"].astype(float) for f in files.values()]) if files else np.zeros(0)
    steps = int(sum(len(f["lateness"]) for f in files.values()))
    misses = int(sum(int(f["deadline_misses"]) for f in files.values()))
    _, expected = neighbour_messages(scn, files)
    received, sent = (int(sum(int(f.get(k, 0)) for f in files.values())) for k in ("received", "sent"))
    return {
        "rate_hz": 1.0 / scn.run.dt,
        "when_behind": WHEN_BEHIND,
        "steps_due": int(sum(int(f["n_steps"]) for f in files.values())),
        "steps": steps,
        "deadline_misses": misses,
        "deadline_miss_fraction": misses / steps if steps else None,
        "data_age_s": _dist(ages),
        "data_age_values": len(ages),
        "step_lateness_s": _dist(late),
        "neighbour_messages": {"expected": expected, "received": received, "sent": sent},
        "per_agent_steps": {str(i): _agent_steps(f) for i, f in files.items()},
        "per_agent_deadline_misses": {str(i): int(f["deadline_misses"]) for i, f in files.items()},
        # Achieved control updates per second of wall time, and how far each step started from when it was
        # meant to (including the injected jitter), per agent.
        "per_agent_update_rate_hz": {  # None for an agent that never stepped (no rate: not NaN)
            str(i): float(f["update_rate_hz"]) if math.isfinite(float(f["update_rate_hz"])) else None
            for i, f in files.items()
            if "update_rate_hz" in f
        },
        "per_agent_start_error_s": {
            str(i): _dist(f["start_error"].astype(float)) for i, f in files.items() if "start_error" in f
        },
    }
