"""Short runs whose bits are golden: in process and in lockstep, both algorithms, every kind of impairment.

The team's laws use exact arithmetic only (constant and ramp references, no
arm: those call the C library's ``sin``/``cos``), and the channel's draws too
(:mod:`agents.channel.exact`), so the trajectories are the same bits on any
machine with the pinned numpy and numba. A lockstep run of agent nodes equals
the engine exactly, so it has the same hashes.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from equivalence import STATES, check_equivalent

from sim.engine.batch import simulate
from sim.scenario.model import load

TEAM = Path(__file__).resolve().parent / "data" / "golden-team.toml"
CASES = {
    "alg1": ["algorithm.id=1"],
    "alg2": ["algorithm.id=2"],
    "alg2-paper": ["algorithm.id=2", "algorithm.mode=paper"],
}
GOLDEN = {
    "alg1": "626e51b3c25014114c97daf9ee77f869",
    "alg2": "e56c72a1e707ae30ceee1bcf586645d0",
    "alg2-paper": "dce03d17a4578a07df6031fa0677afed",
}


def trajectory_digest(res) -> str:
    h = hashlib.sha256()
    for name in STATES:
        if getattr(res, name) is None:  # Algorithm 1 has no filter states
            h.update(f"{name} none".encode())
            continue
        a = np.ascontiguousarray(getattr(res, name))
        h.update(f"{name}{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    for f in res.link_counts.FIELDS:
        h.update(np.ascontiguousarray(getattr(res.link_counts, f)).tobytes())
    return h.hexdigest()[:32]


@pytest.mark.parametrize("case", list(CASES))
def test_the_in_process_run_is_the_golden_bits(case):
    res = simulate(load(TEAM, CASES[case]))
    assert res.complete and not res.diverged
    assert trajectory_digest(res) == GOLDEN[case]


@pytest.mark.parametrize("case", ["alg1", "alg2"])
def test_the_lockstep_run_is_the_golden_bits(case):
    eq = check_equivalent(load(TEAM, CASES[case]))
    assert eq.max_diff == 0.0
    assert trajectory_digest(eq.result) == GOLDEN[case]
