"""A reusable conformance check: a networked run of a scenario against the in-process engine.

``check_equivalent(scn)`` runs one :class:`agents.node.process.Node` per agent, each in
its own thread, on an in-memory bus (``transport="memory"``; the scenario may be
a :class:`Scenario` built or changed by hand), or one OS process per agent over
Zenoh (``"router"``, ``"peer"``; the scenario must then come from a file, as
``(path, overrides)``), and :func:`sim.engine.batch.simulate` of the same scenario. It
returns both results, the largest difference of any state and both sides'
per-link counts, for the caller to assert on: every new scenario kind and
impairment passes the same check.
"""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.channel.counts import LinkCounts
from agents.channel.models import Link
from agents.node.process import Node, Outcome
from agents.node.settings import NodeSettings
from agents.transport.memory import MemoryBus
from sim.engine.batch import Result, simulate
from sim.net.assemble import assemble
from sim.net.cmdline import node_settings
from sim.scenario.model import Scenario, load

STATES = ("x", "v", "theta_hat", "p", "q")


@dataclass
class Equivalence:
    """What :func:`check_equivalent` found.

    Attributes
    ----------
    max_diff : float
        Largest absolute difference of any state (x, v, theta_hat, p, q) at any
        sample (NaN-aware: NaN on both sides counts as equal, on one side as inf).
    result, reference : Result
        The networked run (assembled from the agents' files) and the engine's.
    counts, ref_counts : LinkCounts
        Per-link counts of the agents (their files in scenario order, incoming links
        ascending) and of the engine (the same order).
    links : tuple of Link
        The links of those rows.
    files : dict
        Every agent's file, by id.
    extra : dict
        The launcher's summary blocks (``network``, ``processes``, ...).
    """

    max_diff: float
    result: Result
    reference: Result
    counts: LinkCounts
    ref_counts: LinkCounts | None
    links: tuple[Link, ...]
    files: dict[int, dict[str, Any]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def counts_equal(self) -> bool:
        """Whether the agents counted on every link exactly what the engine counted."""
        if self.ref_counts is None:
            return False
        return all(np.array_equal(getattr(self.counts, f), getattr(self.ref_counts, f)) for f in LinkCounts.FIELDS)

    def counts_diff(self) -> dict[str, tuple[Any, Any]]:
        """The count fields that differ, each as (agents, engine)."""
        ref = self.ref_counts
        out = {}
        for f in LinkCounts.FIELDS:
            a, b = getattr(self.counts, f), None if ref is None else getattr(ref, f)
            if b is None or not np.array_equal(a, b):
                out[f] = (a.tolist(), None if b is None else b.tolist())
        return out


def max_state_diff(a: Result, b: Result, fields: Sequence[str] = STATES) -> float:
    """Largest absolute difference of the given states between two results (NaN on both sides is equal)."""
    worst = 0.0
    for name in fields:
        x, y = getattr(a, name), getattr(b, name)
        if x is None and y is None:
            continue
        if x is None or y is None or x.shape != y.shape:
            return float("inf")
        both = np.isnan(x) & np.isnan(y)
        one = np.isnan(x) ^ np.isnan(y)
        if one.any():
            return float("inf")
        d = np.abs(np.where(both, 0.0, x - y))
        worst = max(worst, float(d.max(initial=0.0)))
    return worst


def run_memory_nodes(
    scn: Scenario,
    out: Path,
    settings: NodeSettings | None = None,
    bus: MemoryBus | None = None,
    timeout: float = 120.0,
    during: Callable[[], object] | None = None,
) -> dict[int, Outcome]:
    """Run one Node per agent of ``scn`` (its own specs, as given), each in a thread, on one in-memory bus.

    ``during`` is called once every thread has started (a test's fault, injected while the run goes).
    """
    bus = bus or MemoryBus()
    settings = settings or node_settings(scn, "eq", out_dir=str(out))
    outcomes: dict[int, Outcome] = {}
    errors: list[BaseException] = []

    def one(i: int) -> None:
        tr = bus.transport()
        try:
            outcomes[i] = Node(scn.agent(i), settings, tr).run()
        except BaseException as exc:
            errors.append(exc)
        finally:
            tr.close()

    threads = [threading.Thread(target=one, args=(i,), name=f"agent-{i}") for i in scn.ids]
    for th in threads:
        th.start()
    if during is not None:
        during()
    for th in threads:
        th.join(timeout=timeout)
    if errors:
        raise errors[0]
    return outcomes


def _agent_counts(scn: Scenario, files: dict[int, dict[str, Any]]) -> tuple[LinkCounts, tuple[Link, ...]]:
    """The agents' link counts, concatenated in scenario order (the engine's row order)."""
    parts = [LinkCounts.from_arrays(files[a.id]) for a in scn.agents if a.id in files]
    links = tuple(lk for a in scn.agents if a.id in files for lk in a.links())
    if not parts:
        return LinkCounts.zeros(0), links
    return LinkCounts(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in LinkCounts.FIELDS}), links


def check_equivalent(
    scn: Scenario | tuple[str | Path, Sequence[str]],
    transport: str = "memory",
    out: str | Path | None = None,
) -> Equivalence:
    """Run ``scn`` networked and in process; return both results and how far apart they are.

    Parameters
    ----------
    scn : Scenario or (path, overrides)
        A file and its ``--set`` overrides work with every transport; a
        :class:`Scenario` object (e.g. agents changed with ``dataclasses.replace``)
        only on ``"memory"``, since the agent processes load their scenario file.
    transport : {"memory", "router", "peer"}
        Threads on an in-memory bus, or processes over Zenoh through a router or
        peer to peer (:func:`sim.net.launch.launch`).
    out : path, optional
        Where the agents write their files (a temporary folder by default).
    """
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="hetdat-eq-")
        out = tmp.name
    out = Path(out)
    try:
        if transport == "memory":
            scenario = scn if isinstance(scn, Scenario) else load(scn[0], list(scn[1]))
            run_memory_nodes(scenario, out)
            agent_dir = out
        elif transport in ("router", "peer"):
            if isinstance(scn, Scenario):
                raise ValueError("a Zenoh run loads its scenario from a file: pass (path, overrides)")
            from sim.net.launch import launch

            path, overrides = scn
            launch(path, list(overrides), out=out, topology=transport, record=False, figure=False, log=lambda m: None)
            scenario = load(path, list(overrides))
            agent_dir = out / "agents"
        else:
            raise ValueError(f"transport: got {transport!r}; allowed: memory, router, peer")
        res, extra = assemble(scenario, agent_dir, 0.0)
        files: dict[int, dict[str, Any]] = {}
        for a in scenario.agents:
            path_a = agent_dir / f"agent-{a.id}.npz"
            if path_a.exists():
                with np.load(path_a, allow_pickle=False) as z:
                    files[a.id] = {k: z[k] for k in z.files}
        ref = simulate(scenario)
        counts, links = _agent_counts(scenario, files)
        fields = STATES if scenario.algorithm == 2 else STATES[:3]
        return Equivalence(max_state_diff(res, ref, fields), res, ref, counts, ref.link_counts, links, files, extra)
    finally:
        if tmp is not None:
            tmp.cleanup()
