"""The scenario file: parse, override, validate, resolve.

A scenario is a TOML file naming the run, the algorithm and its options, the
graph, one entry per agent (see ``examples/paper.toml``) and, optionally, the
impairments of the network (``examples/impaired.toml``). It is parsed once:
:func:`load` returns a :class:`Scenario` whose agents are fully resolved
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

Each table has its own module (:mod:`sim.scenario.runconfig`, :mod:`sim.scenario.algorithm`,
:mod:`sim.scenario.agents`, :mod:`sim.scenario.graph`, :mod:`sim.scenario.network`), the raw
file and ``--set`` theirs (:mod:`sim.scenario.overrides`) and the warnings theirs
(:mod:`sim.scenario.warnings`); this one puts them together into a :class:`Scenario`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from agents.channel.models import Link
from agents.model.spec import AgentSpec, Options
from sim.scenario.agents import TIMING_KEYS, parse_agents
from sim.scenario.algorithm import given_rule, layer_warnings, parse_algorithm, resolve_options
from sim.scenario.fields import ScenarioError, check_keys, sub_table
from sim.scenario.graph import neighbours_of, parse_graph
from sim.scenario.network import NetworkConfig, parse_network
from sim.scenario.overrides import read_raw
from sim.scenario.runconfig import RunConfig, parse_run
from sim.scenario.warnings import (
    accuracy_warnings,
    delay_resolution_warnings,
    network_warnings,
    per_step_impairment_warnings,
    theorem_warnings,
)

_TOP_KEYS = ("name", "run", "algorithm", "graph", "agents", "network", "sweep")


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
        Loops the step does not resolve (:func:`sim.scenario.warnings.accuracy_warnings`), kept apart from
        ``warnings``: they are about the integration, not about the scenario.
    period_in_s : frozenset of int
        The agents whose control period was given in seconds (``period_s`` or
        ``run.control_period_s``): a refined step keeps its duration even when it is one step.
    layer_s : float or None
        The boundary layer's time constant ``eps / k`` in seconds that ``eps = "auto"`` kept
        (``algorithm.layer_s``); None when the width was given or the switch is ``sgn``.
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
    layer_s: float | None = None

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
    run = parse_run(sub_table(raw, "run"))
    alg = parse_algorithm(sub_table(raw, "algorithm"))
    specs = parse_agents(raw.get("agents"), alg.gains, run.dt, run.control_period_s)
    ids = [s["id"] for s in specs]
    edges = parse_graph(sub_table(raw, "graph"), ids, run.seed)
    nbrs = neighbours_of(ids, edges)
    network = parse_network(sub_table(raw, "network"), nbrs, Path(base_dir) if base_dir is not None else Path(), run.dt)
    stiffest, warnings = theorem_warnings(alg, run, specs, nbrs)
    warnings += layer_warnings(alg)
    warnings += network_warnings(network, alg.id, run, specs)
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
    options, eps_rule = resolve_options(alg, run, stiffest, max_period)
    accuracy = accuracy_warnings(options, stiffest, run.dt, max_period, specs, alg.id)
    agents = _resolve(specs, nbrs, alg.id, options, network, run.seed)
    period_in_s = frozenset(sp["id"] for sp in specs if sp["period_in_s"])
    accuracy += per_step_impairment_warnings(network, alg.id, [lk for a in agents for lk in a.links()], period_in_s)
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
        period_in_s=period_in_s,
        layer_s=alg.layer_s if options.eps_auto else None,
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
    same = opts.eps == scn.options.eps and opts.sign == scn.options.sign
    rule = scn.eps_rule if same else given_rule(opts)
    layer = scn.layer_s if same and opts.eps_auto else None  # a width set in code is not the layer's
    return replace(scn, options=opts, agents=agents, mode="custom", eps_rule=rule, layer_s=layer)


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
