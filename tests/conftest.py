"""Fixtures shared by the multi-process tests, and the suite's environment.

``HETDAT_STEP_CHECK=0``: the suite calls ``hetdat sim`` hundreds of times, and its default step
check (a rerun at dt / 2) would double each; the summaries then say the step was not checked
and why. The tests of the check itself (tests/test_step_check.py) unset it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import psutil
import pytest

os.environ["HETDAT_STEP_CHECK"] = "0"  # inherited by every CLI call and subprocess of the suite


def children() -> list[psutil.Process]:
    """Live (non-zombie) descendants of this test process."""
    out = []
    for p in psutil.Process().children(recursive=True):
        try:
            if p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


@pytest.fixture
def no_process_left_behind() -> Iterator[None]:
    """Fail a test that leaves a process of its own running (after killing it, so the next test is clean)."""
    before = {p.pid for p in children()}
    yield
    left = [p for p in children() if p.pid not in before]
    for p in left:
        p.kill()
    assert not left, f"processes left behind: {[p.cmdline() for p in left]}"
