"""``hetdat view DIR``: open a run's ``DIR/recording.rrd`` in the rerun viewer, or say how to without a display."""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from sim.record import EXIT_BAD_INPUT
from sim.record.draw import RRD_NAME


def has_display() -> bool:
    """Whether a viewer window can be opened: always off Linux; on Linux, DISPLAY or WAYLAND_DISPLAY is set."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_version() -> str | None:
    """The installed rerun-sdk's version (what wrote this machine's recordings), or None if it is not installed."""
    try:
        return importlib.metadata.version("rerun-sdk")
    except importlib.metadata.PackageNotFoundError:
        return None


def rerun_hint() -> str:
    """How to install a viewer that reads this machine's recordings: the same major.minor as the SDK here."""
    version = rerun_version()
    if version is None:
        return "pip install rerun-sdk"
    series = ".".join(version.split(".")[:2])
    # A viewer reads recordings of its own minor release; the SDK that wrote the file is the one installed here.
    return f"written by rerun-sdk {version}: pip install 'rerun-sdk=={series}.*'"


def view_command(args: argparse.Namespace, spawn: Callable[[list[str]], int] | None = None) -> int:
    """``hetdat view DIR``: open ``DIR/recording.rrd`` in the rerun viewer (blocks until it closes).

    Without a display, prints where the file is and how to open it elsewhere, and returns 0.

    Parameters
    ----------
    args : argparse.Namespace
        With ``dir``.
    spawn : callable, optional
        Runs the viewer command line and returns its exit code (``subprocess.call`` by default).
    """
    path = Path(args.dir) / RRD_NAME
    if not path.is_file():
        print(f"hetdat view: {path} not found; make it with `hetdat record {args.dir}`", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not has_display():
        print(
            f"hetdat view: no display (DISPLAY and WAYLAND_DISPLAY unset); the recording is {path} - on a machine "
            f"with a display, open it with `rerun {path}` ({rerun_hint()})"
        )
        return 0
    run = spawn if spawn is not None else subprocess.call
    return int(run([sys.executable, "-m", "rerun", str(path)]))
