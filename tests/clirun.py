"""The command line run in process, its output captured: one helper for the tests that read what ``hetdat`` says."""

from __future__ import annotations

import contextlib
import io

from sim.cli import main


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` in process; its exit code, stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()
