"""Where Algorithm 2's tail tracking error crosses Algorithm 1's, along one grid key, with an interval.

Along a key ``x`` (a comm key: Algorithm 2's error moves; a sensing key: Algorithm 1's
does), at every combination of the other grid keys that the data set holds, the
difference ``D(x) = e2(x) - e1(x)`` of the seeds' mean errors is interpolated linearly
between grid points, and its first change of sign is the crossover. Its interval is
where the seeds' 95 % intervals overlap around it: the connected stretch of ``x``
about the crossover on which ``(e2 - h2) - (e1 + h1) <= 0 <= (e2 + h2) - (e1 - h1)``,
both bounds interpolated the same way (exact for piecewise-linear bounds). A
diverged cell's error counts as infinite: the crossover then lies between two grid
points and is not interpolated. One seed gives no interval.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from sim.study.dataset import Stat, Sweep, stat

TRACK = "tracking_error_max_tail"


@dataclass
class Crossing:
    """The crossover along one key at one held combination.

    Attributes
    ----------
    crosses : bool
        Whether the two errors change order in the range swept.
    value : float or None
        Interpolated crossover (None if it does not cross, or a diverged cell stops interpolation).
    low, high : float or None
        The interval (None with one seed); ``low_open``/``high_open`` when it reaches the range's end.
    lower_first : int or None
        The algorithm with the lower error at the start of the range (None if undecided).
    crossings : int
        Changes of order along the range.
    """

    crosses: bool
    value: float | None
    low: float | None
    high: float | None
    lower_first: int | None
    crossings: int
    low_open: bool = False
    high_open: bool = False
    note: str = ""


def _err(s: Stat) -> float:
    return math.inf if s.mean is None else s.mean


def _half(s: Stat) -> float:
    return 0.0 if s.half is None else s.half


def _neg_part(ga: float, gb: float) -> tuple[float, float] | None:
    """Where a linear function from ``ga`` (t = 0) to ``gb`` (t = 1) is <= 0, as a sub-interval of [0, 1]."""
    if ga <= 0 and gb <= 0:
        return 0.0, 1.0
    if ga > 0 and gb > 0:
        return None
    if not (math.isfinite(ga) and math.isfinite(gb)):
        return (0.0, 0.0) if ga <= 0 else (1.0, 1.0)  # an infinite end: only the finite end point is known
    t = ga / (ga - gb)
    return (0.0, t) if ga <= 0 else (t, 1.0)


def crossing(xs: Sequence[float], e1: Sequence[Stat], e2: Sequence[Stat]) -> Crossing:
    """The crossover of ``e2`` over ``e1`` along ``xs`` (ascending, at least two points)."""
    d = [_err(b) - _err(a) if not (math.isinf(_err(a)) and math.isinf(_err(b))) else math.nan
         for a, b in zip(e1, e2, strict=True)]  # fmt: skip
    pts = [(x, v, i) for i, (x, v) in enumerate(zip(xs, d, strict=True)) if not math.isnan(v)]
    signs = [(x, 1 if v > 0 else -1 if v < 0 else 0, v, i) for x, v, i in pts]
    first = next((sg for _, sg, _, _ in signs if sg != 0), 0)
    lower_first = None if first == 0 else (2 if first < 0 else 1)
    changes = []
    prev = None
    for x, sg, v, i in signs:
        if sg == 0:
            continue
        if prev is not None and sg != prev[1]:
            changes.append((prev, (x, sg, v, i)))
        prev = (x, sg, v, i)
    if not changes:
        return Crossing(False, None, None, None, lower_first, 0)
    (xa, _, va, ia), (xb, _, vb, ib) = changes[0]
    exact_zero = [x for x, sg, _, i in signs if sg == 0 and ia < i < ib]
    if exact_zero:
        value: float | None = exact_zero[0]
    elif math.isfinite(va) and math.isfinite(vb):
        value = xa + (xb - xa) * va / (va - vb)
    else:
        value = None
    note = "" if value is not None else "a diverged cell: not interpolated"
    if any(s.half is None for s in (*e1, *e2)):
        low = high = None
        if value is None:
            low, high = xa, xb
        return Crossing(True, value, low, high, lower_first, len(changes), note=note or "one seed: no interval")
    fav = [_err(b) - _half(b) - (_err(a) + _half(a)) for a, b in zip(e1, e2, strict=True)]
    unf = [_err(b) + _half(b) - (_err(a) - _half(a)) for a, b in zip(e1, e2, strict=True)]
    segs: list[tuple[float, float] | None] = []
    for k in range(len(xs) - 1):
        f = _neg_part(fav[k], fav[k + 1])
        u = _neg_part(-unf[k], -unf[k + 1])
        if f is None or u is None or max(f[0], u[0]) > min(f[1], u[1]):
            segs.append(None)
            continue
        t0, t1 = max(f[0], u[0]), min(f[1], u[1])
        segs.append((xs[k] + (xs[k + 1] - xs[k]) * t0, xs[k] + (xs[k + 1] - xs[k]) * t1))
    at = value if value is not None else 0.5 * (xa + xb)
    k0 = next((k for k in range(len(xs) - 1) if xs[k] <= at <= xs[k + 1] and segs[k] is not None), None)
    if k0 is None:
        return Crossing(True, value, xa, xb, lower_first, len(changes), note=note)
    lo_k = hi_k = k0
    while lo_k > 0 and segs[lo_k][0] == xs[lo_k] and segs[lo_k - 1] is not None and segs[lo_k - 1][1] == xs[lo_k]:  # type: ignore[index]
        lo_k -= 1
    while (hi_k < len(segs) - 1 and segs[hi_k][1] == xs[hi_k + 1] and segs[hi_k + 1] is not None  # type: ignore[index]
           and segs[hi_k + 1][0] == xs[hi_k + 1]):  # type: ignore[index]  # fmt: skip
        hi_k += 1
    low, high = segs[lo_k][0], segs[hi_k][1]  # type: ignore[index]
    return Crossing(True, value, low, high, lower_first, len(changes), low == xs[0], high == xs[-1], note)


def _numeric(vals: Sequence[Any]) -> bool:
    return all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals)


def crossover_keys(sw: Sweep) -> list[str]:
    """The grid keys a crossover is sought along: every comm and sensing key with two or more numbers."""
    return [k for k in sw.keys if k.startswith(("network.comm.", "network.sensing."))
            and len(sw.grid[k]) >= 2 and _numeric(sw.grid[k])]  # fmt: skip


@dataclass
class Found:
    """A crossover with where it was sought: the key, the held values, the range and the points."""

    key: str
    held: dict[str, Any]
    range: tuple[float, float]
    result: Crossing
    points: list[dict[str, Any]] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        """``{held, key, value, low, high, ...}`` as report.json writes it (value null where it does not cross)."""
        r = self.result
        return {
            "held": self.held,
            "key": self.key,
            "value": r.value,
            "low": r.low,
            "high": r.high,
            "crosses": r.crosses,
            "range": list(self.range),
            "low_open": r.low_open,
            "high_open": r.high_open,
            "lower_first": r.lower_first,
            "crossings": r.crossings,
            "note": r.note,
            "points": self.points,
        }


def crossovers(sw: Sweep, metric: str = TRACK) -> list[Found]:
    """Every key's crossover at every held combination the data set has both algorithms at two or more points."""
    if sw.algorithms != [1, 2]:
        return []
    out = []
    for key in crossover_keys(sw):
        others = [k for k in sw.keys if k not in (key, "algorithm.id")]
        xs_all = sorted(sw.grid[key])
        for combo in itertools.product(*(sw.grid[k] for k in others)):
            held = dict(zip(others, combo, strict=True))
            xs, s1, s2 = [], [], []
            for x in xs_all:
                a, b = stat(sw.where(1, {**held, key: x}), metric), stat(sw.where(2, {**held, key: x}), metric)
                if a.n and b.n:
                    xs.append(float(x))
                    s1.append(a)
                    s2.append(b)
            if len(xs) < 2:
                continue
            pts = [{"x": x, "e1": a.mean, "e1_ci95": a.half, "e2": b.mean, "e2_ci95": b.half}
                   for x, a, b in zip(xs, s1, s2, strict=True)]  # fmt: skip
            out.append(Found(key, held, (xs[0], xs[-1]), crossing(xs, s1, s2), pts))
    return out


__all__ = ["TRACK", "Crossing", "Found", "crossing", "crossover_keys", "crossovers"]
