"""What produced a result: the code's version, the numeric libraries' versions and the CPU, for ``summary.json``.

Every summary and sweep row records it, so a number can be traced to the code
and the machine it came from. The channel's draws are the same bits on any CPU
(:mod:`agents.channel.exact`); the laws' ``sin``/``cos`` (sinusoidal references,
the two-link arm) are the C library's, whose last bit can vary between libraries,
which is why the CPU and the versions are kept beside the numbers.
"""

from __future__ import annotations

import platform
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

from agents.channel.streams import STREAM_VERSION

ROOT = Path(__file__).resolve().parents[2]
# The CPU flags that pick a vectorised code path in numpy or LLVM.
SIMD_PREFIXES = ("sse", "ssse", "avx", "fma", "amx", "neon", "asimd", "sve")


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git_commit(root: Path = ROOT) -> str | None:
    """The checked-out commit of the repository at ``root``, read from ``.git`` without running git; None if none."""
    git = root / ".git"
    try:
        if git.is_file():  # a worktree: "gitdir: <path>"
            git = Path(git.read_text().split(":", 1)[1].strip())
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        common = git / "commondir"
        base = (git / common.read_text().strip()).resolve() if common.exists() else git
        for d in (git, base):
            if (d / ref).exists():
                return (d / ref).read_text().strip()
        for line in (base / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split(" ", 1)[0]
    except (OSError, IndexError):
        return None
    return None


def cpu() -> tuple[str, list[str]]:
    """The CPU's model name and its SIMD flags (from ``/proc/cpuinfo`` on Linux, else what platform says)."""
    model, flags = platform.processor() or platform.machine(), []
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and value.strip():
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = sorted(f for f in value.split() if f.startswith(SIMD_PREFIXES))
        if key == "" and flags:
            break  # the first CPU's block is enough
    return model, flags


@lru_cache(maxsize=1)
def provenance() -> dict[str, Any]:
    """The ``provenance`` block of ``summary.json``: stream version, code version, library versions, CPU."""
    model, flags = cpu()
    return {
        "stream_version": STREAM_VERSION,
        "hetdat": _version("hetdat"),
        "commit": git_commit(),
        "python": platform.python_version(),
        "numpy": _version("numpy"),
        "numba": _version("numba"),
        "zenoh": _version("eclipse-zenoh"),
        "msgpack": _version("msgpack"),
        "machine": platform.machine(),
        "cpu": model,
        "simd": flags,
    }
