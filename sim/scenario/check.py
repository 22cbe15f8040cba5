"""``hetdat check SCENARIO [--set ...] [--json]``: validate a scenario and print it resolved, without running it.

It parses and validates the file exactly as ``hetdat sim`` and ``hetdat run`` do
(:func:`sim.scenario.model.load`), so a scenario that passes here gets past the
parser there; and prints what the run would use: the run's timing, the algorithm
with the boundary-layer width chosen (and whether it was chosen automatically),
the graph, every agent by id with its kind, plant, reference, gains that differ
from the algorithm's and its neighbours, the network's impairments, the memory an
in-process run would need, and every warning. Bad input is the parser's one-line
error and exit code 2 (:func:`sim.cli.main`).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import fields, is_dataclass
from typing import Any

from agents.channel.models import ChannelModel
from agents.model.spec import AgentSpec, Gains
from sim.scenario import budget, capacity
from sim.scenario.model import Scenario, load
from sim.scenario.runconfig import AUTO_PLAN

# The gains each algorithm reads (the rest are printed only when an agent sets them).
_ALGORITHM_GAINS = {1: ("beta", "alpha"), 2: ("eta", "kappa", "gamma", "mu", "alpha")}


def check_command(args: argparse.Namespace) -> int:
    """``hetdat check``: load ``args.scenario`` with ``args.overrides`` and print it resolved (text or JSON)."""
    scn = load(args.scenario, args.overrides)
    doc = resolved(scn)
    if getattr(args, "json", False):
        print(json.dumps(doc, indent=2))
    else:
        print(render(doc, args.scenario, args.overrides))
    return 0


def resolved(scn: Scenario) -> dict[str, Any]:
    """The scenario as a run would use it: a JSON-ready dictionary (the ``--json`` output).

    Keys: ``name``, ``run`` (``T``, ``dt``, ``steps``, ``tail_from``, ``sample_dt``, ``seed``,
    ``mode``), ``algorithm`` (``id``, ``mode``, ``sign``, ``eps``, ``eps_auto``, ``coupling``,
    ``gains``), ``graph`` (``agents``, ``edges``, ``max_degree``), ``agents`` (one per agent in file
    order: ``id``, ``kind``, ``dim``, ``neighbours``, ``x0``, ``plant``, ``reference``, ``gains``
    (those that differ from the algorithm's), ``period``, ``offset``), ``network`` (``sensing``,
    ``comm``: the keys that are not ideal; ``links``: each override), ``memory`` (an in-process
    run's estimate, bytes), ``warnings`` and ``adaptation`` (the Euler-Lagrange agents' law and
    sigma; None without one).
    """
    opts = scn.options
    base = _common_gains(scn)
    used = _ALGORITHM_GAINS[scn.algorithm]
    degree = {a.id: len(a.neighbours) for a in scn.agents}
    return {
        "name": scn.name,
        "run": {
            "T": scn.run.T,
            "dt": scn.run.dt,
            "steps": scn.run.n_steps,
            "tail_from": scn.run.tail_from,
            "sample_dt": scn.run.sample_dt,
            "seed": scn.run.seed,
            "mode": scn.run.mode,
            "dt_auto": scn.run.dt_auto,
        },
        "algorithm": {
            "id": scn.algorithm,
            "mode": scn.mode,
            "sign": opts.sign,
            "eps": opts.eps if opts.sign == "sat" else None,
            "eps_auto": bool(opts.eps_auto),
            "coupling": opts.coupling if scn.algorithm == 2 else None,
            "gains": {k: getattr(base, k) for k in used},
        },
        "graph": {
            "agents": len(scn.agents),
            "edges": [list(e) for e in scn.edges],
            "max_degree": max(degree.values(), default=0),
        },
        "agents": [_agent(a, base) for a in scn.agents],
        "network": {
            "sensing": _not_ideal(scn.network.sensing),
            "comm": _not_ideal(scn.network.comm),
            "links": [
                {"channel": o.channel, "from": o.src, "to": o.dst, **_not_ideal(o.model, only=o.keys)}
                for o in scn.network.overrides
            ],
        },
        "memory": budget.estimate(scn, mode="sim").total,
        "realtime_admission": realtime_admission(scn),
        "warnings": list(scn.warnings),
        # The integration step, the controllers' periods and the width kept apart (docs/ALGORITHMS.md).
        "time_model": {
            "dt": scn.run.dt,
            "control_period_s": sorted({a.period * scn.run.dt for a in scn.agents}),
            "eps": opts.eps if opts.sign == "sat" else None,
            "eps_rule": scn.eps_rule or None,
            "dt_k_over_eps": scn.run.dt * scn.stiffest_gain / opts.eps
            if opts.sign == "sat" and scn.stiffest_gain > 0
            else None,
        },
        "accuracy": list(scn.accuracy),
        "adaptation": _adaptation(scn),
    }


def realtime_admission(scn: Scenario) -> dict[str, Any] | None:
    """A realtime run's admission from the capacity cache only (never measured here); None in lockstep.

    Keys: ``rate_hz``, ``estimate_hz`` (None: not measured), ``source``, ``fits``, ``agents``,
    ``links`` (:mod:`sim.scenario.capacity`; ``hetdat run`` refuses what does not fit).
    """
    if scn.run.mode != "realtime":
        return None
    n, m = len(scn.agents), sum(len(a.neighbours) for a in scn.agents)
    est, _ = capacity.cached_estimate(n, m)
    rate = 1.0 / scn.run.dt
    return {"rate_hz": rate, "estimate_hz": est.hz, "source": est.source, "fits": capacity.fits(rate, est.hz),
            "agents": n, "links": m}  # fmt: skip


def admission_line(adm: dict[str, Any]) -> str:
    """The one line of ``hetdat check`` on a realtime run's admission."""
    rate, est = adm["rate_hz"], adm["estimate_hz"]
    if est is None:
        return (
            f"  realtime admission: {rate:.4g} Hz, no measured capacity ({adm['source']}): the first realtime "
            "hetdat run will calibrate it (about 20 s), or hetdat bench load will measure it"
        )
    verdict = "fits" if adm["fits"] else "would be refused (--force runs it anyway)"
    return (
        f"  realtime admission: {rate:.4g} Hz {verdict}: this machine holds about {est:.4g} Hz "
        f"(run.dt >= {1.0 / est:.3g} s) for {adm['agents']} agents and {adm['links']} links, from {adm['source']}"
    )


def _adaptation(scn: Scenario) -> dict[str, Any] | None:
    """The Euler-Lagrange agents' adaptation law (``law``, ``sigma`` or None); None when the team has none."""
    if not any(a.kind == "euler-lagrange" for a in scn.agents):
        return None
    opts = scn.options
    return {"law": opts.adaptation, "sigma": opts.sigma if opts.adaptation == "sigma" else None}


def render(doc: dict[str, Any], path: str, overrides: list[str]) -> str:
    """The text of ``hetdat check``: the resolved scenario, one block per part, warnings last."""
    run, alg, graph = doc["run"], doc["algorithm"], doc["graph"]
    sets = "".join(f" --set {o}" for o in overrides)
    lines = [f"{doc['name']}: {path}{sets} is valid (nothing was run)"]
    dt = '"auto"' if run.get("dt_auto") else f"{run['dt']:g} s ({run['steps']} steps)"
    lines.append(
        f"  run: T = {run['T']:g} s, dt = {dt}, tail t >= {run['tail_from']:g} s, "
        f"samples every {run['sample_dt']:g} s, seed {run['seed']}, {run['mode']} when networked"
    )
    if run.get("dt_auto"):
        lines.append(f"  {AUTO_PLAN}")
    if alg["sign"] == "sat":
        rule = (doc.get("time_model") or {}).get("eps_rule") or ""
        how = f"chosen automatically: {rule.removeprefix('auto: ')}" if alg["eps_auto"] else "as given"
        sign = f"sat, eps = {alg['eps']:.4g} ({how})"
    else:
        sign = "sgn (the exact sign, as printed)"
    coupling = f", coupling {alg['coupling']}" if alg["coupling"] else ""
    gains = ", ".join(f"{k} = {v:g}" for k, v in alg["gains"].items())
    lines.append(f"  algorithm {alg['id']}, mode {alg['mode']}: sign {sign}{coupling}; {gains}")
    adapt = doc.get("adaptation")
    if adapt is not None:
        law = (
            f"sigma-modification, sigma = {adapt['sigma']:g} 1/s (Ioannou & Sun 1996, 8.5.2)"
            if adapt["law"] == "sigma"
            else "gradient (as printed)"
        )
        lines.append(f"  adaptation of the Euler-Lagrange agents: {law}")
    edges = ", ".join(f"{a}-{b}" for a, b in graph["edges"])
    n_edges = len(graph["edges"])
    lines.append(f"  graph: {graph['agents']} agents, {n_edges} edges (max degree {graph['max_degree']}): {edges}")
    lines.append("  agents:")
    width = max(len(str(a["id"])) for a in doc["agents"])
    for a in doc["agents"]:
        extra = "".join(f", {k} = {v:g}" for k, v in a["gains"].items())
        timing = f", period {a['period']} offset {a['offset']}" if a["period"] != 1 or a["offset"] else ""
        plant = f" {a['plant']['model']}" if a["plant"] else ""
        nbrs = ", ".join(map(str, a["neighbours"]))
        lines.append(
            f"    {a['id']:>{width}}  {a['kind']}{plant}, x0 {_vec(a['x0'])}, reference {a['reference']}"
            f"{extra}{timing}; neighbours {nbrs}"
        )
    net = doc["network"]
    if not (net["sensing"] or net["comm"] or net["links"]):
        lines.append("  network: ideal (every message at once, intact)")
    else:
        for ch in ("sensing", "comm"):
            lines.append(f"  network.{ch}: {_keys(net[ch]) if net[ch] else 'ideal'}")
        for o in net["links"]:
            rest = {k: v for k, v in o.items() if k not in ("channel", "from", "to")}
            lines.append(f"  link {o['from']} -> {o['to']} ({o['channel']}): {_keys(rest) if rest else 'ideal'}")
    lines.append(f"  memory: about {budget.human(doc['memory'])} for an in-process run")
    if doc.get("realtime_admission") is not None:
        lines.append(admission_line(doc["realtime_admission"]))
    if doc["warnings"]:
        lines.append(f"  warnings ({len(doc['warnings'])}):")
        lines += [f"    - {w}" for w in doc["warnings"]]
    else:
        lines.append("  warnings: none")
    acc = doc.get("accuracy") or []
    if acc:
        lines.append(f"  accuracy ({len(acc)}):")
        lines += [f"    - {w}" for w in acc]
    return "\n".join(lines)


def _common_gains(scn: Scenario) -> Gains:
    """The algorithm's gains: those of most agents (an agent's own ``beta`` or ``eta`` is shown beside it)."""
    counts: dict[Gains, int] = {}
    for a in scn.agents:
        counts[a.gains] = counts.get(a.gains, 0) + 1
    return max(counts, key=lambda g: counts[g])


def _agent(a: AgentSpec, base: Gains) -> dict[str, Any]:
    ref = a.reference
    return {
        "id": a.id,
        "kind": a.kind,
        "dim": a.dim,
        "neighbours": list(a.neighbours),
        "x0": list(a.x0),
        "plant": None if a.plant is None else {"model": _plant_model(a.plant), **_plain(a.plant)},
        "reference": ref.kind,
        "gains": {k: v for k, v in _plain(a.gains).items() if v != getattr(base, k)},
        "period": a.period,
        "offset": a.offset,
    }


def _plant_model(plant: Any) -> str:
    name = type(plant).__name__
    return {"PointMass": "point-mass", "TwoLinkArm": "two-link-arm"}.get(name, name)


def _plain(obj: Any) -> dict[str, Any]:
    """A dataclass's fields as JSON-ready values (infinities as strings)."""
    out: dict[str, Any] = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = _jsonable(v)
    return out


def _jsonable(v: Any) -> Any:
    if is_dataclass(v) and not isinstance(v, type):
        return _plain(v)
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    return v


def _not_ideal(model: ChannelModel, only: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The keys of a channel model that differ from an ideal link's (or, for a link override, the keys it gave)."""
    ideal = ChannelModel()
    out: dict[str, Any] = {}
    for f in fields(ChannelModel):
        if f.name == "noise_tau":
            continue  # the noise table's tau_s
        v = getattr(model, f.name)
        key = "noise" if f.name == "noise_std" else f.name  # as the file spells it
        if (only is not None and key in only) or (only is None and v != getattr(ideal, f.name)):
            # noise is a table in the file ({ std = ... }), numbers in the model
            out[key] = _noise_table(model) if key == "noise" else _changed(v, getattr(ideal, f.name))
    return out


def _noise_table(model: ChannelModel) -> dict[str, Any]:
    """The noise table as the file gives it: ``{ std }``, or ``{ kind = "ou", std, tau_s }``."""
    if model.noise_tau > 0:
        return {"kind": "ou", "std": model.noise_std, "tau_s": model.noise_tau}
    return {"std": model.noise_std}


def _changed(v: Any, default: Any) -> Any:
    """A delay or loss table as its kind and the parameters that differ from the default's."""
    if is_dataclass(v) and not isinstance(v, type):
        return {f.name: _jsonable(getattr(v, f.name)) for f in fields(v)
                if f.name == "kind" or getattr(v, f.name) != getattr(default, f.name)}  # fmt: skip
    return _jsonable(v)


def _keys(d: dict[str, Any]) -> str:
    parts = []
    for k, v in d.items():
        if isinstance(v, dict):
            inner = ", ".join(f"{ik} = {iv}" for ik, iv in v.items())
            parts.append(f"{k} {{{inner}}}")
        else:
            parts.append(f"{k} = {v}")
    return "; ".join(parts)


def _vec(v: list[float]) -> str:
    return "[" + ", ".join(f"{x:g}" for x in v) + "]"
