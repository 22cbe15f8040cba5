"""What happened on each link: counts of offered, lost, delivered, duplicated, discarded and stale; delays.

Delays are counted exactly (an integer sum in nanoseconds, the maximum) and in a
log histogram (:func:`delay_histogram`) read back by :func:`histogram_quantile`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.channel.exact import exp_scalar

# Delay histogram for p50 / p99: an exact zero bin, then 50 bins per decade from 1 us to 1000 s (a
# quantile within 4.7 %); int32 counts. One histogram per link: 39,800 links hold 72 MB of them.
_HIST_LO, _HIST_DECADES, _HIST_PER_DECADE = 1e-6, 9, 50
HIST_BINS = 2 + _HIST_DECADES * _HIST_PER_DECADE
_LN10 = 2.302585092994046


def _edge(k: int) -> float:
    """``1 us x 10^(k / 50)``: the decade exact (a power of ten over 1e6), its fraction by :func:`exp_scalar`."""
    decades, r = divmod(k, _HIST_PER_DECADE)
    power = 1.0
    for _ in range(decades):
        power = power * 10.0  # exact up to 1e22
    decade = power / 1e6  # the double nearest 10^(decades - 6), as the literal would be
    return decade * exp_scalar(r * _LN10 / _HIST_PER_DECADE) if r else decade


EDGES = np.array([_edge(k) for k in range(1, HIST_BINS)])
"""Bin edges ``1 us x 10^(k / 50)``, k = 1 .. HIST_BINS - 1, by exact operations: the same on any CPU."""


def delay_bins(d: NDArray) -> NDArray:
    """Bin of each delay (seconds) of :func:`delay_histogram`: 0 for exactly 0, then log bins from 1 us.

    Bin 1 holds every delay below the first edge, bin ``1 + k`` those from edge k, the last
    everything above; found by comparisons with :data:`EDGES`, not a ``log10`` whose last bit
    depends on the CPU.
    """
    d = np.asarray(d, dtype=float).ravel()
    return np.where(d > 0, 1 + np.searchsorted(EDGES[:-1], d, side="right"), 0).astype(np.int64)


def delay_histogram(d: NDArray) -> NDArray:
    """Counts of delays (seconds) in :data:`HIST_BINS` bins: an exact 0 bin, then log bins from 1 us."""
    return np.bincount(delay_bins(d), minlength=HIST_BINS)


def histogram_quantile(hist: NDArray, q: float) -> float | None:
    """Quantile ``q`` of a :func:`delay_histogram` (the upper edge of the bin that holds it); None if empty."""
    total = int(hist.sum())
    if total == 0:
        return None
    b = int(np.searchsorted(np.cumsum(hist), q * total, side="left"))
    if b == 0:
        return 0.0
    return float(EDGES[b - 1])


def add_bins(hist: NDArray, rows: NDArray, bins: NDArray) -> None:
    """``hist[rows[i], bins[i]] += 1`` for every i (``np.add.at`` on two indices is an order of magnitude slower)."""
    flat = rows * hist.shape[1] + bins
    h = hist.reshape(-1)  # a view: the counts are C-contiguous
    if h.size <= 4 * flat.size:  # few rows (the paper's links): one dense count
        h += np.bincount(flat, minlength=h.size).astype(h.dtype)
    else:  # many rows: only the bins hit, a dense (R, bins) count would cost R x bins per chunk
        hit, n = np.unique(flat, return_counts=True)
        h[hit] += n.astype(h.dtype)


@dataclass
class LinkCounts:
    """What happened on each row so far (arrays of shape (R,), delay histogram (R, bins)).

    ``delay_sum_ns`` is an integer sum of the delays rounded to nanoseconds, so it does
    not depend on the order of the additions (the engine and an agent add in different
    chunks); ``delay_max`` is in seconds.
    """

    offered: NDArray
    lost: NDArray
    delivered: NDArray
    duplicated: NDArray
    discarded_old: NDArray
    stale_intervals: NDArray
    stale_steps: NDArray
    delay_sum_ns: NDArray
    delay_max: NDArray
    delay_hist: NDArray

    @classmethod
    def zeros(cls, n: int) -> LinkCounts:
        """All zero, for ``n`` rows."""
        z = np.zeros(n, dtype=np.int64)
        return cls(
            z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(),
            np.zeros(n), np.zeros((n, HIST_BINS), dtype=np.int32),
        )  # fmt: skip

    FIELDS = (
        "offered",
        "lost",
        "delivered",
        "duplicated",
        "discarded_old",
        "stale_intervals",
        "stale_steps",
        "delay_sum_ns",
        "delay_max",
        "delay_hist",
    )

    def as_arrays(self, prefix: str = "link_") -> dict[str, NDArray]:
        """The counts as named arrays (for an agent's ``.npz`` file)."""
        return {prefix + f: getattr(self, f) for f in self.FIELDS}

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray], prefix: str = "link_") -> LinkCounts:
        """Counts read back from :meth:`as_arrays`."""
        return cls(**{f: np.asarray(arrays[prefix + f]) for f in cls.FIELDS})

    def rows(self, sel: NDArray) -> LinkCounts:
        """The counts of the rows ``sel`` (an index or mask array)."""
        return LinkCounts(**{f: getattr(self, f)[sel] for f in self.FIELDS})
