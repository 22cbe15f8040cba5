"""Each algorithm at its best: the envelope of its tail error over the tuning keys swept, and its crossover.

A *tuning key* is a grid key that tunes an algorithm rather than the situation it runs in:
the boundary layer's time constant ``algorithm.layer_s``, a numeric width ``algorithm.eps``
and the gains. A gain only one algorithm reads is tuning for that one only
(:data:`READ_BY`: ``beta`` is Algorithm 1's sign gain, ``eta``, ``kappa``, ``gamma`` and
``mu`` are Algorithm 2's filter gains). The other grid keys but ``algorithm.id`` make the
*cells*. Per algorithm and cell, the envelope is the lowest seeds' mean of the metric over
the algorithm's tunings in the grid, with its 95 % interval and the tuning that achieved it;
a tuning at which any seed diverged is not a candidate (if every tuning diverged, the cell
is diverged). Along each crossover key the envelopes' crossover
(:func:`sim.study.crossover.crossing` on the envelope's :class:`Stat`) is given beside the
crossover at the default tuning (the scenario's value of every tuning key).

The minimum over tunings is taken on noisy means, so with few seeds it is biased low by about
the spread of the intervals; the report gives each best value's own interval.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields
from typing import Any

from agents.model.controllers import LAYER_TIME_S
from agents.model.spec import Gains
from sim.scenario.algorithm import DEFAULT_SIGMA
from sim.study.crossover import TRACK, Crossing, crossing, crossover_keys
from sim.study.dataset import Stat, Sweep, stat
from sim.study.grid import MISSING, canon

TUNING_KEYS = (
    "algorithm.layer_s",
    "algorithm.eps",
    *(f"algorithm.{g}" for g in ("beta", "alpha", "eta", "kappa", "gamma", "mu", "sigma")),
)
"""Grid keys that tune an algorithm (when swept) instead of setting the situation."""

READ_BY = {
    "algorithm.beta": (1,),
    "algorithm.eta": (2,),
    "algorithm.kappa": (2,),
    "algorithm.gamma": (2,),
    "algorithm.mu": (2,),
}
"""Tuning keys read by one algorithm only; the others (the layer, eps, alpha, sigma) tune both."""

DEFAULTS: dict[str, Any] = {
    "algorithm.layer_s": LAYER_TIME_S,
    "algorithm.eps": "auto",
    "algorithm.sigma": DEFAULT_SIGMA,
    **{f"algorithm.{f.name}": f.default for f in fields(Gains)},
}
"""A tuning key's value when the scenario does not set it (:class:`agents.model.spec.Gains`'s defaults)."""


def tuning_keys(sw: Sweep, algorithm: int) -> list[str]:
    """The tuning keys ``algorithm`` reads that the grid sweeps (two or more values), in grid order."""
    return [k for k in sw.keys if k in TUNING_KEYS and len(sw.grid[k]) >= 2 and algorithm in READ_BY.get(k, (1, 2))]


def default_tuning(sw: Sweep, keys: list[str]) -> dict[str, Any] | None:
    """The scenario's value of each of ``keys`` (a tuning), or None when one is not known or not in the grid."""
    out: dict[str, Any] = {}
    for k in keys:
        v = sw.scenario_value(k)
        if v is MISSING:
            v = DEFAULTS.get(k, MISSING)
        if v is MISSING or not any(canon(v) == canon(g) for g in sw.grid[k]):
            return None
        out[k] = v
    return out


@dataclass
class Best:
    """One algorithm's envelope at one cell.

    Attributes
    ----------
    best : Stat
        The lowest seeds' mean over the non-diverged tunings (a diverged Stat if every tuning diverged).
    tuning : dict or None
        The tuning keys' values that achieved it (None if every tuning diverged).
    default : Stat or None
        The cell at the default tuning (None if the default tuning is not in the grid).
    tunings : int
        Tunings with runs in this cell.
    diverged : int
        Of those, tunings at which a seed diverged (never the best).
    """

    best: Stat
    tuning: dict[str, Any] | None
    default: Stat | None
    tunings: int
    diverged: int

    def as_json(self) -> dict[str, Any]:
        """The cell as report.json writes it."""
        d = self.default
        return {
            "best": self.best.mean,
            "best_ci95": self.best.half,
            "n": self.best.n,
            "tuning": self.tuning,
            "default": None if d is None else d.mean,
            "default_ci95": None if d is None else d.half,
            "default_diverged": None if d is None else d.diverged,
            "tunings": self.tunings,
            "diverged_tunings": self.diverged,
        }


def best_at(sw: Sweep, alg: int, cell: dict[str, Any], metric: str = TRACK) -> Best:
    """``alg``'s envelope at ``cell`` (values of the non-tuning keys): the best non-diverged tuning.

    Each tuning's cell is one look-up in the sweep's own index of its rows (:meth:`Sweep.where`).
    """
    where = sw.where
    keys = tuning_keys(sw, alg)
    # a tuning key only the other algorithm reads: this one's runs are the same at each value, take the first
    fixed = {k: sw.first(k) for k in sw.keys if k in TUNING_KEYS and k not in keys and k not in cell}
    best: tuple[Stat, dict[str, Any]] | None = None
    worst: Stat | None = None
    seen = diverged = 0
    for combo in itertools.product(*(sw.grid[k] for k in keys)):
        tuning = dict(zip(keys, combo, strict=True))
        s = stat(where(alg, {**cell, **fixed, **tuning}), metric)
        if s.n == 0:
            continue
        seen += 1
        if s.diverged or s.mean is None:
            diverged += 1
            worst = worst or s
            continue
        if best is None or s.mean < best[0].mean:  # type: ignore[operator]
            best = (s, tuning)
    default = default_tuning(sw, keys)
    dstat = None if default is None else stat(where(alg, {**cell, **fixed, **default}), metric)
    if best is None:
        return Best(worst or Stat(None, None, 0, 0), None, dstat, seen, diverged)
    return Best(best[0], best[1], dstat, seen, diverged)


@dataclass
class EnvelopeCrossing:
    """Along one key at one held cell: the envelopes' crossover beside the default tuning's."""

    key: str
    held: dict[str, Any]
    xs: list[float]
    envelope: Crossing
    default: Crossing | None
    points: list[dict[str, Any]] = field(default_factory=list)
    tuned: bool = True  # whether some point had two or more tunings (else the envelope is the default)

    def as_json(self) -> dict[str, Any]:
        """The crossover pair as report.json writes it (each as :class:`sim.study.crossover.Crossing`'s fields)."""
        return {
            "key": self.key,
            "held": self.held,
            "range": [self.xs[0], self.xs[-1]],
            "envelope": vars(self.envelope),
            "default": None if self.default is None else vars(self.default),
            "tuned": self.tuned,
            "points": self.points,
        }


def cell_keys(sw: Sweep) -> list[str]:
    """The grid keys that make a cell: every key but ``algorithm.id`` and the tuning keys swept."""
    tuning = set(tuning_keys(sw, 1)) | set(tuning_keys(sw, 2))
    return [k for k in sw.keys if k != "algorithm.id" and k not in tuning]


def envelope_crossings(sw: Sweep, metric: str = TRACK) -> list[EnvelopeCrossing]:
    """Along every crossover key, at every held cell with both algorithms at two or more points."""
    if sw.algorithms != [1, 2]:
        return []
    keys = cell_keys(sw)
    out = []
    for key in [k for k in crossover_keys(sw) if k in keys]:
        others = [k for k in keys if k != key]
        for combo in itertools.product(*(sw.grid[k] for k in others)):
            held = dict(zip(others, combo, strict=True))
            xs, b1, b2 = [], [], []
            for x in sorted(sw.grid[key]):
                a, b = best_at(sw, 1, {**held, key: x}, metric), best_at(sw, 2, {**held, key: x}, metric)
                if a.best.n and b.best.n:
                    xs.append(float(x))
                    b1.append(a)
                    b2.append(b)
            if len(xs) < 2:
                continue
            env = crossing(xs, [a.best for a in b1], [b.best for b in b2])
            with_default = all(a.default is not None and a.default.n for a in (*b1, *b2))
            dflt = crossing(xs, [a.default for a in b1], [b.default for b in b2]) if with_default else None  # type: ignore[misc]
            pts = [{"x": x, "e1": a.as_json(), "e2": b.as_json()} for x, a, b in zip(xs, b1, b2, strict=True)]
            tuned = any(b.tunings > 1 for b in (*b1, *b2))
            out.append(EnvelopeCrossing(key, held, xs, env, dflt, pts, tuned))
    return out


def envelope_block(sw: Sweep, metric: str = TRACK) -> dict[str, Any] | None:
    """report.json's ``envelope`` block, or None when no tuning key is swept.

    ``tuning_keys`` and ``default_tuning`` per algorithm, ``cells`` (every cell, each
    algorithm's :meth:`Best.as_json`) and ``crossovers`` (:meth:`EnvelopeCrossing.as_json`).
    """
    per_alg = {a: tuning_keys(sw, a) for a in sw.algorithms}
    if not any(per_alg.values()):
        return None
    keys = cell_keys(sw)
    cells = []
    for combo in itertools.product(*(sw.grid[k] for k in keys)):
        cell = dict(zip(keys, combo, strict=True))
        by_alg = {str(a): best_at(sw, a, cell, metric) for a in sw.algorithms}
        if any(b.best.n for b in by_alg.values()):
            cells.append({"cell": cell, **{a: b.as_json() for a, b in by_alg.items()}})
    return {
        "metric": metric,
        "tuning_keys": {str(a): k for a, k in per_alg.items()},
        "default_tuning": {str(a): default_tuning(sw, k) for a, k in per_alg.items()},
        "cell_keys": keys,
        "cells": cells,
        "crossovers": [c.as_json() for c in envelope_crossings(sw, metric)],
    }


__all__ = [
    "DEFAULTS",
    "READ_BY",
    "TUNING_KEYS",
    "Best",
    "EnvelopeCrossing",
    "best_at",
    "cell_keys",
    "default_tuning",
    "envelope_block",
    "envelope_crossings",
    "tuning_keys",
]
