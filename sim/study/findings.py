"""The runs each stated finding's number comes from, beyond the crossovers: what the default step check adds.

The report states two numbers that are not crossovers, each marked by the check of its own
runs (:func:`sim.study.report.marks.mark_convergence`): the asymmetric-loss drift (per
algorithm and every-link loss, the symmetric run and the worst one-way run, the two numbers
of :func:`sim.study.report.asymmetric.asym_section`'s sentence), and the trade-off map's
headline (the count of pairs each algorithm wins: every run of the map at its held values,
:func:`sim.study.report.runs.rows_at`). The selection below follows those sections; a change
there must be made here too (``tests/test_sweep_auto.py`` checks they agree).
"""

from __future__ import annotations

import math
import re
from typing import Any

from sim.study.crossover import Found
from sim.study.dataset import Sweep
from sim.study.envelope import TUNING_KEYS, envelope_crossings, tuning_keys
from sim.study.grid import MISSING
from sim.study.report.runs import map_data, map_laws, rows_at, same_value
from sim.study.report.text import LINKS_KEY, LOSS_KEY, one_way_loss

Key = tuple[int, int]


def link_key(sw: Sweep) -> str | None:
    """The key that makes one direction of a link lossy (``network.links`` or ``network.links.N.loss.p``)."""
    if LINKS_KEY in sw.grid and any(one_way_loss(v) for v in sw.grid[LINKS_KEY]):
        return LINKS_KEY
    return next((k for k in sw.keys if re.fullmatch(r"network\.links\.\d+\.loss\.p", k)), None)


def link_points(sw: Sweep, lkey: str, p_sym: Any) -> list[tuple[float, Any, str]]:
    """(loss of the overridden direction, grid value, ``"symmetric"`` or ``"one-way"``), as the report orders them."""
    base = sw.scenario_value(LOSS_KEY)
    p_every = p_sym if p_sym is not None else (0.0 if base is MISSING and sw.manifest.get("scenario_raw") else base)
    pts = []
    for v in sw.grid[lkey]:
        if lkey == LINKS_KEY:
            one = one_way_loss(v)
            if v == []:
                pts.append((float(p_every) if isinstance(p_every, int | float) else math.nan, v, "symmetric"))
            elif one is not None:
                pts.append((one[0], v, "one-way"))
        else:
            same = isinstance(p_every, int | float) and same_value(v, p_every)
            pts.append((float(v), v, "symmetric" if same else "one-way"))
    return sorted(pts, key=lambda p: (math.isnan(p[0]), p[0]))


def asymmetric_runs(sw: Sweep) -> set[Key]:
    """The runs of the asymmetric-loss sentences: per algorithm and every-link loss, the symmetric and worst one-way."""
    lkey = link_key(sw)
    if lkey is None:
        return set()
    held = sw.held([lkey, LOSS_KEY])
    keys: set[Key] = set()
    for alg in [a for a in sw.algorithms if a == 2] or sw.algorithms:
        for p_sym in sw.grid.get(LOSS_KEY, [None]):
            found = []
            for x, v, marker in link_points(sw, lkey, p_sym):
                rows = sw.where(alg, {**held, lkey: v} | ({LOSS_KEY: p_sym} if p_sym is not None else {}))
                if rows:
                    found.append((x, marker, rows))
            worst = max((p for p in found if p[1] == "one-way"), key=lambda p: p[0], default=None)
            sym = next((p for p in found if p[1] == "symmetric"), None)
            for p in (worst, sym) if worst else ():
                if p is not None:
                    keys |= {(r["cell"], r["rep"]) for r in p[2]}
    return keys


def map_runs(sw: Sweep) -> set[Key]:
    """The runs of the trade-off map's headline (every pair it counts): the map's runs at its held values."""
    keys: set[Key] = set()
    for law in map_laws(sw):  # one map per adaptation law
        md = map_data(sw, law)
        if md is not None:
            keys |= {(r["cell"], r["rep"]) for r in rows_at(sw, md.held)}
    return keys


def finding_runs(sw: Sweep) -> dict[str, set[Key]]:
    """Each non-crossover finding's runs, by the finding's name (empty sets left out)."""
    got = {"asymmetric-loss drift": asymmetric_runs(sw), "trade-off map headline": map_runs(sw)}
    return {k: v for k, v in got.items() if v}


def _run_tuning(sw: Sweep, alg: int, tuning: dict[str, Any] | None) -> dict[str, Any]:
    """The tuning keys' values of ``alg``'s runs at an envelope point, as :func:`sim.study.envelope.best_at` reads them.

    A tuning key ``alg`` does not read is at its first value (its runs are the same at each);
    a cell where every tuning diverged is checked at the first value of each key.
    """
    keys = tuning_keys(sw, alg)
    fixed = {k: sw.first(k) for k in sw.keys if k in TUNING_KEYS and k not in keys}
    return {**fixed, **(tuning if tuning is not None else {k: sw.first(k) for k in keys})}


def envelope_found(sw: Sweep) -> list[Found]:
    """Each envelope crossover as a :class:`Found` whose points name each algorithm's best tuning (``t1``, ``t2``).

    Only the lines where a tuning was swept and the envelopes cross (the envelope findings the
    report states); a point's ``e1``/``e2`` is the envelope's value, and its runs are those of
    the tuning that achieved it at dt, so the check recomputes the crossover of those tunings.
    """
    out = []
    for c in envelope_crossings(sw):
        if not (c.tuned and c.envelope.crosses):
            continue
        pts = [{"x": p["x"], "e1": p["e1"]["best"], "e1_ci95": p["e1"]["best_ci95"], "e2": p["e2"]["best"],
                "e2_ci95": p["e2"]["best_ci95"], "t1": _run_tuning(sw, 1, p["e1"]["tuning"]),
                "t2": _run_tuning(sw, 2, p["e2"]["tuning"])} for p in c.points]  # fmt: skip
        out.append(Found(c.key, c.held, (c.xs[0], c.xs[-1]), c.envelope, pts))
    return out


__all__ = ["asymmetric_runs", "envelope_found", "finding_runs", "link_key", "link_points", "map_runs"]
