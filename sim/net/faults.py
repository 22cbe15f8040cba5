"""Agents lost during a networked run: who, when, how fast it was noticed, and what team was left.

Each agent's file lists the agents it saw lost (``lost``: id, step, wall time
noticed, wall time last heard from; :mod:`agents.node.process`). This module merges those
lists into the summary's ``faults.agents_lost``, describes the graph the others
went on with (``faults.remaining``) and measures how well that team tracked the
average of its own references, which is the best it can do without the lost
agents' references.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from sim.results.metrics import summarise
from sim.scenario.model import Scenario


def agents_lost(
    scn: Scenario, files: Mapping[int, Mapping[str, Any]], exited_at: Mapping[int, float] | None = None
) -> list[dict[str, Any]]:
    """The summary's ``faults.agents_lost``: one entry per agent another agent saw lost.

    Parameters
    ----------
    scn : Scenario
    files : mapping
        Agent id -> its file's arrays (:func:`agents.wire.agentfile.load_agent_file`).
    exited_at : mapping, optional
        Agent id -> wall-clock time its process was seen to end (the launcher's);
        without it, detection is measured from the last message heard from it.

    Returns
    -------
    list of dict
        ``id``; ``t``, the model time of the first step at which an agent noticed;
        ``noticed_by`` (ids); ``detected_after_s``, from the process's end as the
        launcher saw it (its reaper thread: on a loaded machine a few
        milliseconds late, so this can be slightly negative) or, with
        ``detected_from = "last message"``, from the last message a neighbour had
        from it, to the first notice; ``samples_until_s``, the last sample of the
        lost agent's own file (None if it left none); ``rejoined_t``, the model
        time at which the first agent saw its token again (realtime ``--rejoin``;
        None if it never came back); ``resumed_t``, the model time of the first
        step it took back, as its own file says (later than ``rejoined_t``: a
        rejoining agent declares its token, then starts ``start_margin_s`` ahead
        of the run's clock; None if its file does not say).
    """
    seen: dict[int, list[tuple[int, int, float, float]]] = {}
    back: dict[int, list[int]] = {}
    for i, f in files.items():
        rows = np.asarray(f.get("lost", np.zeros((0, 4))), dtype=float).reshape(-1, 4)
        for j, k, noticed, heard in rows:
            seen.setdefault(int(j), []).append((int(i), int(k), float(noticed), float(heard)))
        for j, k, _ in np.asarray(f.get("rejoined", np.zeros((0, 3))), dtype=float).reshape(-1, 3):
            back.setdefault(int(j), []).append(int(k))
    out = []
    for j, rows in sorted(seen.items()):
        noticed = min(r[2] for r in rows)
        died = (exited_at or {}).get(j, math.nan)
        basis = "process exit"
        if not math.isfinite(died):
            heard = [r[3] for r in rows if math.isfinite(r[3])]
            died, basis = (max(heard) if heard else math.nan), "last message"
        own = files.get(j)
        t_own = own.get("t") if own is not None else None
        lost_k = min(r[1] for r in rows)
        mine = np.asarray(own.get("resumed", np.zeros((0, 2))) if own is not None else np.zeros((0, 2)), dtype=float)
        resumed = [int(k) for k, _ in mine.reshape(-1, 2) if k >= lost_k]
        out.append(
            {
                "id": j,
                "t": round(lost_k * scn.run.dt, 9),
                "noticed_by": sorted(r[0] for r in rows),
                "detected_after_s": round(noticed - died, 4) if math.isfinite(died) else None,
                "detected_from": basis,
                "samples_until_s": float(t_own[-1]) if t_own is not None and len(t_own) else None,
                "rejoined_t": round(min(back[j]) * scn.run.dt, 9) if j in back else None,
                "resumed_t": round(min(resumed) * scn.run.dt, 9) if resumed else None,
            }
        )
    return out


def remaining_graph(scn: Scenario, lost: set[int]) -> dict[str, Any]:
    """The graph without the ``lost`` agents: ``agents``, ``edges`` (i < j), ``connected`` and ``components``."""
    keep = [a.id for a in scn.agents if a.id not in lost]
    nbrs = {a.id: [j for j in a.neighbours if j not in lost] for a in scn.agents if a.id not in lost}
    edges = sorted({(min(i, j), max(i, j)) for i, js in nbrs.items() for j in js})
    comps: list[list[int]] = []
    left = set(keep)
    while left:
        todo, comp = [min(left)], set()
        while todo:
            i = todo.pop()
            if i in comp:
                continue
            comp.add(i)
            todo.extend(j for j in nbrs[i] if j not in comp)
        left -= comp
        comps.append(sorted(comp))
    return {
        "agents": keep,
        "edges": [list(e) for e in edges],
        "connected": len(comps) <= 1,
        "components": comps,
    }


def remaining_block(scn: Scenario, res: Any, lost: list[dict[str, Any]]) -> dict[str, Any]:
    """``faults.remaining``: the graph left and how its agents tracked the average of their own references.

    The metrics are :func:`sim.results.metrics.summarise` over the remaining agents'
    columns for the whole run, against the mean of the remaining agents'
    references (each part of a disconnected graph is still measured against the
    mean of all remaining agents: it shows how far apart the parts drift).
    """
    gone = {e["id"] for e in lost}
    block = remaining_graph(scn, gone)
    cols = [n for n, a in enumerate(scn.agents) if a.id not in gone]
    r = res.r[:, cols]
    block["metrics"] = summarise(res.t, res.x[:, cols], r, r.mean(axis=1), scn.run.tail_from, bool(res.diverged))
    return block


def loss_warnings(lost: list[dict[str, Any]], remaining: Mapping[str, Any] | None) -> list[str]:
    """A warning per lost agent, and one if the graph left is disconnected."""
    notes = []
    for e in lost:
        took = "" if e["detected_after_s"] is None else f", noticed {e['detected_after_s']:.3g} s after its "
        took += "" if e["detected_after_s"] is None else e["detected_from"]
        back = ""
        if e.get("resumed_t") is not None:
            seen = f" (its token seen again at t = {e['rejoined_t']:g} s)" if e.get("rejoined_t") is not None else ""
            back = f"; it rejoined and stepped again from t = {e['resumed_t']:g} s{seen}"
        notes.append(
            f"agent {e['id']} lost at t = {e['t']:g} s{took}; the others went on without it{back}: the result is "
            "not the scenario's"
        )
    if remaining is not None and not remaining["connected"]:
        notes.append(
            f"the graph left after the loss is disconnected ({remaining['components']}): its parts cannot agree"
        )
    return notes


# --------------------------------------------------------------------------- impostors and forged statuses
_CONFLICT_KINDS = {0: "content", 1: "session", 2: "inconsistent status"}  # agents.node.incoming CONTENT, SESSION, ...


def conflicts(files: Mapping[int, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The summary's ``faults.conflicts``: per agent impersonated and kind, who saw it and at which steps.

    Each agent's file logs its first conflicts (``conflicts``: sender, step, kind:
    two different messages of a step, a second session publishing as the sender,
    or a ``diverged`` status its sender's data contradicted) and counts them all
    (``conflict``, ``inconsistent``).

    Returns
    -------
    list of dict
        ``agent`` (the id published as), ``kind`` (``content``, ``session`` or
        ``inconsistent status``), ``seen_by`` (ids) and ``steps`` (the first few, ascending).
    """
    seen: dict[tuple[int, int], tuple[set[int], set[int]]] = {}
    for i, f in files.items():
        for j, m, kind in np.asarray(f.get("conflicts", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3):
            by, steps = seen.setdefault((int(j), int(kind)), (set(), set()))
            by.add(int(i))
            steps.add(int(m))
    return [
        {"agent": j, "kind": _CONFLICT_KINDS.get(kind, str(kind)), "seen_by": sorted(by), "steps": sorted(steps)[:5]}
        for (j, kind), (by, steps) in sorted(seen.items())
    ]


def conflict_warnings(found: list[dict[str, Any]]) -> list[str]:
    """A warning per agent impersonated, and per ``diverged`` status not honoured."""
    notes = []
    for e in found:
        by = f"seen by {ids_text(e['seen_by'])}"
        if e["kind"] == "inconsistent status":
            notes.append(
                f"agent {e['agent']} was said to have diverged (step {e['steps'][0]}) while its data kept coming "
                f"({by}): a forged or inconsistent status, not honoured; the result is degraded"
            )
        else:
            how = "two different messages of one step" if e["kind"] == "content" else "a second session's messages"
            notes.append(
                f"two sessions publish as agent {e['agent']} ({how}, {by}, from step {e['steps'][0]}): "
                "someone impersonates it; the result is degraded"
            )
    return notes


# --------------------------------------------------------------------------- failed writes
def write_errors(
    ends: Mapping[int, Mapping[str, Any]],
    recorder: Mapping[str, Any] | None,
    files: Mapping[int, Mapping[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """The summary's ``faults.write_errors``: ``who`` (``agent 3``, ``recorder``), ``what``, ``errno``, ``reason``.

    ``ends`` are the agents' end records (:func:`agents.node.trajectory.read_end_record`);
    ``recorder`` its ``recorder-stats.json`` (its ``write_errors``: what, errno, error);
    ``files`` the agents' files as assembled, for ``kept_until_s``: an agent's
    last sample on disk (None: none).
    """
    out = []
    for i, rec in sorted(ends.items()):
        t = (files or {}).get(i, {}).get("t")
        kept = float(t[-1]) if t is not None and len(t) else None
        for e in rec.get("write_errors", []):
            entry = {k: e.get(k) for k in ("what", "errno", "reason", "count")}
            out.append({"who": f"agent {i}", **entry, "kept_until_s": kept})
    for e in (recorder or {}).get("write_errors", []) or []:  # sim.record.live: who, what, errno, error
        if isinstance(e, Mapping):
            out.append(
                {
                    "who": "recorder",
                    "what": e.get("what"),
                    "errno": e.get("errno"),
                    "reason": e.get("error"),
                    "count": 1,
                }  # fmt: skip
            )
    return out


def write_warnings(errors: list[dict[str, Any]]) -> list[str]:
    """One warning per writer that failed: what it could not write, why, and what the run kept."""
    notes = []
    for e in errors:
        why = f"{e['errno']}: {e['reason']}" if e.get("errno") else str(e.get("reason"))
        kept = ""
        if e["who"].startswith("agent ") and e["what"] == "agent file":
            t = e.get("kept_until_s")
            kept = (
                f"; its part files hold its samples up to t = {t:g} s, the rest is lost"
                if t is not None
                else "; nothing of it was kept"
            )
        notes.append(f"{e['who']} could not write its {e['what']} ({why}){kept}: the result is degraded")
    return notes


def ids_text(ids: list[int], most: int = 5) -> str:
    """``agents 2, 4`` for a few ids; ``agents 1, 2, 3, 4, 5 and 195 more`` beyond ``most``."""
    shown = ", ".join(str(i) for i in ids[:most])
    more = f" and {len(ids) - most} more" if len(ids) > most else ""
    return f"agent{'s' if len(ids) != 1 else ''} {shown}{more}"
