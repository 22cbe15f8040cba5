"""The summary's ``impairments`` block and ``links.csv``: what the channels did to a run, the same in every mode.

The in-process engine and the agent processes count per directed link with the
same :class:`agents.channel.schedule.Schedule` (or, in realtime, the same draws), so a
run's block is built here from its links and their :class:`LinkCounts`,
whichever mode produced them.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.counts import LinkCounts, histogram_quantile
from agents.channel.models import CHANNELS, Link

STALE_SHOWN = 20  # stale intervals listed in the summary (links.csv and the counts have them all)


def _delay_stats(counts: LinkCounts, rows: NDArray) -> dict[str, float | None]:
    n = int(counts.delivered[rows].sum() + counts.duplicated[rows].sum())
    if n == 0:
        return {"mean": None, "p50": None, "p99": None, "max": None}
    hist = counts.delay_hist[rows].sum(axis=0)
    return {
        "mean": int(counts.delay_sum_ns[rows].sum()) * 1e-9 / n,
        "p50": histogram_quantile(hist, 0.5),
        "p99": histogram_quantile(hist, 0.99),
        "max": float(counts.delay_max[rows].max()),
    }


def channel_stats(counts: LinkCounts, rows: NDArray, dt: float) -> dict[str, Any]:
    """Totals of one channel over the given rows (see :func:`impairments_block`)."""

    def total(name: str) -> int:
        return int(getattr(counts, name)[rows].sum())

    return {
        "links": len(rows),
        "offered": total("offered"),
        "delivered": total("delivered"),
        "lost": total("lost"),
        "duplicated": total("duplicated"),
        "discarded_old": total("discarded_old"),
        "stale_intervals": total("stale_intervals"),
        "stale_s": total("stale_steps") * dt,
        "delay_s": _delay_stats(counts, rows),
    }


def impairments_block(
    links: Sequence[Link], counts: LinkCounts | None, dt: float, stale_log: NDArray | None = None
) -> dict[str, Any]:
    """The ``impairments`` block of ``summary.json``.

    Parameters
    ----------
    links : sequence of Link
        Every directed link of the run, in the order of ``counts``' rows.
    counts : LinkCounts or None
    dt : float
        Step size (stale steps to seconds).
    stale_log : ndarray, shape (n, 3), optional
        Stale intervals: row, first stale step, first fresh step (-1: stale to the end).

    Returns
    -------
    dict
        ``{"impaired": bool, "sensing": {...}, "comm": {...}, "stale": [...]}``: per
        channel ``links, offered, delivered, lost, duplicated, discarded_old,
        stale_intervals, stale_s, delay_s {mean, p50, p99, max}`` (the delays of
        delivered copies, seconds); a channel the run does not read has no links
        and zero counts. ``stale`` lists the first stale intervals (who was out,
        when, for how long).
    """
    out: dict[str, Any] = {"impaired": any(not lk.ideal for lk in links)}
    empty = LinkCounts.zeros(0)
    for ch in CHANNELS:
        rows = np.array([n for n, lk in enumerate(links) if lk.channel == ch], dtype=np.int64)
        out[ch] = channel_stats(counts if counts is not None and len(rows) else empty, rows, dt)
    log = stale_log if stale_log is not None else np.zeros((0, 3), dtype=np.int64)
    out["stale"] = [
        {
            "from": links[r].src,
            "to": links[r].dst,
            "channel": links[r].channel,
            "t_start": a * dt,
            "duration_s": None if b < 0 else (b - a) * dt,
        }
        for r, a, b in log[:STALE_SHOWN].tolist()
    ]
    return out


LINK_COLUMNS = (
    "channel",
    "from",
    "to",
    "offered",
    "delivered",
    "lost",
    "duplicated",
    "discarded_old",
    "stale_intervals",
    "stale_s",
    "delay_mean_s",
    "delay_p50_s",
    "delay_p99_s",
    "delay_max_s",
)


def link_rows(links: Sequence[Link], counts: LinkCounts, dt: float) -> list[dict[str, Any]]:
    """One row per directed link with its counts, in :data:`LINK_COLUMNS`."""
    out = []
    for n, lk in enumerate(links):
        d = _delay_stats(counts, np.array([n]))
        out.append(
            {
                "channel": lk.channel,
                "from": lk.src,
                "to": lk.dst,
                "offered": int(counts.offered[n]),
                "delivered": int(counts.delivered[n]),
                "lost": int(counts.lost[n]),
                "duplicated": int(counts.duplicated[n]),
                "discarded_old": int(counts.discarded_old[n]),
                "stale_intervals": int(counts.stale_intervals[n]),
                "stale_s": int(counts.stale_steps[n]) * dt,
                "delay_mean_s": d["mean"],
                "delay_p50_s": d["p50"],
                "delay_p99_s": d["p99"],
                "delay_max_s": d["max"],
            }
        )
    return out


def write_links_csv(path: str | Path, links: Sequence[Link], counts: LinkCounts, dt: float) -> None:
    """Write ``links.csv`` (one row per directed link; empty cells for undefined delays) to ``path``."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=LINK_COLUMNS)
        w.writeheader()
        for row in link_rows(links, counts, dt):
            w.writerow({k: "" if v is None or (isinstance(v, float) and math.isnan(v)) else v for k, v in row.items()})


def links_from_agent_files(scn: Any, files: dict[int, dict[str, Any]]) -> tuple[tuple[Link, ...], LinkCounts, NDArray]:
    """Every link of a networked run, with the counts and stale intervals its receivers wrote.

    Parameters
    ----------
    scn : Scenario
    files : dict
        Agent id -> the arrays of its ``agent-<id>.npz`` (``link_*`` counts of its
        incoming links, in its neighbours' order, and ``link_stale_log``); an agent
        without a file, or a file without counts, contributes zero counts.

    Returns
    -------
    links : tuple of Link
        In :meth:`Scenario.links` order (receivers in file order, senders ascending).
    counts : LinkCounts
    stale_log : ndarray, shape (n, 3)
        Rows renumbered to ``links``.
    """
    links = tuple(scn.links())
    parts: list[LinkCounts] = []
    logs: list[NDArray] = []
    row = 0
    for a in scn.agents:
        n = len(a.neighbours)
        f = files.get(a.id)
        if f is not None and "link_offered" in f and len(f["link_offered"]) == n:
            parts.append(LinkCounts.from_arrays(f))
            log = np.asarray(f.get("link_stale_log", np.zeros((0, 3), dtype=np.int64)), dtype=np.int64).reshape(-1, 3)
            logs.append(log + np.array([row, 0, 0]))
        else:
            parts.append(LinkCounts.zeros(n))
        row += n
    counts = LinkCounts(**{fld: np.concatenate([getattr(p, fld) for p in parts]) for fld in LinkCounts.FIELDS})
    stale_log = np.concatenate(logs) if logs else np.zeros((0, 3), dtype=np.int64)
    return links, counts, stale_log[np.lexsort((stale_log[:, 0], stale_log[:, 1]))] if len(stale_log) else stale_log


__all__ = [
    "LINK_COLUMNS",
    "channel_stats",
    "impairments_block",
    "link_rows",
    "links_from_agent_files",
    "write_links_csv",
]
