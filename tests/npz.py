"""Reading an ``.npz`` file whole and closing it (an unclosed ``NpzFile`` is a ResourceWarning, an error here)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def read_npz(path: str | Path) -> dict[str, Any]:
    """Every array of the ``.npz`` file at ``path``, by name; the file is closed on return."""
    with np.load(path) as f:
        return {k: f[k] for k in f.files}
