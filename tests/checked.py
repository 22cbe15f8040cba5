"""What a checked sweep owes its caller, read from its own ``check.json``: the tests compare the exit code with it."""

from __future__ import annotations

import json
from pathlib import Path


def exit_owed(out: Path) -> int:
    """1 when a crossover the sweep's check judged (the envelopes' too) did not hold, else 0."""
    check = json.loads((out / "check.json").read_text())
    judged = [*check.get("crossovers", []), *check.get("envelope_crossovers", [])]
    return 1 if any(c["converged"] is not True for c in judged) else 0
