"""Whether a finding's runs converged in dt: the mark after a finding, and the short one in a table cell."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def _tally(rows: Sequence[dict[str, Any]]) -> tuple[int, int, int]:
    """Of ``rows``: how many, how many were checked at dt / 2 and dt / 4, and how many of those did not converge."""
    checked = [r["converged"] for r in rows if r.get("converged") is not None]
    return len(rows), len(checked), sum(1 for v in checked if not v)


def short_mark(rows: Sequence[dict[str, Any]]) -> str:
    """The convergence of ``rows`` in a table cell: yes, **no** (b of k), not checked (of n)."""
    n, checked, bad = _tally(rows)
    if not checked:
        return "not checked"
    if bad:
        return f"**no** ({bad} of {checked} checked)"
    return "yes" if checked == n else f"not checked ({n - checked} of {n} runs)"


def mark_convergence(rows: Sequence[dict[str, Any]], findings: list[str]) -> list[str]:
    """Each finding marked converged in dt or not, from the runs' ``converged`` column (``hetdat sweep --converge``).

    ``rows`` are exactly the runs a finding's number is drawn from (:func:`rows_at`); it is
    marked converged only when every one of them was checked and is, NOT converged when one is
    not, and not checked when one of them was not rerun: a check of other runs (a sample) says
    nothing of it, so no crossover or winner is stated from unconverged or unchecked runs
    without saying so.
    """
    n, checked, bad = _tally(rows)
    if not checked:
        note = (f"[not checked in dt: none of the {n} runs this is drawn from was rerun at dt/2; it belongs to "
                "forward Euler at the sweep's step until `hetdat sweep --converge` says otherwise]")  # fmt: skip
        return [f"{f} {note}" for f in findings]
    missing = n - checked
    if bad == 0 and missing == 0:
        return [f"{f} [converged in dt: every run within its tolerance at dt, dt/2, dt/4]" for f in findings]
    if bad == 0:
        note = (f"[not checked in dt: {missing} of the {n} runs this is drawn from were not rerun at dt/2 (the "
                f"{checked} that were are within their tolerance)]")  # fmt: skip
        return [f"{f} {note}" for f in findings]
    note = (f"[NOT converged in dt: {bad} of {checked} checked runs move by more than their tolerance between "
            f"dt, dt/2 and dt/4{f'; {missing} runs not checked' if missing else ''}]")  # fmt: skip
    return [f"{f} {note}" for f in findings]
