"""The scenario file: parse, override, validate, resolve.

A scenario is a TOML file naming the run, the algorithm and its options, the
graph, one entry per agent (see ``examples/paper.toml``) and, optionally, the
impairments of the network (``examples/impaired.toml``). It is parsed once,
here: :func:`load` returns a :class:`Scenario` whose agents are fully resolved
:class:`agents.model.spec.AgentSpec` objects (boundary-layer width already chosen,
neighbours listed, the incoming link of every neighbour with its channel model),
which the engine and the agent processes use as they are.

The ``[network]`` table has one table per channel and a list of per-link
overrides. ``[network.sensing]`` is what Algorithm 1 measures of its neighbours'
positions: ``delay``, ``loss``, ``noise``, ``every``, ``stale_after``.
``[network.comm]`` is Algorithm 2's filter messages: ``delay``, ``loss``,
``duplicate``, ``reorder``, ``stale_after``. The rule for the keys only one
channel has: a measurement is taken by the receiver, so only it is noisy or
sampled every k steps; a message travels, so only it can arrive twice or out
of order. A key of the other channel is an error naming the channel and its
keys. Each ``[[network.links]]`` entry (``from``, ``to``, ``channel``) replaces
the keys it gives, whole (a ``delay`` table replaces the channel's ``delay``
table, it is not merged into it), on that one directed link. A kind's
parameters that are not given take :class:`agents.channel.models.Delay`'s and
:class:`agents.channel.models.Loss`'s defaults; ``kind`` itself defaults to
``constant`` (delay), ``bernoulli`` (loss) and ``gaussian`` (noise).

Every problem with the input raises :class:`ScenarioError` with one line that
names the field, the value and what is allowed; the CLI prints it and exits 2.
Gains that break a theorem's condition, impairments of a channel the algorithm
does not read and realtime-only timing in a lockstep run are warnings, not errors.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.channel.models import CHANNELS, IDEAL, Link
from agents.model.controllers import (
    ACCURACY_RATIO,
    AUTO_EPS_STEP_RATIO,
    COUPLINGS,
    EULER_LIMIT,
    LAYER_TIME_S,
    MODES,
    SIGNS,
    auto_eps,
    filter_gain,
    theorem1_violations,
    theorem2_violations,
)
from agents.model.plants import EL_MODELS, KINDS, PointMass, TwoLinkArm
from agents.model.references import KINDS as REF_KINDS
from agents.model.references import Reference, bank_of, constant, evaluate_bank, ramp, sinusoid, sum_of_sinusoids
from agents.model.spec import ADAPTATIONS, TIME_MODES, AgentSpec, Gains, Options
from agents.node.settings import ON_AGENT_LOSS
from sim.scenario.fields import (
    IN_SECONDS_TWIN,
    STEP_TOL,
    ScenarioError,
    as_choice,
    as_int,
    as_number,
    as_vector,
    check_keys,
    need_key,
    sub_table,
    whole_steps,
)
from sim.scenario.graph import neighbours_of, parse_graph
from sim.scenario.network import KINDED, NetworkConfig, parse_network

GAIN_KEYS = ("beta", "alpha", "eta", "kappa", "gamma", "mu")

_TOP_KEYS = ("name", "run", "algorithm", "graph", "agents", "network", "sweep")
_RUN_KEYS = (
    "T",
    "dt",
    "tail_from",
    "seed",
    "sample_dt",
    "mode",
    "timeout_s",
    "telemetry_every",
    "max_miss_fraction",
    "on_agent_loss",
    "converge",
    "converge_tolerance",
    "control_period_s",
)
_ALG_KEYS = ("id", "mode", "sign", "eps", "coupling", "adaptation", "sigma", *GAIN_KEYS)
DEFAULT_SIGMA = 0.1  # the sigma-modification's leakage rate, 1/s, when algorithm.sigma is not given
# An agent's timing keys are AgentSpec's defaulted fields, bar the links this module resolves for it.
_TIMING_DEFAULTS: dict[str, Any] = {
    f.name: f.default for f in fields(AgentSpec) if f.default is not MISSING and f.name != "incoming"
}
TIMING_KEYS = tuple(_TIMING_DEFAULTS)
# period_s / offset_s: the same timing in seconds, a whole number of steps of run.dt.
_AGENT_KEYS = (
    "id",
    "kind",
    "x0",
    "v0",
    "plant",
    "theta_hat0",
    "reference",
    "beta",
    "eta",
    *TIMING_KEYS,
    "period_s",
    "offset_s",
)
_POINT_MASS_KEYS = ("model", "m", "c")
_ARM_KEYS = ("model", "m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g0")
_REF_KEYS = {
    "constant": ("kind", "value"),
    "sinusoid": ("kind", "amplitude", "omega", "phase", "offset"),
    "sum-of-sinusoids": ("kind", "terms", "offset"),
    "ramp": ("kind", "slope", "offset"),
}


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
    max_miss_fraction : float
        A realtime run whose agents miss more than this fraction of their step
        deadlines is marked ``degraded``.
    on_agent_loss : {"continue", "stop"}
        What a networked run does when an agent process dies (its liveliness
        token goes): its neighbours go on without it, or every agent stops at
        once with an error naming it.
    converge : bool
        ``hetdat sim`` reruns at dt / 2 and dt / 4 and writes the ``convergence`` block
        (as ``--converge``).
    converge_tolerance : float
        Largest relative change of a tail metric between consecutive steps of a converged run.
    control_period_s : float or None
        Every agent's control period in seconds unless it gives its own ``period`` or
        ``period_s`` (a digital controller at ``1 / control_period_s`` Hz on a plant
        integrated at ``dt``); None: every step.
    """

    T: float = 100.0
    dt: float = 1e-3
    tail_from: float = 60.0
    seed: int = 0
    sample_dt: float = 0.1
    mode: str = "lockstep"
    timeout_s: float = 10.0
    telemetry_every: int = 100
    max_miss_fraction: float = 0.01
    on_agent_loss: str = "continue"
    converge: bool = False
    converge_tolerance: float = 0.05
    control_period_s: float | None = None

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
        Theorem conditions the gains break, assumptions the references break,
        settings that have no effect in this run.
    network : NetworkConfig
        The ``[network]`` table, resolved; every agent's ``incoming`` links already
        carry the model of their direction.
    eps_rule : str
        How the boundary-layer width was chosen (the rule and its numbers), "" for ``sgn``.
    stiffest_gain : float
        ``k`` of the stiffest sign site (gain times the Laplacian's eigenvalue bound),
        the rate of the boundary layer being ``k / eps``.
    accuracy : tuple of str
        Loops the step does not resolve (:func:`accuracy_warnings`), kept apart from
        ``warnings``: they are about the integration, not about the scenario.
    period_in_s : frozenset of int
        The agents whose control period was given in seconds (``period_s`` or
        ``run.control_period_s``): a refined step keeps its duration even when it is one step.
    """

    name: str
    run: RunConfig
    algorithm: int
    mode: str
    options: Options
    agents: tuple[AgentSpec, ...]
    edges: tuple[tuple[int, int], ...]
    warnings: tuple[str, ...] = ()
    network: NetworkConfig = field(default_factory=NetworkConfig)
    eps_rule: str = ""
    stiffest_gain: float = 0.0
    accuracy: tuple[str, ...] = ()
    period_in_s: frozenset[int] = frozenset()

    @property
    def ids(self) -> tuple[int, ...]:
        """Agent ids in file order."""
        return tuple(a.id for a in self.agents)

    @property
    def dim(self) -> int:
        """Common position dimension p."""
        return self.agents[0].dim

    def links(self) -> tuple[Link, ...]:
        """Every directed link: each agent's incoming links, agents in file order, neighbours ascending."""
        return tuple(lk for a in self.agents for lk in a.links())

    @property
    def ideal_network(self) -> bool:
        """Whether every link is ideal and every agent updates at every step from step 0.

        Then a run is today's: every neighbour's value of the current step, intact.
        ``clock_skew`` and ``jitter`` (realtime timing) do not enter.
        """
        return all(a.period == 1 and a.offset == 0 for a in self.agents) and all(lk.ideal for lk in self.links())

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
        TOML file (UTF-8, as TOML requires). Files it names (an empirical delay's ``file``) are relative
        to its folder.
    overrides : list of str
        ``key=value`` items as given to ``--set``: a dotted key (``run.dt``,
        ``algorithm.mode``, ``agents.5.beta`` for the agent with id 5,
        ``network.comm.delay.mean``) and a TOML value (bare words are taken as strings).

    Raises
    ------
    ScenarioError
    """
    p = Path(path)
    return from_dict(read_raw(p, overrides), default_name=p.stem, base_dir=p.parent)


def read_raw(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The scenario file as parsed TOML, ``--set`` overrides applied, not yet validated.

    Raises
    ------
    ScenarioError
        When the file cannot be read, is not UTF-8 or not TOML, or an override is malformed.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except IsADirectoryError:
        raise ScenarioError(
            f"{path}: is a folder, not a scenario file; give a TOML file, e.g. examples/paper.toml"
        ) from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario file ({exc.strerror or type(exc).__name__})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            f"{path}: not a text file (byte {data[exc.start]:#04x} at offset {exc.start} is not UTF-8); "
            "a scenario is a UTF-8 TOML file, e.g. examples/paper.toml"
        ) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    for item in overrides:
        apply_override(raw, item)
    return raw


def apply_override(raw: dict[str, Any], item: str) -> None:
    """Apply one ``--set key=value`` to the raw scenario dict, in place.

    Missing tables on the way are created. A list is addressed by index:
    ``network.links.0.loss.p`` is the first ``[[network.links]]`` entry's loss (index
    ``len`` adds an entry). Since ``--set`` cannot delete keys, setting
    ``graph.kind`` drops the file's edge list (and ``graph.edges`` the generator's keys),
    setting an interval in seconds (``every_s``, ``period_s``, ``offset_s``) drops the same
    interval in steps beside it (and the other way round), and changing the kind of a
    ``network.<channel>.delay``, ``.loss`` or ``.noise`` table drops the keys the new kind
    does not have.
    """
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
    rooted = True
    if parts[0] == "agents" and len(parts) >= 3:
        try:
            want = int(parts[1])
        except ValueError:
            raise ScenarioError(f"--set {item!r}: agents.<id>.<field> needs a numeric id, got {parts[1]!r}") from None
        match = [a for a in raw.get("agents", []) if isinstance(a, dict) and a.get("id") == want]
        if not match:
            ids = [a.get("id") for a in raw.get("agents", []) if isinstance(a, dict)]
            raise ScenarioError(f"--set {item!r}: no agent with id {want}; ids are {ids}")
        node, parts, rooted = match[0], parts[2:], False
    walked: list[str] = []
    for part in parts[:-1]:
        node = _step_into(node, part, item, ".".join(walked))
        walked.append(part)
    if isinstance(node, list):
        n = _list_index(node, parts[-1], item, ".".join(walked))
        if n == len(node):
            node.append(value)
        else:
            node[n] = value
        return
    old = node.get(parts[-1])
    node[parts[-1]] = value
    twin = IN_SECONDS_TWIN.get(parts[-1])
    whole = key.split(".")
    # an agent's period / offset, a sensing channel's or a link entry's every: nowhere else
    interval = (not rooted and len(parts) == 1) or (
        parts[-1] in ("every", "every_s") and (whole[:2] == ["network", "sensing"] and len(whole) == 3
                                               or whole[:2] == ["network", "links"] and len(whole) == 4)
    )  # fmt: skip
    if twin is not None and interval:
        # The same interval in steps and in seconds: the one set replaces the file's other one.
        node.pop(twin, None)
    if not rooted:
        return
    if parts[0] == "graph" and len(parts) == 2 and parts[1] in ("kind", "edges"):
        # A graph is given one way: setting a generator from the command line replaces the
        # file's edge list (and the other way round), since --set cannot delete keys.
        other = ("edges",) if parts[1] == "kind" else ("kind", "n", "mean_degree", "seed")
        for k in other:
            node.pop(k, None)
    elif len(parts) == 4 and parts[0] == "network" and parts[1] in CHANNELS and parts[3] == "kind":
        # The old kind's parameters would be unknown keys of the new one, and --set cannot delete them.
        kinds, default = KINDED.get(parts[2], ({}, ""))
        if value in kinds and value != (default if old is None else old):
            for k in [k for k in node if k not in kinds[value]]:
                del node[k]


def _list_index(node: list[Any], part: str, item: str, where: str) -> int:
    """``part`` as an index of the list at ``where``: 0 .. len - 1, or len to append an entry."""
    try:
        n = int(part)
    except ValueError:
        raise ScenarioError(
            f"--set {item!r}: {where} is a list; address an entry by its index 0..{len(node)}, e.g. {where}.0"
        ) from None
    if not 0 <= n <= len(node):
        raise ScenarioError(
            f"--set {item!r}: {where} has {len(node)} entries; give an index 0..{len(node) - 1} "
            f"(or {len(node)} to add one)"
        )
    return n


def _step_into(node: Any, part: str, item: str, where: str) -> Any:
    """The table (or list) ``part`` of ``node``, created as a table when missing (``--set`` makes its path)."""
    if isinstance(node, list):
        n = _list_index(node, part, item, where)
        if n == len(node):
            node.append({})
        nxt = node[n]
        if not isinstance(nxt, dict):
            raise ScenarioError(f"--set {item!r}: {where}.{part} is not a table")
        return nxt
    nxt = node.get(part)
    if nxt is None:
        nxt = node[part] = {}
    if not isinstance(nxt, dict | list):
        raise ScenarioError(f"--set {item!r}: {part!r} is not a table")
    return nxt


def from_dict(raw: Mapping[str, Any], default_name: str = "scenario", base_dir: str | Path | None = None) -> Scenario:
    """Validate a raw scenario mapping (as parsed from TOML) and resolve it.

    Parameters
    ----------
    raw : Mapping
    default_name : str
        The name when ``raw`` has none.
    base_dir : str or Path, optional
        Folder that relative paths in the scenario (an empirical delay's ``file``) are
        taken from; the working directory when None.

    Raises
    ------
    ScenarioError
    """
    check_keys(raw, _TOP_KEYS, "scenario")
    if "sweep" in raw:
        sweep_table(raw["sweep"])  # validated here too: `hetdat sim` and `run` of a study file ignore it
    name = raw.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"name: expected a non-empty string, got {name!r}")
    run = _run(sub_table(raw, "run"))
    alg = _algorithm(sub_table(raw, "algorithm"))
    specs = _agents(raw.get("agents"), alg.gains, run.dt, run.control_period_s)
    ids = [s["id"] for s in specs]
    edges = parse_graph(sub_table(raw, "graph"), ids, run.seed)
    nbrs = neighbours_of(ids, edges)
    network = parse_network(sub_table(raw, "network"), nbrs, Path(base_dir) if base_dir is not None else Path(), run.dt)
    stiffest, warnings = _theorem_warnings(alg, run, specs, nbrs)
    warnings += _network_warnings(network, alg.id, run, specs)
    warnings += delay_resolution_warnings(network, alg.id, run.dt)
    max_period = max(s.get("period", 1) for s in specs)
    interval = run.dt * max_period
    if alg.sigma * interval >= 1:
        # theta_hat moves by -h sigma (theta_hat - theta_hat(0)) per update: at h sigma >= 1 it overshoots
        raise ScenarioError(
            f"algorithm.sigma: {alg.sigma!r} 1/s times the longest control interval {interval:g} s is "
            f"{alg.sigma * interval:.3g} >= 1, so each update would leak past theta_hat(0); "
            f"give algorithm.sigma < {1 / interval:.3g} 1/s"
        )
    options, eps_rule = _options(alg, run, stiffest, max_period)
    accuracy = accuracy_warnings(options, stiffest, run.dt, max_period, alg.gains.alpha, specs)
    agents = _resolve(specs, nbrs, alg.id, options, network, run.seed)
    return Scenario(
        name=name,
        run=run,
        algorithm=alg.id,
        mode=alg.effective_mode,
        options=options,
        agents=agents,
        edges=edges,
        warnings=tuple(warnings),
        network=network,
        eps_rule=eps_rule,
        stiffest_gain=stiffest,
        accuracy=tuple(accuracy),
        period_in_s=frozenset(sp["id"] for sp in specs if sp["period_in_s"]),
    )


def sweep_table(tab: Any) -> tuple[dict[str, list[Any]], int | None]:
    """The ``[sweep]`` table's grid (dotted key -> values) and repeat (None if not given).

    ``hetdat sweep`` runs it; every other command only checks it. Grid values are
    checked against the scenario by the sweep, cell by cell.

    Raises
    ------
    ScenarioError
    """
    if not isinstance(tab, dict):
        raise ScenarioError(f"sweep: expected a table [sweep] with grid = {{...}} and repeat, got {tab!r}")
    check_keys(tab, ("grid", "repeat"), "sweep")
    grid_tab = tab.get("grid", {})
    if not isinstance(grid_tab, dict):
        example = '{ "network.comm.loss.p" = [0, 0.1] }'
        raise ScenarioError(f"sweep.grid: expected a table like {example}, got {grid_tab!r}")
    repeat = tab.get("repeat")
    if repeat is not None and (isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1):
        raise ScenarioError(f"sweep.repeat: expected an integer >= 1, got {repeat!r}")
    return _flatten_grid(grid_tab, ""), repeat


def _flatten_grid(tab: Mapping[str, Any], prefix: str) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for k, v in tab.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten_grid(v, f"{key}."))
        elif isinstance(v, list):
            if not v:
                raise ScenarioError(f'sweep.grid."{key}": an empty list; give at least one value')
            out[key] = v
        else:
            raise ScenarioError(f'sweep.grid."{key}": expected a list of values, e.g. [0, 0.1], got {v!r}')
    return out


def with_options(scn: Scenario, **changes: Any) -> Scenario:
    """Return ``scn`` with its options (``sign``, ``eps``, ``coupling``) replaced on every agent."""
    opts = replace(scn.options, **changes)
    agents = tuple(replace(a, options=opts) for a in scn.agents)
    rule = scn.eps_rule if opts.eps == scn.options.eps and opts.sign == scn.options.sign else _given_rule(opts)
    return replace(scn, options=opts, agents=agents, mode="custom", eps_rule=rule)


# --------------------------------------------------------------------------- pieces
@dataclass(frozen=True)
class _Algorithm:
    """The ``[algorithm]`` table, validated; ``eps`` is still ``"auto"`` or a number."""

    id: int
    mode: str
    effective_mode: str
    sign: str
    coupling: str
    eps: str | float
    gains: Gains
    adaptation: str = "gradient"
    sigma: float = 0.0


def _algorithm(alg: Mapping[str, Any]) -> _Algorithm:
    check_keys(alg, _ALG_KEYS, "algorithm")
    algorithm = as_int(alg.get("id", 1), "algorithm.id")
    if algorithm not in (1, 2):
        raise ScenarioError(
            f"algorithm.id: got {algorithm}; allowed: 1 (neighbours' positions), 2 (communicated filter)"
        )
    mode = as_choice(alg.get("mode", "paper"), "algorithm.mode", MODES)
    sign = as_choice(alg.get("sign", "sgn" if mode == "paper" else "sat"), "algorithm.sign", SIGNS)
    coupling = as_choice(alg.get("coupling", "node" if mode == "paper" else "edge"), "algorithm.coupling", COUPLINGS)
    eps_raw = alg.get("eps", "auto")
    if eps_raw != "auto":
        eps_val = as_number(eps_raw, "algorithm.eps", 'a width > 0 or "auto"')
        if not eps_val > 0:
            raise ScenarioError(f'algorithm.eps: must be > 0 or "auto", got {eps_raw!r}')
        eps_raw = eps_val
    named = {"paper": ("sgn", "node"), "robust": ("sat", "edge")}[mode]
    # Algorithm 1 has no filter, so its coupling option neither applies nor changes the mode's name.
    same = sign == named[0] and (algorithm == 1 or coupling == named[1])
    effective_mode = mode if same and (mode == "paper" or eps_raw == "auto") else "custom"
    adaptation = as_choice(alg.get("adaptation", "gradient"), "algorithm.adaptation", ADAPTATIONS)
    sigma = as_number(alg.get("sigma", DEFAULT_SIGMA), "algorithm.sigma", "a leakage rate > 0, 1/s")
    if not sigma > 0:
        raise ScenarioError(f"algorithm.sigma: must be > 0 (a leakage rate, 1/s, e.g. {DEFAULT_SIGMA}), got {sigma!r}")
    if adaptation == "gradient":
        sigma = 0.0  # read only by the sigma-modification: a gradient run is the same run whatever sigma says
    elif mode == "paper":
        effective_mode = "custom"  # the paper's adaptation is the gradient law; sigma is a robust-mode option
    gains = Gains(**{k: as_number(alg[k], f"algorithm.{k}") for k in GAIN_KEYS if k in alg})
    return _Algorithm(algorithm, mode, effective_mode, sign, coupling, eps_raw, gains, adaptation, sigma)


def agent_where(a: Any, n: int) -> str:
    """How an error names the agent at list position ``n``: by its id, as ``--set agents.<id>...`` does.

    ``agents.5`` for the entry with ``id = 5``; ``agents[4]`` (its place in the file) only
    while it has no usable id.
    """
    aid = a.get("id") if isinstance(a, dict) else None
    if isinstance(aid, int) and not isinstance(aid, bool):
        return f"agents.{aid}"
    return f"agents[{n}]"


def _agents(agents_raw: Any, gains: Gains, dt: float, control_period_s: float | None = None) -> list[dict[str, Any]]:
    if not isinstance(agents_raw, list) or not agents_raw:
        raise ScenarioError("agents: expected at least one [[agents]] entry")
    specs = [_agent(a, n, gains, dt, control_period_s) for n, a in enumerate(agents_raw)]
    seen: dict[int, int] = {}
    for n, s in enumerate(specs):
        if s["id"] in seen:
            raise ScenarioError(
                f"agents[{n}].id: duplicate id {s['id']} (agents[{seen[s['id']]}] has it too); "
                "every agent needs its own id"
            )
        seen[s["id"]] = n
    dim = len(specs[0]["x0"])
    first = f"agents.{specs[0]['id']}"
    for s in specs:
        where = f"agents.{s['id']}"
        for fld in ("x0", "v0"):
            if len(s[fld]) != dim:
                raise ScenarioError(
                    f"{where}.{fld}: has {len(s[fld])} components but {first}.x0 (the first agent's) has {dim}; "
                    "all agents share one dimension"
                )
        if s["reference"].dim != dim:
            raise ScenarioError(f"{where}.reference: has {s['reference'].dim} components but positions have {dim}")
        if isinstance(s["plant"], TwoLinkArm) and dim != 2:
            raise ScenarioError(f"{where}.plant: a two-link-arm has 2 joint angles, but positions have {dim}")
    arms = [(s["id"], s["plant"].g0) for s in specs if isinstance(s["plant"], TwoLinkArm)]
    for aid, g0 in arms[1:]:
        if g0 != arms[0][1]:
            raise ScenarioError(
                f"agents.{aid}.plant.g0: {g0!r} differs from agents.{arms[0][0]}.plant.g0 = {arms[0][1]!r}; "
                "all two-link arms of a run share one gravity"
            )
    return specs


def _resolve(
    specs: list[dict[str, Any]],
    nbrs: dict[int, list[int]],
    algorithm: int,
    options: Options,
    network: NetworkConfig,
    seed: int,
) -> tuple[AgentSpec, ...]:
    """The agents' specs, each with the link from every neighbour on the channel its algorithm reads."""
    by_id = {s["id"]: s for s in specs}
    channel = "sensing" if algorithm == 1 else "comm"
    read = network.channel(channel)
    own = {(o.src, o.dst): o.model for o in network.overrides if o.channel == channel}

    def incoming(i: int) -> tuple[Link, ...]:
        return tuple(
            Link(
                channel,
                j,
                i,
                own.get((j, i), read),
                seed=seed,
                src_period=by_id[j]["period"],
                src_offset=by_id[j]["offset"],
            )
            for j in nbrs[i]
        )

    return tuple(
        AgentSpec(
            id=s["id"],
            kind=s["kind"],
            x0=s["x0"],
            v0=s["v0"],
            plant=s["plant"],
            theta_hat0=s["theta_hat0"],
            reference=s["reference"],
            gains=s["gains"],
            neighbours=tuple(nbrs[s["id"]]),
            algorithm=algorithm,
            options=options,
            incoming=incoming(s["id"]),
            **{k: s[k] for k in TIMING_KEYS},
        )
        for s in specs
    )


def _theorem_warnings(
    alg: _Algorithm, run: RunConfig, specs: list[dict[str, Any]], nbrs: dict[int, list[int]]
) -> tuple[float, list[str]]:
    """The stiffest rate of the closed loop (for the boundary layer) and the theorems' broken conditions."""
    refs = [s["reference"] for s in specs]
    r_bar, vr_bar, filt = _reference_bounds(
        refs, [s["gains"].eta for s in specs], [s["gains"].gamma for s in specs], run.T
    )
    d_max = max((len(v) for v in nbrs.values()), default=0)
    lam_bound = 2.0 * d_max  # Gershgorin bound on the Laplacian's largest eigenvalue
    gains = alg.gains
    warnings: list[str] = []
    if alg.id == 1:
        beta_max = max(s["gains"].beta for s in specs)
        stiffest = beta_max * lam_bound
        warnings += theorem1_violations(min(s["gains"].beta for s in specs), r_bar, vr_bar, gains.alpha)
    else:
        stiffest = max(filt * lam_bound, max(s["gains"].eta for s in specs))
        warnings += theorem2_violations(
            min(s["gains"].eta for s in specs), gains.kappa, gains.gamma, gains.alpha, gains.mu
        )
    for s, r in zip(specs, refs, strict=True):
        if not r.bounded:
            warnings.append(f"agents.{s['id']}.reference: a ramp is unbounded, so Assumption 2 does not hold")
    return stiffest, warnings


def _options(alg: _Algorithm, run: RunConfig, stiffest: float, max_period: int = 1) -> tuple[Options, str]:
    """The resolved options and the rule that chose the width (docs/ALGORITHMS.md, "Time model")."""
    # A controller holds its input for period dt seconds, the sign sites' own Euler step: the width
    # is the layer's time constant, widened only where that interval would make it unstable.
    interval = run.dt * max_period
    sat = alg.sign == "sat"
    if alg.eps == "auto":
        eps, is_auto = auto_eps(stiffest, interval) if stiffest > 0 else 1e-3, True
        if stiffest <= 0:
            rule = "auto: 1e-3 (no coupled sign site)"
        elif interval / AUTO_EPS_STEP_RATIO > LAYER_TIME_S:
            rule = (
                f"auto: eps = k x control interval / {AUTO_EPS_STEP_RATIO:g} = {stiffest:.4g} x {interval:g} s / "
                f"{AUTO_EPS_STEP_RATIO:g}, widened from k x {LAYER_TIME_S * 1e3:g} ms because the slowest controller "
                f"updates only every {interval:g} s (period {max_period} x dt); k = the stiffest site's gain x 2 d_max"
            )
        else:
            rule = (
                f"auto: eps = k x tau_layer = {stiffest:.4g} x {LAYER_TIME_S * 1e3:g} ms (the layer's time constant; "
                "the same at every step with control updates every <= 1 ms); k = the stiffest site's gain x 2 d_max"
            )
    else:
        eps, is_auto = float(alg.eps), False
        rule = "given: algorithm.eps"
    opts = Options(
        sign=alg.sign,
        eps=eps if sat else 0.0,
        coupling=alg.coupling,
        eps_auto=is_auto and sat,
        adaptation=alg.adaptation,
        sigma=alg.sigma,
    )
    return opts, rule if sat else ""


def _given_rule(opts: Options) -> str:
    """The rule of a width set in code (:func:`with_options`)."""
    return "given" if opts.sign == "sat" else ""


def accuracy_warnings(
    options: Options, stiffest: float, dt: float, max_period: int, alpha: float, specs: list[dict[str, Any]]
) -> list[str]:
    """Steps that do not resolve the boundary layer or an Euler-Lagrange velocity loop, before the run.

    The layer's rate is ``k / eps``; the run resolves it when ``dt k / eps <= ACCURACY_RATIO``.
    A held input (``period`` > 1) makes ``period dt`` the sign sites' step, unstable from
    ``EULER_LIMIT``. A point mass's velocity loop has the rate ``(alpha + m_hat) / m``
    at its initial estimate; its adaptation can raise ``m_hat`` during the run, which the
    summary checks (:mod:`sim.results.summary`). A ``sgn`` switch has no layer to resolve.
    """
    out: list[str] = []
    if options.sign == "sgn" and stiffest > 0:
        out.append(
            f"algorithm.sign: sgn has no boundary layer to resolve; forward Euler chatters at every sign site "
            f"with an amplitude of about dt k = {dt * stiffest:.3g} and the result depends on run.dt at any step "
            '(mode "robust" replaces it with a layer)'
        )
    elif options.sign == "sat" and stiffest > 0:
        ratio = dt * stiffest / options.eps
        if ratio > ACCURACY_RATIO:
            unstable = ratio >= EULER_LIMIT
            edge = f", beyond Euler's stability limit {EULER_LIMIT:g}: the run may diverge" if unstable else ""
            out.append(
                f"run.dt: {dt:g} s does not resolve the boundary layer: dt k / eps = {ratio:.3g} > {ACCURACY_RATIO:g} "
                f"(k = {stiffest:.4g}, eps = {options.eps:.4g}){edge}; run.dt <= "
                f"{ACCURACY_RATIO * options.eps / stiffest:.3g} would (k is a bound: hetdat sim --converge decides)"
            )
        held = dt * max_period * stiffest / options.eps
        if max_period > 1 and held >= EULER_LIMIT:
            out.append(
                f"agents.*.period: a controller that updates every {max_period} steps ({max_period * dt:g} s) steps "
                f"its layer by period dt k / eps = {held:.3g} >= {EULER_LIMIT:g}, Euler's stability limit; "
                f'give algorithm.eps >= {max_period * dt * stiffest / AUTO_EPS_STEP_RATIO:.3g} or eps = "auto"'
            )
    for s in specs:
        plant = s["plant"]
        if not isinstance(plant, PointMass):
            continue
        m = float(np.min(plant.m))
        rate = (alpha + max(0.0, s["theta_hat0"][0])) / m
        if dt * rate > ACCURACY_RATIO:
            out.append(
                f"agents.{s['id']}: dt (alpha + m_hat0) / m = {dt * rate:.3g} > {ACCURACY_RATIO:g}: the step does not "
                f"resolve the Euler-Lagrange velocity loop; run.dt <= {ACCURACY_RATIO / rate:.3g} would"
            )
    return out


def _network_warnings(network: NetworkConfig, algorithm: int, run: RunConfig, specs: list[dict[str, Any]]) -> list[str]:
    """Settings that have no effect in this run: the unread channel, realtime timing in lockstep."""
    used = "sensing" if algorithm == 1 else "comm"
    unused = "comm" if algorithm == 1 else "sensing"
    out: list[str] = []
    tail = f"but algorithm {algorithm} reads the {used} channel; it has no effect in this run"
    if network.channel(unused) != IDEAL:
        out.append(f"network.{unused}: set, {tail}")
    for n, o in enumerate(network.overrides):
        if o.channel == unused:
            out.append(f"network.links[{n}]: on the {unused} channel, {tail}")
    if run.mode == "lockstep":
        given = [
            f"agents.{s['id']}.{k}" for s in specs for k in ("clock_skew", "jitter") if s[k] != _TIMING_DEFAULTS[k]
        ]
        if given:
            shown = ", ".join(given[:5]) + (f" and {len(given) - 5} more" if len(given) > 5 else "")
            out.append(f'{shown}: set, but run.mode is "lockstep"; clock_skew and jitter apply to realtime runs only')
    return out


def delay_steps(d: float, dt: float) -> int:
    """Steps after which a message delayed ``d`` seconds is usable: ``ceil(d / dt)`` (agents.channel's rule)."""
    return max(0, math.ceil(d / dt - STEP_TOL))


def delay_resolution_warnings(network: NetworkConfig, algorithm: int, dt: float) -> list[str]:
    """One warning per fixed delay of the channel the algorithm reads that is not a whole number of steps.

    A message is usable from the first step at or after its delay, so such a delay acts
    as the next whole number of steps; the warning names the value the run uses. Drawn
    delays (uniform, normal, pareto) are rounded the same way, draw by draw, and are not
    warned about: their values are not whole steps by nature.
    """
    used = "sensing" if algorithm == 1 else "comm"
    tables = [(f"network.{used}.delay", network.channel(used))]
    tables += [(f"network.links[{n}].delay", o.model) for n, o in enumerate(network.overrides)
               if o.channel == used and "delay" in o.keys]  # fmt: skip
    out: list[str] = []
    for where, model in tables:
        d = model.delay
        values = [d.value] if d.kind == "constant" else list(d.samples) if d.kind == "empirical" else []
        off = [v for v in values if abs(v / dt - round(v / dt)) > STEP_TOL]
        if not off:
            continue
        v = off[0]
        k = delay_steps(v, dt)
        used_s = f"{k * dt:.6g} s ({k} steps)"
        if d.kind == "constant":
            out.append(
                f"{where}.value: {v:g} s is not a whole number of steps of run.dt = {dt:g} s; a message is usable "
                f"from the first step at or after its delay, so the run uses {used_s}"
            )
        else:
            out.append(
                f"{where}.samples: {len(off)} of {len(values)} delays are not whole steps of run.dt = {dt:g} s; "
                f"each acts as the next whole step (e.g. {v:g} s as {used_s})"
            )
    return out


def _run(tab: Mapping[str, Any]) -> RunConfig:
    check_keys(tab, _RUN_KEYS, "run")
    d = RunConfig()
    T = as_number(tab.get("T", d.T), "run.T")
    dt = as_number(tab.get("dt", d.dt), "run.dt")
    if not T > 0:
        raise ScenarioError(f"run.T: must be > 0, got {T!r}")
    if not dt > 0:
        raise ScenarioError(f"run.dt: must be > 0, got {dt!r}")
    if dt > T:
        raise ScenarioError(f"run.dt: {dt!r} is longer than run.T = {T!r}")
    tail = as_number(tab.get("tail_from", min(d.tail_from, 0.6 * T)), "run.tail_from")
    if not 0 <= tail <= T:
        raise ScenarioError(f"run.tail_from: must lie in [0, T] = [0, {T!r}], got {tail!r}")
    seed = as_int(tab.get("seed", d.seed), "run.seed")
    if not 0 <= seed < 2**63:
        raise ScenarioError(f"run.seed: must lie in [0, 2^63), got {seed}")
    sample_dt = as_number(tab.get("sample_dt", max(d.sample_dt, dt) if T >= 1 else dt), "run.sample_dt")
    if not sample_dt >= dt:
        raise ScenarioError(f"run.sample_dt: must be >= run.dt = {dt!r}, got {sample_dt!r}")
    mode = as_choice(tab.get("mode", d.mode), "run.mode", TIME_MODES)
    timeout = as_number(tab.get("timeout_s", d.timeout_s), "run.timeout_s")
    if not timeout > 0:
        raise ScenarioError(f"run.timeout_s: must be > 0, got {timeout!r}")
    tel = as_int(tab.get("telemetry_every", d.telemetry_every), "run.telemetry_every")
    if tel < 1:
        raise ScenarioError(f"run.telemetry_every: must be >= 1 step, got {tel}")
    miss = as_number(tab.get("max_miss_fraction", d.max_miss_fraction), "run.max_miss_fraction")
    if not 0 <= miss <= 1:
        raise ScenarioError(f"run.max_miss_fraction: must lie in [0, 1], got {miss!r}")
    loss = as_choice(tab.get("on_agent_loss", d.on_agent_loss), "run.on_agent_loss", ON_AGENT_LOSS)
    converge = tab.get("converge", d.converge)
    if not isinstance(converge, bool):
        raise ScenarioError(f"run.converge: expected true or false, got {converge!r}")
    tol = as_number(tab.get("converge_tolerance", d.converge_tolerance), "run.converge_tolerance")
    if not 0 < tol < 1:
        raise ScenarioError(f"run.converge_tolerance: a relative change in (0, 1), e.g. 0.05, got {tol!r}")
    control = None
    if "control_period_s" in tab:
        control = float(whole_steps(tab["control_period_s"], dt, "run.control_period_s")) * dt
    return RunConfig(T, dt, tail, seed, sample_dt, mode, timeout, tel, miss, loss, converge, tol, control)


def _agent(a: Any, n: int, gains: Gains, dt: float, control_period_s: float | None = None) -> dict[str, Any]:
    if not isinstance(a, dict):
        raise ScenarioError(f"agents[{n}]: expected a table, got {type(a).__name__}")
    if "id" not in a:
        raise ScenarioError(f"agents[{n}].id: missing; every agent needs an integer id")
    aid = as_int(a["id"], f"agents[{n}].id")
    where = agent_where(a, n)
    check_keys(a, _AGENT_KEYS, where)
    kind = as_choice(a.get("kind"), f"{where}.kind", KINDS)
    if "x0" not in a:
        raise ScenarioError(f"{where}.x0: missing; give the initial position, e.g. x0 = [0.0, 0.0]")
    x0 = as_vector(a["x0"], f"{where}.x0")
    v0 = as_vector(a.get("v0", [0.0] * len(x0)), f"{where}.v0")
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
        theta_hat0 = as_vector(a.get("theta_hat0", [0.0] * plant.n_theta), f"{where}.theta_hat0")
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
    own = {k: as_number(a[k], f"{where}.{k}") for k in ("beta", "eta") if k in a}
    return {
        "id": aid,
        "kind": kind,
        "x0": x0,
        "v0": v0,
        "plant": plant,
        "theta_hat0": theta_hat0,
        "reference": ref,
        "gains": replace(gains, **own),
        **_timing(a, where, dt, control_period_s),
    }


def _timing(a: Mapping[str, Any], where: str, dt: float, control_period_s: float | None = None) -> dict[str, Any]:
    """An agent's ``period``, ``offset``, ``clock_skew`` and ``jitter``, defaults where not given.

    ``period_s`` and ``offset_s`` give the first two in seconds; each must be a whole
    number of steps of ``run.dt`` (so a finer step keeps the controller's rate). An
    agent that gives neither ``period`` nor ``period_s`` takes ``run.control_period_s``
    when the run gives one. ``period_in_s`` says whether the period is a duration (kept
    in seconds when the step is refined) or a count of steps.
    """
    out = dict(_TIMING_DEFAULTS)
    out["period_in_s"] = False
    for key in ("period", "offset"):
        if f"{key}_s" not in a:
            continue
        if key in a:
            raise ScenarioError(f"{where}.{key}_s: {where}.{key} is given too; give the {key} in steps or in seconds")
        out[key] = whole_steps(a[f"{key}_s"], dt, f"{where}.{key}_s", least=1 if key == "period" else 0)
        out["period_in_s"] |= key == "period"
    if "period" in a:
        out["period"] = as_int(a["period"], f"{where}.period")
        if out["period"] < 1:
            raise ScenarioError(f"{where}.period: must be >= 1 step, got {out['period']}")
    if "offset" in a:
        out["offset"] = as_int(a["offset"], f"{where}.offset")
        if out["offset"] < 0:
            raise ScenarioError(f"{where}.offset: must be >= 0 steps, got {out['offset']}")
    if control_period_s is not None and "period" not in a and "period_s" not in a:
        out["period"] = whole_steps(control_period_s, dt, "run.control_period_s")
        out["period_in_s"] = True
    if "clock_skew" in a:
        out["clock_skew"] = as_number(a["clock_skew"], f"{where}.clock_skew")
        if not out["clock_skew"] > -1:
            raise ScenarioError(
                f"{where}.clock_skew: must be > -1 (the clock runs at 1 + clock_skew times real time), "
                f"got {out['clock_skew']!r}"
            )
    if "jitter" in a:
        out["jitter"] = as_number(a["jitter"], f"{where}.jitter")
        if not out["jitter"] >= 0:
            raise ScenarioError(f"{where}.jitter: must be >= 0 seconds, got {out['jitter']!r}")
    return out


def _plant(p: Any, where: str) -> PointMass | TwoLinkArm:
    if not isinstance(p, dict):
        raise ScenarioError(f'{where}: expected a table like {{ model = "point-mass", m = 1.0, c = 0.5 }}')
    model = as_choice(p.get("model"), f"{where}.model", EL_MODELS)
    if model == "point-mass":
        check_keys(p, _POINT_MASS_KEYS, where)
        m = as_number(p.get("m", 1.0), f"{where}.m")
        c = as_number(p.get("c", 0.0), f"{where}.c")
        if not m > 0:
            raise ScenarioError(f"{where}.m: a mass must be > 0, got {m!r}")
        return PointMass(m=m, c=c)
    check_keys(p, _ARM_KEYS, where)
    vals = {k: as_number(p[k], f"{where}.{k}") for k in _ARM_KEYS[1:] if k in p}
    for k in ("m1", "m2", "l1"):
        if k in vals and not vals[k] > 0:
            raise ScenarioError(f"{where}.{k}: must be > 0, got {vals[k]!r}")
    return TwoLinkArm(**vals)


REF_LIMIT = 1e12  # |value| of any reference number: r, vr = a w and ar = a w^2 then stay far from overflow


def _reference(r: Any, where: str) -> Reference:
    if not isinstance(r, dict):
        raise ScenarioError(f'{where}: expected a table like {{ kind = "constant", value = [0.0, 0.0] }}')
    kind = as_choice(r.get("kind"), f"{where}.kind", REF_KINDS)
    check_keys(r, _REF_KEYS[kind], where)
    _check_magnitudes(r, where)
    try:
        if kind == "constant":
            return constant(as_vector(need_key(r, "value", where), f"{where}.value"))
        if kind == "sinusoid":
            amp = as_vector(need_key(r, "amplitude", where), f"{where}.amplitude")
            opt = {k: as_vector(r[k], f"{where}.{k}") for k in ("phase", "offset") if k in r}
            return sinusoid(amp, as_vector(need_key(r, "omega", where), f"{where}.omega"), **opt)
        if kind == "sum-of-sinusoids":
            terms = need_key(r, "terms", where)
            if not isinstance(terms, list) or not terms:
                raise ScenarioError(f"{where}.terms: expected a non-empty list of {{ amplitude, omega, phase }} tables")
            clean = []
            for k, term in enumerate(terms):
                tw = f"{where}.terms[{k}]"
                if not isinstance(term, dict):
                    raise ScenarioError(f"{tw}: expected a table with amplitude, omega and phase")
                check_keys(term, ("amplitude", "omega", "phase"), tw)
                fields = ("amplitude", "omega") + (("phase",) if "phase" in term else ())
                clean.append({f: as_vector(need_key(term, f, tw), f"{tw}.{f}") for f in fields})
            off = as_vector(r["offset"], f"{where}.offset") if "offset" in r else None
            return sum_of_sinusoids(clean, off)
        off = as_vector(r["offset"], f"{where}.offset") if "offset" in r else None
        return ramp(as_vector(need_key(r, "slope", where), f"{where}.slope"), off)
    except ValueError as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(f"{where}: {exc}; all components of a reference share one dimension") from None


def _check_magnitudes(val: Any, where: str) -> None:
    """Every number in a reference table is at most :data:`REF_LIMIT` in magnitude."""
    if isinstance(val, dict):
        for k, v in val.items():
            _check_magnitudes(v, f"{where}.{k}")
    elif isinstance(val, list):
        for n, v in enumerate(val):
            _check_magnitudes(v, f"{where}[{n}]")
    elif isinstance(val, int | float) and not isinstance(val, bool) and math.isfinite(val) and abs(val) > REF_LIMIT:
        raise ScenarioError(f"{where}: {val!r} is too large; reference numbers must be at most {REF_LIMIT:g} in size")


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
