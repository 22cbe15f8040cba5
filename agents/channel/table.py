"""Links as parallel arrays, one row each: what the vectorised draws and the loops read.

:func:`link_table` builds a :class:`LinkTable` once per set of links: their keys,
timing, loss parameters and delay parameters grouped by kind.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agents.channel.models import CHANNELS, STEP_TOL, Link
from agents.channel.ou import ou_coefficients
from agents.channel.streams import link_keys


@dataclass(frozen=True)
class LinkTable:
    """Links as parallel arrays, one row each (a batch repeats the links once per variant).

    Built by :func:`link_table`; every array has one entry per row.
    """

    links: tuple[Link, ...]
    key: NDArray
    src: NDArray
    dst: NDArray
    period: NDArray
    offset: NDArray
    every: NDArray
    reorder: NDArray
    stale_steps: NDArray  # float: inf for never
    duplicate: NDArray
    noise_std: NDArray
    delay_groups: tuple[tuple[str, NDArray, dict[str, NDArray]], ...] = ()
    loss: tuple[NDArray, ...] = ()  # (is_ge, p, r, loss_bad, loss_good) per row
    any_loss: bool = False
    timing: tuple[tuple[tuple[int, int, int], NDArray], ...] = ()  # ((period, offset, every), rows)
    # The steps of a row's messages are first + j * spacing, j its ordinal (first -1: it carries none).
    first: NDArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    spacing: NDArray = field(default_factory=lambda: np.ones(0, dtype=np.int64))
    # Sensing noise as an OU process (agents.channel.ou): correlation time (0: white), its a and c per row.
    noise_tau: NDArray = field(default_factory=lambda: np.zeros(0))
    ou_a: NDArray = field(default_factory=lambda: np.zeros(0))
    ou_c: NDArray = field(default_factory=lambda: np.zeros(0))

    @property
    def any_ou(self) -> bool:
        """Whether a noisy row's noise is an OU process (its values then carry a state)."""
        return bool(((self.noise_tau > 0) & (self.noise_std > 0)).any())

    @property
    def n(self) -> int:
        """Number of rows."""
        return len(self.links)


def link_table(links: Sequence[Link], dt: float) -> LinkTable:
    """The arrays of ``links`` for vectorised draws at step size ``dt``."""
    ls = tuple(links)

    def arr(f, dtype=float) -> NDArray:
        return np.array([f(lk) for lk in ls], dtype=dtype).reshape(len(ls))

    key = link_keys(
        arr(lambda lk: lk.seed, np.int64),
        arr(lambda lk: CHANNELS.index(lk.channel), np.int64),
        arr(lambda lk: lk.src, np.int64),
        arr(lambda lk: lk.dst, np.int64),
    )
    stale = arr(
        lambda lk: math.floor(lk.model.stale_after / dt + STEP_TOL) if math.isfinite(lk.model.stale_after) else math.inf
    )
    first = arr(lambda lk: message_steps(lk.src_period, lk.src_offset, lk.model.every)[0], np.int64)
    spacing = arr(lambda lk: message_steps(lk.src_period, lk.src_offset, lk.model.every)[1], np.int64)
    tau = arr(lambda lk: lk.model.noise_tau)
    ou_a, ou_c = ou_coefficients(tau, spacing, float(dt))
    return LinkTable(
        links=ls,
        key=key,
        src=arr(lambda lk: lk.src, np.int64),
        dst=arr(lambda lk: lk.dst, np.int64),
        period=arr(lambda lk: lk.src_period, np.int64),
        offset=arr(lambda lk: lk.src_offset, np.int64),
        every=arr(lambda lk: lk.model.every, np.int64),
        reorder=arr(lambda lk: lk.model.reorder, bool),
        stale_steps=stale,
        duplicate=arr(lambda lk: lk.model.duplicate),
        noise_std=arr(lambda lk: lk.model.noise_std),
        delay_groups=_delay_groups(ls),
        loss=_loss_params(ls),
        any_loss=any(not lk.model.loss.zero for lk in ls),
        timing=_timing(ls),
        first=first,
        spacing=spacing,
        noise_tau=tau,
        ou_a=ou_a,
        ou_c=ou_c,
    )


def message_steps(period: int, offset: int, every: int) -> tuple[int, int]:
    """``(first, spacing)``: a link carries a message at steps ``first + j spacing``, j = 0, 1, ...

    Those are the steps m >= offset with ``(m - offset) % period == 0`` (the sender
    updates) and ``m % every == 0`` (the link carries it): one in every lcm(period,
    every) steps from the first, or none (first -1) when the two never meet.
    """
    spacing = period * every // math.gcd(period, every)
    for i in range(spacing // period):
        m = offset + i * period
        if m % every == 0:
            return m, spacing
    return -1, spacing


def _delay_groups(links: Sequence[Link]) -> tuple[tuple[str, NDArray, dict[str, NDArray]], ...]:
    """Rows with a non-zero delay, by kind, with their parameters as (rows, 1) columns (built once per table)."""
    by_kind: dict[str, list[int]] = {}
    for r, lk in enumerate(links):
        if not lk.model.delay.zero:
            by_kind.setdefault(lk.model.delay.kind, []).append(r)
    out = []
    for kind, rows_l in by_kind.items():
        ds = [links[r].model.delay for r in rows_l]
        col = {
            name: np.array([getattr(d, name) for d in ds])[:, None]
            for name in ("value", "low", "high", "mean", "std", "scale", "shape", "cap")
        }
        if kind == "empirical":
            width = max(len(d.samples) for d in ds)
            col["table"] = np.array([list(d.samples) + [0.0] * (width - len(d.samples)) for d in ds])
            col["n_samples"] = np.array([len(d.samples) for d in ds])[:, None]
        out.append((kind, np.array(rows_l, dtype=np.int64), col))
    return tuple(out)


def _loss_params(links: Sequence[Link]) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """(is_ge, p, r, loss_bad, loss_good) per row; Bernoulli rows have loss_good = p and never go bad."""
    ge = np.array([lk.model.loss.kind == "gilbert-elliott" for lk in links], dtype=bool)
    p = np.array([lk.model.loss.p for lk in links])
    r = np.array([lk.model.loss.r for lk in links])
    lb = np.array([lk.model.loss.loss_bad for lk in links])
    lg = np.array([lk.model.loss.loss_good if ge[n] else lk.model.loss.p for n, lk in enumerate(links)])
    return ge, p, r, lb, lg


def _timing(links: Sequence[Link]) -> tuple[tuple[tuple[int, int, int], NDArray], ...]:
    """Rows by (sender period, sender offset, every): rows share a handful, one pattern each."""
    timing: dict[tuple[int, int, int], list[int]] = {}
    for r, lk in enumerate(links):
        timing.setdefault((lk.src_period, lk.src_offset, lk.model.every), []).append(r)
    return tuple((k, np.array(v, dtype=np.int64)) for k, v in timing.items())
