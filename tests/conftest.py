"""Fixtures shared by the multi-process tests, and the suite's environment.

``HETDAT_STEP_CHECK=0``: the suite calls ``hetdat sim`` hundreds of times, and its default step
check (a rerun at dt / 2) would double each; the summaries then say the step was not checked
and why. The tests of the check itself (tests/test_step_check.py) unset it.

``HETDAT_REALTIME_CAPACITY_HZ``: realtime admission (``sim.net.admission``) takes this as the rate
any team fits, so a loaded machine never refuses the suite's realtime runs and none calibrates;
``HETDAT_CAPACITY_FILE`` points the capacity cache at the session's temporary folder, so no test
writes the user's (``hetdat bench load`` stores its capacities there). tests/test_admission.py unsets
the first to test the admission itself.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import psutil
import pytest

os.environ["HETDAT_STEP_CHECK"] = "0"  # inherited by every CLI call and subprocess of the suite
os.environ["HETDAT_REALTIME_CAPACITY_HZ"] = "1e9"  # generous: admission never refuses the suite's realtime runs


@pytest.fixture(autouse=True, scope="session")
def capacity_file_of_the_session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The capacity cache of the whole session, in its temporary folder (never the user's)."""
    old = os.environ.get("HETDAT_CAPACITY_FILE")
    os.environ["HETDAT_CAPACITY_FILE"] = str(tmp_path_factory.mktemp("cache") / "capacity.json")
    yield
    if old is None:
        os.environ.pop("HETDAT_CAPACITY_FILE", None)
    else:
        os.environ["HETDAT_CAPACITY_FILE"] = old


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
