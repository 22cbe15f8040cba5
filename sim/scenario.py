"""The scenario file: parse, override, validate, resolve.

A scenario is a TOML file naming the run, the algorithm and its options, the
graph and one entry per agent (see ``examples/paper.toml``). It is parsed once,
here: :func:`load` returns a :class:`Scenario` whose agents are fully resolved
:class:`agents.spec.AgentSpec` objects (boundary-layer width already chosen,
neighbours listed), which the engine and the agent processes use as they are.

Every problem with the input raises :class:`ScenarioError` with one line that
names the field, the value and what is allowed; the CLI prints it and exits 2.
Gains that break a theorem's condition are warnings, not errors.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.controllers import (
    COUPLINGS,
    MODES,
    SIGNS,
    auto_eps,
    filter_gain,
    theorem1_violations,
    theorem2_violations,
)
from agents.dynamics import EL_MODELS, KINDS, PointMass, TwoLinkArm
from agents.references import KINDS as REF_KINDS
from agents.references import Reference, bank_of, constant, evaluate_bank, ramp, sinusoid, sum_of_sinusoids
from agents.spec import TIME_MODES, AgentSpec, Gains, Options

GRAPH_KINDS = ("ring", "path", "star", "complete", "random")
GAIN_KEYS = ("beta", "alpha", "eta", "kappa", "gamma", "mu")

_TOP_KEYS = ("name", "run", "algorithm", "graph", "agents", "network")
_RUN_KEYS = ("T", "dt", "tail_from", "seed", "sample_dt", "mode", "timeout_s", "telemetry_every")
_ALG_KEYS = ("id", "mode", "sign", "eps", "coupling", *GAIN_KEYS)
_GRAPH_KEYS = ("edges", "kind", "n", "mean_degree", "seed")
_AGENT_KEYS = ("id", "kind", "x0", "v0", "plant", "theta_hat0", "reference", "beta", "eta")
_POINT_MASS_KEYS = ("model", "m", "c")
_ARM_KEYS = ("model", "m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g0")
_REF_KEYS = {
    "constant": ("kind", "value"),
    "sinusoid": ("kind", "amplitude", "omega", "phase", "offset"),
    "sum-of-sinusoids": ("kind", "terms", "offset"),
    "ramp": ("kind", "slope", "offset"),
}


class ScenarioError(ValueError):
    """A scenario that cannot run; the message is one line naming the field and the fix."""


@dataclass(frozen=True)
class RunConfig:
    """The ``[run]`` table.

    Parameters
    ----------
    T : float
        Duration in seconds, > 0.
    dt : float
        Fixed step, > 0 and <= T.
    tail_from : float
        Start of the window over which tail metrics are taken, in [0, T].
    seed : int
        Seeds every random choice of the run (random graphs, impairments).
    sample_dt : float
        Spacing of recorded samples; a whole multiple of dt (rounded to one).
    mode : {"lockstep", "realtime"}
        Time mode of a networked run; the in-process engine is always lockstep.
    timeout_s : float
        How long a networked agent waits for a neighbour before naming it and stopping.
    telemetry_every : int
        Steps between an agent's telemetry messages in a networked run.
    """

    T: float = 100.0
    dt: float = 1e-3
    tail_from: float = 60.0
    seed: int = 0
    sample_dt: float = 0.1
    mode: str = "lockstep"
    timeout_s: float = 10.0
    telemetry_every: int = 100

    @property
    def n_steps(self) -> int:
        """Number of Euler steps, ``round(T / dt)``."""
        return round(self.T / self.dt)

    @property
    def sample_every(self) -> int:
        """Steps between recorded samples (at least 1)."""
        return max(1, round(self.sample_dt / self.dt))


@dataclass(frozen=True)
class Scenario:
    """A validated, resolved scenario.

    Attributes
    ----------
    name : str
    run : RunConfig
    algorithm : int
        1 (neighbours' positions) or 2 (communicated filter).
    mode : str
        ``"paper"``, ``"robust"`` or ``"custom"`` when options override the named mode.
    options : Options
    agents : tuple of AgentSpec
        In file order.
    edges : tuple of (int, int)
        Undirected edges by agent id, each once with the smaller id first.
    warnings : tuple of str
        Theorem conditions the gains break, assumptions the references break.
    network : dict
        The ``[network]`` table as given (impairments, used by networked runs).
    """

    name: str
    run: RunConfig
    algorithm: int
    mode: str
    options: Options
    agents: tuple[AgentSpec, ...]
    edges: tuple[tuple[int, int], ...]
    warnings: tuple[str, ...] = ()
    network: Mapping[str, Any] = field(default_factory=dict)

    @property
    def ids(self) -> tuple[int, ...]:
        """Agent ids in file order."""
        return tuple(a.id for a in self.agents)

    @property
    def dim(self) -> int:
        """Common position dimension p."""
        return self.agents[0].dim

    def agent(self, agent_id: int) -> AgentSpec:
        """The spec of agent ``agent_id``; ScenarioError naming the known ids if absent."""
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise ScenarioError(f"--id: no agent {agent_id} in the scenario; ids are {list(self.ids)}")


# --------------------------------------------------------------------------- loading
def load(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Read, override and validate a scenario file.

    Parameters
    ----------
    path : str or Path
        TOML file.
    overrides : list of str
        ``key=value`` items as given to ``--set``: a dotted key (``run.dt``,
        ``algorithm.mode``, ``agents.5.beta`` for the agent with id 5) and a TOML
        value (bare words are taken as strings).

    Raises
    ------
    ScenarioError
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    for item in overrides:
        apply_override(raw, item)
    return from_dict(raw, default_name=p.stem)


def apply_override(raw: dict[str, Any], item: str) -> None:
    """Apply one ``--set key=value`` to the raw scenario dict, in place."""
    if "=" not in item:
        raise ScenarioError(f"--set {item!r}: expected key=value, e.g. --set run.dt=2e-4")
    key, _, text = item.partition("=")
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    parts = key.split(".")
    if not all(parts):
        raise ScenarioError(f"--set {item!r}: empty part in key {key!r}")
    node: Any = raw
    if parts[0] == "agents" and len(parts) >= 3:
        try:
            want = int(parts[1])
        except ValueError:
            raise ScenarioError(f"--set {item!r}: agents.<id>.<field> needs a numeric id, got {parts[1]!r}") from None
        match = [a for a in raw.get("agents", []) if isinstance(a, dict) and a.get("id") == want]
        if not match:
            ids = [a.get("id") for a in raw.get("agents", []) if isinstance(a, dict)]
            raise ScenarioError(f"--set {item!r}: no agent with id {want}; ids are {ids}")
        node, parts = match[0], parts[2:]
    for part in parts[:-1]:
        nxt = node.get(part) if isinstance(node, dict) else None
        if nxt is None:
            nxt = node[part] = {}
        if not isinstance(nxt, dict):
            raise ScenarioError(f"--set {item!r}: {part!r} is not a table")
        node = nxt
    node[parts[-1]] = value
    if parts[0] == "graph" and len(parts) == 2 and parts[1] in ("kind", "edges") and node is raw.get("graph"):
        # A graph is given one way: setting a generator from the command line replaces the
        # file's edge list (and the other way round), since --set cannot delete keys.
        other = ("edges",) if parts[1] == "kind" else ("kind", "n", "mean_degree", "seed")
        for k in other:
            node.pop(k, None)


def from_dict(raw: Mapping[str, Any], default_name: str = "scenario") -> Scenario:
    """Validate a raw scenario mapping (as parsed from TOML) and resolve it.

    Raises
    ------
    ScenarioError
    """
    _keys(raw, _TOP_KEYS, "scenario")
    name = raw.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"name: expected a non-empty string, got {name!r}")

    run = _run(_table(raw, "run"))
    alg = _table(raw, "algorithm")
    _keys(alg, _ALG_KEYS, "algorithm")
    algorithm = _int(alg.get("id", 1), "algorithm.id")
    if algorithm not in (1, 2):
        raise ScenarioError(
            f"algorithm.id: got {algorithm}; allowed: 1 (neighbours' positions), 2 (communicated filter)"
        )
    mode = _choice(alg.get("mode", "paper"), "algorithm.mode", MODES)
    sign = _choice(alg.get("sign", "sgn" if mode == "paper" else "sat"), "algorithm.sign", SIGNS)
    coupling = _choice(alg.get("coupling", "node" if mode == "paper" else "edge"), "algorithm.coupling", COUPLINGS)
    eps_raw = alg.get("eps", "auto")
    if eps_raw != "auto":
        eps_val = _num(eps_raw, "algorithm.eps", 'a width > 0 or "auto"')
        if not eps_val > 0:
            raise ScenarioError(f'algorithm.eps: must be > 0 or "auto", got {eps_raw!r}')
    named = {"paper": ("sgn", "node"), "robust": ("sat", "edge")}[mode]
    # Algorithm 1 has no filter, so its coupling option neither applies nor changes the mode's name.
    same = sign == named[0] and (algorithm == 1 or coupling == named[1])
    effective_mode = mode if same and (mode == "paper" or eps_raw == "auto") else "custom"
    gains = Gains(**{k: _num(alg[k], f"algorithm.{k}") for k in GAIN_KEYS if k in alg})

    agents_raw = raw.get("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise ScenarioError("agents: expected at least one [[agents]] entry")
    specs = [_agent(a, n, gains) for n, a in enumerate(agents_raw)]
    ids = [s["id"] for s in specs]
    seen: set[int] = set()
    for n, i in enumerate(ids):
        if i in seen:
            raise ScenarioError(f"agents[{n}].id: duplicate id {i}; every agent needs its own id")
        seen.add(i)
    dim = len(specs[0]["x0"])
    for n, s in enumerate(specs):
        for fld in ("x0", "v0"):
            if len(s[fld]) != dim:
                raise ScenarioError(
                    f"agents[{n}].{fld}: has {len(s[fld])} components but agents[0].x0 has {dim}; "
                    "all agents share one dimension"
                )
        if s["reference"].dim != dim:
            raise ScenarioError(f"agents[{n}].reference: has {s['reference'].dim} components but positions have {dim}")
        if isinstance(s["plant"], TwoLinkArm) and dim != 2:
            raise ScenarioError(f"agents[{n}].plant: a two-link-arm has 2 joint angles, but positions have {dim}")
    arms = [(n, s["plant"].g0) for n, s in enumerate(specs) if isinstance(s["plant"], TwoLinkArm)]
    for n, g0 in arms[1:]:
        if g0 != arms[0][1]:
            raise ScenarioError(
                f"agents[{n}].plant.g0: {g0!r} differs from agents[{arms[0][0]}].plant.g0 = {arms[0][1]!r}; "
                "all two-link arms of a run share one gravity"
            )

    edges = _graph(_table(raw, "graph"), ids, run.seed)
    nbrs: dict[int, list[int]] = {i: [] for i in ids}
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    if len(ids) > 1:
        _check_connected(ids, nbrs)

    refs = [s["reference"] for s in specs]
    r_bar, vr_bar, filt = _reference_bounds(
        refs, [s["gains"].eta for s in specs], [s["gains"].gamma for s in specs], run.T
    )
    d_max = max((len(v) for v in nbrs.values()), default=0)
    lam_bound = 2.0 * d_max  # Gershgorin bound on the Laplacian's largest eigenvalue

    warnings: list[str] = []
    if algorithm == 1:
        beta_max = max(s["gains"].beta for s in specs)
        stiffest = beta_max * lam_bound
        warnings += theorem1_violations(min(s["gains"].beta for s in specs), r_bar, vr_bar, gains.alpha)
    else:
        stiffest = max(filt * lam_bound, max(s["gains"].eta for s in specs))
        warnings += theorem2_violations(
            min(s["gains"].eta for s in specs), gains.kappa, gains.gamma, gains.alpha, gains.mu
        )
    for n, r in enumerate(refs):
        if not r.bounded:
            warnings.append(f"agents[{n}].reference: a ramp is unbounded, so Assumption 2 does not hold")
    if eps_raw == "auto":
        eps, is_auto = auto_eps(run.dt, stiffest) if stiffest > 0 else 1e-3, True
    else:
        eps, is_auto = float(eps_raw), False
    options = Options(
        sign=sign, eps=eps if sign == "sat" else 0.0, coupling=coupling, eps_auto=is_auto and sign == "sat"
    )

    agents = tuple(
        AgentSpec(
            id=s["id"],
            kind=s["kind"],
            x0=s["x0"],
            v0=s["v0"],
            plant=s["plant"],
            theta_hat0=s["theta_hat0"],
            reference=s["reference"],
            gains=s["gains"],
            neighbours=tuple(sorted(nbrs[s["id"]])),
            algorithm=algorithm,
            options=options,
        )
        for s in specs
    )
    network = raw.get("network", {})
    if not isinstance(network, dict):
        raise ScenarioError(f"network: expected a table, got {type(network).__name__}")
    return Scenario(name, run, algorithm, effective_mode, options, agents, edges, tuple(warnings), network)


def with_options(scn: Scenario, **changes: Any) -> Scenario:
    """Return ``scn`` with its options (``sign``, ``eps``, ``coupling``) replaced on every agent."""
    opts = replace(scn.options, **changes)
    agents = tuple(replace(a, options=opts) for a in scn.agents)
    return replace(scn, options=opts, agents=agents, mode="custom")


# --------------------------------------------------------------------------- pieces
def _run(tab: Mapping[str, Any]) -> RunConfig:
    _keys(tab, _RUN_KEYS, "run")
    d = RunConfig()
    T = _num(tab.get("T", d.T), "run.T")
    dt = _num(tab.get("dt", d.dt), "run.dt")
    if not T > 0:
        raise ScenarioError(f"run.T: must be > 0, got {T!r}")
    if not dt > 0:
        raise ScenarioError(f"run.dt: must be > 0, got {dt!r}")
    if dt > T:
        raise ScenarioError(f"run.dt: {dt!r} is longer than run.T = {T!r}")
    tail = _num(tab.get("tail_from", min(d.tail_from, 0.6 * T)), "run.tail_from")
    if not 0 <= tail <= T:
        raise ScenarioError(f"run.tail_from: must lie in [0, T] = [0, {T!r}], got {tail!r}")
    seed = _int(tab.get("seed", d.seed), "run.seed")
    sample_dt = _num(tab.get("sample_dt", max(d.sample_dt, dt) if T >= 1 else dt), "run.sample_dt")
    if not sample_dt >= dt:
        raise ScenarioError(f"run.sample_dt: must be >= run.dt = {dt!r}, got {sample_dt!r}")
    mode = _choice(tab.get("mode", d.mode), "run.mode", TIME_MODES)
    timeout = _num(tab.get("timeout_s", d.timeout_s), "run.timeout_s")
    if not timeout > 0:
        raise ScenarioError(f"run.timeout_s: must be > 0, got {timeout!r}")
    tel = _int(tab.get("telemetry_every", d.telemetry_every), "run.telemetry_every")
    if tel < 1:
        raise ScenarioError(f"run.telemetry_every: must be >= 1 step, got {tel}")
    return RunConfig(T, dt, tail, seed, sample_dt, mode, timeout, tel)


def _agent(a: Any, n: int, gains: Gains) -> dict[str, Any]:
    where = f"agents[{n}]"
    if not isinstance(a, dict):
        raise ScenarioError(f"{where}: expected a table, got {type(a).__name__}")
    _keys(a, _AGENT_KEYS, where)
    if "id" not in a:
        raise ScenarioError(f"{where}.id: missing; every agent needs an integer id")
    aid = _int(a["id"], f"{where}.id")
    kind = _choice(a.get("kind"), f"{where}.kind", KINDS)
    if "x0" not in a:
        raise ScenarioError(f"{where}.x0: missing; give the initial position, e.g. x0 = [0.0, 0.0]")
    x0 = _vector(a["x0"], f"{where}.x0")
    v0 = _vector(a.get("v0", [0.0] * len(x0)), f"{where}.v0")
    if kind == "single" and any(v0):
        raise ScenarioError(f"{where}.v0: a single integrator has no velocity state; remove v0")
    plant = None
    theta_hat0: tuple[float, ...] = ()
    if kind == "euler-lagrange":
        if "plant" not in a:
            raise ScenarioError(
                f"{where}.plant: an euler-lagrange agent needs one, "
                'e.g. plant = { model = "point-mass", m = 1.0, c = 0.5 }'
            )
        plant = _plant(a["plant"], f"{where}.plant")
        theta_hat0 = _vector(a.get("theta_hat0", [0.0] * plant.n_theta), f"{where}.theta_hat0")
        if len(theta_hat0) != plant.n_theta:
            raise ScenarioError(
                f"{where}.theta_hat0: has {len(theta_hat0)} components; "
                f"a {a['plant'].get('model')} has {plant.n_theta} parameters"
            )
    else:
        for key in ("plant", "theta_hat0"):
            if key in a:
                raise ScenarioError(f"{where}.{key}: only euler-lagrange agents have one; this agent is {kind!r}")
    if "reference" not in a:
        raise ScenarioError(f'{where}.reference: missing; e.g. reference = {{ kind = "constant", value = [0.0, 0.0] }}')
    ref = _reference(a["reference"], f"{where}.reference")
    own = {k: _num(a[k], f"{where}.{k}") for k in ("beta", "eta") if k in a}
    return {
        "id": aid,
        "kind": kind,
        "x0": x0,
        "v0": v0,
        "plant": plant,
        "theta_hat0": theta_hat0,
        "reference": ref,
        "gains": replace(gains, **own),
    }


def _plant(p: Any, where: str) -> PointMass | TwoLinkArm:
    if not isinstance(p, dict):
        raise ScenarioError(f'{where}: expected a table like {{ model = "point-mass", m = 1.0, c = 0.5 }}')
    model = _choice(p.get("model"), f"{where}.model", EL_MODELS)
    if model == "point-mass":
        _keys(p, _POINT_MASS_KEYS, where)
        m = _num(p.get("m", 1.0), f"{where}.m")
        c = _num(p.get("c", 0.0), f"{where}.c")
        if not m > 0:
            raise ScenarioError(f"{where}.m: a mass must be > 0, got {m!r}")
        return PointMass(m=m, c=c)
    _keys(p, _ARM_KEYS, where)
    vals = {k: _num(p[k], f"{where}.{k}") for k in _ARM_KEYS[1:] if k in p}
    for k in ("m1", "m2", "l1"):
        if k in vals and not vals[k] > 0:
            raise ScenarioError(f"{where}.{k}: must be > 0, got {vals[k]!r}")
    return TwoLinkArm(**vals)


def _reference(r: Any, where: str) -> Reference:
    if not isinstance(r, dict):
        raise ScenarioError(f'{where}: expected a table like {{ kind = "constant", value = [0.0, 0.0] }}')
    kind = _choice(r.get("kind"), f"{where}.kind", REF_KINDS)
    _keys(r, _REF_KEYS[kind], where)
    try:
        if kind == "constant":
            return constant(_vector(_need(r, "value", where), f"{where}.value"))
        if kind == "sinusoid":
            amp = _vector(_need(r, "amplitude", where), f"{where}.amplitude")
            opt = {k: _vector(r[k], f"{where}.{k}") for k in ("phase", "offset") if k in r}
            return sinusoid(amp, _vector(_need(r, "omega", where), f"{where}.omega"), **opt)
        if kind == "sum-of-sinusoids":
            terms = _need(r, "terms", where)
            if not isinstance(terms, list) or not terms:
                raise ScenarioError(f"{where}.terms: expected a non-empty list of {{ amplitude, omega, phase }} tables")
            clean = []
            for k, term in enumerate(terms):
                tw = f"{where}.terms[{k}]"
                if not isinstance(term, dict):
                    raise ScenarioError(f"{tw}: expected a table with amplitude, omega and phase")
                _keys(term, ("amplitude", "omega", "phase"), tw)
                fields = ("amplitude", "omega") + (("phase",) if "phase" in term else ())
                clean.append({f: _vector(_need(term, f, tw), f"{tw}.{f}") for f in fields})
            off = _vector(r["offset"], f"{where}.offset") if "offset" in r else None
            return sum_of_sinusoids(clean, off)
        off = _vector(r["offset"], f"{where}.offset") if "offset" in r else None
        return ramp(_vector(_need(r, "slope", where), f"{where}.slope"), off)
    except ValueError as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(f"{where}: {exc}; all components of a reference share one dimension") from None


def _graph(g: Mapping[str, Any], ids: list[int], seed: int) -> tuple[tuple[int, int], ...]:
    _keys(g, _GRAPH_KEYS, "graph")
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
            a, b = (_int(v, f"graph.edges[{k}]") for v in e)
            for v in (a, b):
                if v not in known:
                    raise ScenarioError(f"graph.edges[{k}]: agent {v} does not exist; agent ids are {sorted(known)}")
            if a == b:
                raise ScenarioError(f"graph.edges[{k}]: self-loop [{a}, {a}]; an edge joins two different agents")
            pairs.append((a, b))
    elif "kind" in g:
        kind = _choice(g["kind"], "graph.kind", GRAPH_KINDS)
        n = _int(g.get("n", len(ids)), "graph.n")
        if n != len(ids):
            raise ScenarioError(f"graph.n: is {n} but the scenario has {len(ids)} agents")
        mean_degree = _num(g.get("mean_degree", min(4.0, n - 1.0)), "graph.mean_degree")
        gseed = _int(g.get("seed", seed), "graph.seed")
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


def _reference_bounds(
    refs: list[Reference], eta: list[float], gamma: list[float], T: float
) -> tuple[float, float, float]:
    """Sampled ``max |r_i|``, ``max |vr_i|`` (Euclidean) and the largest filter gain beta_i over [0, T].

    The grid has 64 samples per period of the fastest sinusoid (257 to 4001
    points), which puts a sampled peak within 0.1 % of the true one; one bank
    evaluation per block of agents keeps a 10,000-agent scenario quick to load.
    """
    w_max = max((abs(w) for r in refs for row in r.omega for w in row), default=0.0)
    n_grid = int(np.clip(64 * T * w_max / (2 * np.pi) + 1, 257, 4001))
    t = np.linspace(0.0, T, n_grid)
    r_bar = vr_bar = filt = 0.0
    block = max(1, 2_000_000 // (n_grid * refs[0].dim))
    for k in range(0, len(refs), block):
        r, vr, ar = evaluate_bank(bank_of(refs[k : k + block]), t)
        r_bar = max(r_bar, float(np.linalg.norm(r, axis=-1).max()))
        vr_bar = max(vr_bar, float(np.linalg.norm(vr, axis=-1).max()))
        e = np.array(eta[k : k + block])[:, None]
        g = np.array(gamma[k : k + block])[:, None]
        filt = max(filt, float(filter_gain(r, vr, ar, e, g).max()))
    return r_bar, vr_bar, filt


def _check_connected(ids: list[int], nbrs: dict[int, list[int]]) -> None:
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


# --------------------------------------------------------------------------- primitives
def _table(raw: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    val = raw.get(key, {})
    if not isinstance(val, dict):
        raise ScenarioError(f"{key}: expected a table [{key}], got {type(val).__name__}")
    return val


def _keys(tab: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    for k in tab:
        if k not in allowed:
            raise ScenarioError(f"{where}: unknown key {k!r}; allowed: {', '.join(allowed)}")


def _need(tab: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in tab:
        raise ScenarioError(f"{where}.{key}: missing")
    return tab[key]


def _num(val: Any, where: str, what: str = "a number") -> float:
    if isinstance(val, bool) or not isinstance(val, int | float):
        raise ScenarioError(f"{where}: expected {what}, got {val!r}")
    if not math.isfinite(val):
        raise ScenarioError(f"{where}: expected a finite number, got {val!r}")
    return float(val)


def _int(val: Any, where: str) -> int:
    if isinstance(val, bool) or not isinstance(val, int):
        raise ScenarioError(f"{where}: expected an integer, got {val!r}")
    return int(val)


def _choice(val: Any, where: str, allowed: tuple[str, ...]) -> str:
    if val not in allowed:
        shown = "missing" if val is None else repr(val)
        raise ScenarioError(f"{where}: got {shown}; allowed: {', '.join(allowed)}")
    return val


def _vector(val: Any, where: str) -> tuple[float, ...]:
    if not isinstance(val, list) or not val:
        raise ScenarioError(f"{where}: expected a non-empty list of numbers, got {val!r}")
    return tuple(_num(v, f"{where}[{k}]") for k, v in enumerate(val))
