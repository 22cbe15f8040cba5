"""The ``[[agents]]`` entries: each agent's kind, state, plant, reference and timing, validated.

:func:`parse_agents` returns one mapping of fields per agent (the scenario resolves
them into :class:`agents.model.spec.AgentSpec` once the graph and the network are known);
:func:`reference_bounds` samples the references for the theorems' conditions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import MISSING, fields, replace
from typing import Any

import numpy as np

from agents.model.controllers import filter_gain
from agents.model.plants import EL_MODELS, KINDS, PointMass, TwoLinkArm
from agents.model.references import KINDS as REF_KINDS
from agents.model.references import Reference, bank_of, constant, evaluate_bank, ramp, sinusoid, sum_of_sinusoids
from agents.model.spec import AgentSpec, Gains
from sim.scenario.fields import (
    ScenarioError,
    as_choice,
    as_int,
    as_number,
    as_vector,
    check_keys,
    need_key,
    whole_steps,
)

# An agent's timing keys are AgentSpec's defaulted fields, bar the links the scenario resolves for it.
TIMING_DEFAULTS: dict[str, Any] = {
    f.name: f.default for f in fields(AgentSpec) if f.default is not MISSING and f.name != "incoming"
}
"""An agent's timing key -> the value it takes when the entry does not give it (AgentSpec's default)."""
TIMING_KEYS = tuple(TIMING_DEFAULTS)
"""An agent's timing keys in steps: ``period``, ``offset``, ``clock_skew``, ``jitter``."""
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


def agent_where(a: Any, n: int) -> str:
    """How an error names the agent at list position ``n``: by its id, as ``--set agents.<id>...`` does.

    ``agents.5`` for the entry with ``id = 5``; ``agents[4]`` (its place in the file) only
    while it has no usable id.
    """
    aid = a.get("id") if isinstance(a, dict) else None
    if isinstance(aid, int) and not isinstance(aid, bool):
        return f"agents.{aid}"
    return f"agents[{n}]"


def parse_agents(
    agents_raw: Any, gains: Gains, dt: float, control_period_s: float | None = None
) -> list[dict[str, Any]]:
    """The ``[[agents]]`` list validated: one mapping of resolved fields per agent, in file order.

    Parameters
    ----------
    agents_raw : Any
        The raw ``agents`` value.
    gains : Gains
        The algorithm's gains; an agent's own ``beta`` and ``eta`` replace theirs.
    dt : float
        ``run.dt``, the step that ``period_s`` and ``offset_s`` are whole multiples of.
    control_period_s : float or None
        ``run.control_period_s``: the period of an agent that gives none.

    Raises
    ------
    ScenarioError
        On a bad entry, a duplicate id, dimensions that differ or two-link arms of different gravity.
    """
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
    out = dict(TIMING_DEFAULTS)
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


def reference_bounds(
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
