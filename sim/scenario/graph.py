"""The ``[graph]`` table: listed or generated edges, each agent's neighbours, connectedness."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from sim.scenario.fields import ScenarioError, as_choice, as_int, as_number, check_keys

GRAPH_KINDS = ("ring", "path", "star", "complete", "random")
_GRAPH_KEYS = ("edges", "kind", "n", "mean_degree", "seed")


def neighbours_of(ids: list[int], edges: tuple[tuple[int, int], ...]) -> dict[int, list[int]]:
    """Each agent's neighbours, ascending; ScenarioError if the graph is disconnected."""
    nbrs: dict[int, list[int]] = {i: [] for i in ids}
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    for v in nbrs.values():
        v.sort()
    if len(ids) > 1:
        check_connected(ids, nbrs)
    return nbrs


def parse_graph(g: Mapping[str, Any], ids: list[int], seed: int) -> tuple[tuple[int, int], ...]:
    """``[graph]``: its edges, listed or generated, each once as (low id, high id), sorted."""
    check_keys(g, _GRAPH_KEYS, "graph")
    if "edges" in g and "kind" in g:
        raise ScenarioError('graph: give either edges = [...] or kind = "ring" (etc.), not both')
    known = set(ids)
    pairs: list[tuple[int, int]] = []
    if "edges" in g:
        edges = g["edges"]
        if not isinstance(edges, list):
            raise ScenarioError("graph.edges: expected a list of [i, j] pairs")
        for k, e in enumerate(edges):
            if not (isinstance(e, list) and len(e) == 2):
                raise ScenarioError(f"graph.edges[{k}]: expected a pair [i, j], got {e!r}")
            a, b = (as_int(v, f"graph.edges[{k}]") for v in e)
            for v in (a, b):
                if v not in known:
                    raise ScenarioError(f"graph.edges[{k}]: agent {v} does not exist; agent ids are {sorted(known)}")
            if a == b:
                raise ScenarioError(f"graph.edges[{k}]: self-loop [{a}, {a}]; an edge joins two different agents")
            pairs.append((a, b))
    elif "kind" in g:
        kind = as_choice(g["kind"], "graph.kind", GRAPH_KINDS)
        n = as_int(g.get("n", len(ids)), "graph.n")
        if n != len(ids):
            raise ScenarioError(f"graph.n: is {n} but the scenario has {len(ids)} agents")
        mean_degree = as_number(g.get("mean_degree", min(4.0, n - 1.0)), "graph.mean_degree")
        gseed = as_int(g.get("seed", seed), "graph.seed")
        order = sorted(ids)
        pairs = [(order[a], order[b]) for a, b in generate_graph(kind, n, mean_degree, gseed)]
    elif len(ids) > 1:
        raise ScenarioError(
            'graph: missing; give edges = [[1, 2], ...] or kind = "ring" (ring, path, star, complete, random)'
        )
    out: set[tuple[int, int]] = set()
    for a, b in pairs:
        key = (min(a, b), max(a, b))
        if key in out:
            raise ScenarioError(f"graph.edges: edge {list(key)} is listed twice")
        out.add(key)
    return tuple(sorted(out))


def generate_graph(kind: str, n: int, mean_degree: float = 4.0, seed: int = 0) -> list[tuple[int, int]]:
    """Edges of a generated graph on nodes ``0..n-1``.

    Parameters
    ----------
    kind : {"ring", "path", "star", "complete", "random"}
        ``random`` is connected by construction: a random spanning tree (each
        node joined to a uniformly chosen earlier node of a random order) plus
        uniformly drawn extra edges up to ``mean_degree``.
    n : int
    mean_degree : float
        Target mean degree of ``random``.
    seed : int
    """
    if n < 1:
        raise ScenarioError(f"graph.n: must be >= 1, got {n}")
    if kind == "ring":
        if n < 3:
            return [(0, 1)] if n == 2 else []
        return [(i, (i + 1) % n) for i in range(n)]
    if kind == "path":
        return [(i, i + 1) for i in range(n - 1)]
    if kind == "star":
        return [(0, i) for i in range(1, n)]
    if kind == "complete":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if kind != "random":
        raise ScenarioError(f"graph.kind: got {kind!r}; allowed: {', '.join(GRAPH_KINDS)}")
    if not 0 <= mean_degree <= n - 1:
        raise ScenarioError(f"graph.mean_degree: must lie in [0, n - 1] = [0, {n - 1}], got {mean_degree!r}")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    edges: set[tuple[int, int]] = set()
    for k in range(1, n):
        a, b = int(perm[k]), int(perm[rng.integers(0, k)])
        edges.add((min(a, b), max(a, b)))
    target = max(len(edges), round(mean_degree * n / 2))
    while len(edges) < target:
        need = target - len(edges)
        a = rng.integers(0, n, size=2 * need)
        b = rng.integers(0, n, size=2 * need)
        for u, v in zip(a.tolist(), b.tolist(), strict=True):
            if u != v and len(edges) < target:
                edges.add((min(u, v), max(u, v)))
    return sorted(edges)


def check_connected(ids: list[int], nbrs: dict[int, list[int]]) -> None:
    """Refuse a disconnected graph, naming agents that cannot be reached (Assumption 1)."""
    seen = {ids[0]}
    stack = [ids[0]]
    while stack:
        for j in nbrs[stack.pop()]:
            if j not in seen:
                seen.add(j)
                stack.append(j)
    if len(seen) != len(ids):
        missing = sorted(set(ids) - seen)
        shown = missing[:10] + (["..."] if len(missing) > 10 else [])
        raise ScenarioError(
            f"graph: disconnected; agents {shown} cannot be reached from agent {ids[0]}. "
            "The paper's Assumption 1 needs a connected graph: add edges joining them"
        )
