"""The one colour table of the agent kinds: matplotlib's names for the figures, RGB for the rerun recordings.

The two outputs have always drawn the kinds in slightly different shades (the
figure in matplotlib's ``tab:`` colours, the recording in its own RGB), so each
kind carries both forms; both are red, blue and green, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class KindColour:
    """How one agent kind is drawn.

    Parameters
    ----------
    matplotlib : str
        A matplotlib colour name (``trajectories.png``).
    rgb : tuple of int
        Red, green, blue in 0..255 (``recording.rrd``).
    """

    matplotlib: str
    rgb: tuple[int, int, int]


KINDS: dict[str, KindColour] = {
    "single": KindColour("tab:red", (220, 50, 47)),
    "double": KindColour("tab:blue", (38, 110, 230)),
    "euler-lagrange": KindColour("tab:green", (40, 170, 70)),
}
"""Every agent kind, in the order the summary counts them, and its colours."""

KIND_COLOURS: dict[str, str] = {kind: c.matplotlib for kind, c in KINDS.items()}
"""Each kind's matplotlib colour (the figures)."""

KIND_COLORS: dict[str, tuple[int, int, int]] = {kind: c.rgb for kind, c in KINDS.items()}
"""Each kind's RGB colour (the rerun recordings)."""

AVERAGE = KindColour("black", (240, 190, 20))
"""The average of the references: dashed black in the figure, amber in the recording."""

UNKNOWN_RGB: tuple[int, int, int] = (150, 150, 150)
"""A kind the table does not know, in a recording: grey."""
