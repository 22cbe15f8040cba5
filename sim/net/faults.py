"""Agents lost during a networked run: who, when, how fast it was noticed, and what team was left.

Each agent's file lists the agents it saw lost (``lost``: id, step, wall time
noticed, wall time last heard from; :mod:`agents.node`). This module merges those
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
        Agent id -> its file's arrays (:func:`agents.agentfile.load_agent_file`).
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
        time at which the first agent took it back (realtime ``--rejoin``; None
        if it never came back).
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
        out.append(
            {
                "id": j,
                "t": round(min(r[1] for r in rows) * scn.run.dt, 9),
                "noticed_by": sorted(r[0] for r in rows),
                "detected_after_s": round(noticed - died, 4) if math.isfinite(died) else None,
                "detected_from": basis,
                "samples_until_s": float(t_own[-1]) if t_own is not None and len(t_own) else None,
                "rejoined_t": round(min(back[j]) * scn.run.dt, 9) if j in back else None,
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
        notes.append(
            f"agent {e['id']} lost at t = {e['t']:g} s{took}; the others went on without it: the result is "
            "not the scenario's"
        )
    if remaining is not None and not remaining["connected"]:
        notes.append(
            f"the graph left after the loss is disconnected ({remaining['components']}): its parts cannot agree"
        )
    return notes
