"""What the benchmarks share: the examples folder, the impaired workload, generated scenarios, judging targets.

Every benchmark imports this module; it imports none of them.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
"""The repository's ``examples`` folder, whose scenarios the benchmarks run."""

# Each algorithm with the impairments of the channel it reads: Algorithm 2 (comm) a normal delay
# and Gilbert-Elliott loss, Algorithm 1 (sensing) Gilbert-Elliott loss and sensing noise.
IMPAIRMENTS = {
    1: [
        "network.sensing.loss.kind=gilbert-elliott",
        "network.sensing.loss.p=0.01",
        "network.sensing.loss.r=0.3",
        "network.sensing.noise.std=0.01",
    ],
    2: [
        "network.comm.delay.kind=normal",
        "network.comm.delay.mean=0.02",
        "network.comm.delay.std=0.005",
        "network.comm.loss.kind=gilbert-elliott",
        "network.comm.loss.p=0.01",
        "network.comm.loss.r=0.3",
    ],
}


def scenario_toml(name: str, agents: list[tuple[str, tuple[float, float], float]], graph: str) -> str:
    """A scenario file of generated agents: Algorithm 2 (robust), 1 s at dt = 1e-3, the paper's references scaled.

    Parameters
    ----------
    name : str
        The scenario's ``name``.
    agents : list of (kind, x0, a)
        Each agent's kind, initial position and the factor ``a`` of its reference
        ``[3 a sin(w1 t), 4 a cos(w2 t)]``; ids are 1, 2, ... in order.
    graph : str
        The body of the ``[graph]`` table, TOML lines.

    Returns
    -------
    str
        The file's text.
    """
    lines = [
        f'name = "{name}"',
        "[run]",
        "T = 1.0",
        "dt = 1e-3",
        "tail_from = 0.0",
        "[algorithm]",
        'id = 2\nmode = "robust"\neta = 3.0\nkappa = 2.0\ngamma = 1.0\nmu = 2.0\nalpha = 15.0',
        "[graph]",
        graph,
    ]
    w1, w2 = 0.12566370614359174, 0.06283185307179587
    for i, (kind, x0, a) in enumerate(agents, 1):
        lines += ["[[agents]]", f"id = {i}", f'kind = "{kind}"', f"x0 = [{x0[0]}, {x0[1]}]"]
        if kind == "euler-lagrange":
            lines.append(f'plant = {{ model = "point-mass", m = {1.0 + 0.1 * (i % 5)}, c = 0.5 }}')
        lines.append(
            f'reference = {{ kind = "sinusoid", amplitude = [{3 * a}, {4 * a}], omega = [{w1}, {w2}], '
            "phase = [0.0, 1.5707963267948966] }"
        )
    return "\n".join(lines) + "\n"


def met(value: float, op: str, target: float) -> bool:
    """Whether ``value op target`` holds, ``op`` one of ``<``, ``<=``, ``>=``, ``>``."""
    return {"<": value < target, "<=": value <= target, ">=": value >= target, ">": value > target}[op]


def judge(targets: Mapping[str, tuple[str, float]], figures: Mapping[str, Any], judged: bool) -> dict[str, Any]:
    """The ``targets`` entry of a benchmark's result: each target, its figure's verdict.

    Parameters
    ----------
    targets : mapping
        Figure key to ``(op, value)``: the figure must be ``op value``.
    figures : mapping
        The benchmark's figures, by key.
    judged : bool
        False for a quick run, whose workloads are smaller than the targets': every
        verdict is then None.

    Returns
    -------
    dict
        Key to ``{"op", "value", "met"}``; ``met`` is None when not judged or the figure is None.
    """
    return {
        k: {"op": op, "value": v, "met": None if not judged or figures.get(k) is None else met(figures[k], op, v)}
        for k, (op, v) in targets.items()
    }


def stderr_log(quiet: bool) -> Callable[[str], None]:
    """A progress logger: a line on stderr per call, or nothing when ``quiet`` (the output is JSON)."""
    if quiet:
        return lambda msg: None
    return lambda msg: print(msg, file=sys.stderr, flush=True)
