"""Convergence in the step: a run redone at dt / 2 and dt / 4 with every duration kept in seconds.

A finding belongs to the algorithm, not to forward Euler, when it does not move as
the integration step shrinks. :func:`rescale` makes the same scenario at a finer
step: ``run.dt`` divided by a whole factor and every field counted in steps (an
agent's ``period`` and ``offset``, a sensing channel's ``every``, ``run.telemetry_every``)
multiplied by it, so control periods, sensing holds and delays keep their durations
in seconds and the boundary-layer width (a property of the algorithm) stays. A
``period`` or ``every`` of 1 given in steps means "at every step" (a controller or a
sensor of the continuous-time model, no hold) and stays 1: a 2-step hold at 1e-3 is a
4-step hold at 5e-4, no hold stays no hold. Given in seconds (``period_s``, ``every_s``,
``run.control_period_s``) it is a duration even when it is one step, and is kept.
:func:`convergence` runs the finer steps and writes the ``convergence`` block of
``summary.json``: a run is converged when every tail metric moves by at most
:data:`TOLERANCE` (relative) from each step to the next finer one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from agents.channel.models import ChannelModel, Link
from agents.channel.table import message_steps
from sim.engine.batch import Result, simulate
from sim.results.intervals import difference_ci, mean_ci
from sim.results.metrics import run_metrics
from sim.scenario import budget
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario
from sim.scenario.warnings import accuracy_warnings, delay_resolution_warnings, per_step_impairment_warnings

TOLERANCE = 0.05
"""Largest relative change of a tail metric between a step and the next finer one, for a converged run."""

ATOL_FRACTION = 1e-4
"""Changes are relative to ``max(|finer value|, ATOL_FRACTION x max |r_avg|)``, so a metric near zero
(the edge-wise filter's mean error, about 1e-5) is judged against the reference's scale, not against itself."""

FACTORS = (1, 2, 4)
"""The steps compared: ``dt / f`` for each factor ``f``."""

TAIL_METRICS = ("tracking_error_max_tail", "tracking_error_rms_tail", "mean_error_max_tail", "consensus_error_max_tail")
"""The metrics judged (the settling time is reported by each run, not judged: it is a threshold crossing)."""


def scale_count(n: int, f: int, in_seconds: bool = False) -> int:
    """A count of steps at a step ``f`` times finer.

    1 ("every step", the continuous-time model) stays 1 unless the count was given in
    seconds (``period_s``, ``every_s``, ``run.control_period_s``): then it is a duration,
    and a one-step hold at dt is an ``f``-step hold at dt / f.
    """
    return n * f if in_seconds or n != 1 else 1


def _model(m: ChannelModel, f: int, in_seconds: bool) -> ChannelModel:
    return replace(m, every=scale_count(m.every, f, in_seconds))


def rescale(scn: Scenario, factor: int) -> Scenario:
    """``scn`` at the step ``run.dt / factor``, every step-counted field multiplied so its duration stays.

    Parameters
    ----------
    scn : Scenario
    factor : int
        A whole number >= 1: then every duration that was a whole number of steps stays one.

    Raises
    ------
    ValueError
        When ``factor`` is not a whole number >= 1.
    """
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
        raise ValueError(f"factor: a whole number >= 1 keeps every step-counted duration whole, got {factor!r}")
    if factor == 1:
        return scn
    f = factor
    dt = scn.run.dt / f
    run = replace(scn.run, dt=dt, telemetry_every=scn.run.telemetry_every * f)
    net = scn.network
    network = replace(
        net,
        sensing=_model(net.sensing, f, "sensing" in net.every_in_s),
        comm=_model(net.comm, f, "comm" in net.every_in_s),
        overrides=tuple(
            replace(o, model=_model(o.model, f, net.every_is_duration(o.channel, o.src, o.dst))) for o in net.overrides
        ),
    )
    held = scn.period_in_s

    def link(lk: Link) -> Link:
        period = scale_count(lk.src_period, f, lk.src in held)
        model = _model(lk.model, f, net.every_is_duration(lk.channel, lk.src, lk.dst))
        return replace(lk, model=model, src_period=period, src_offset=lk.src_offset * f)

    agents = tuple(
        replace(
            a,
            period=scale_count(a.period, f, a.id in held),
            offset=a.offset * f,
            incoming=tuple(link(lk) for lk in a.incoming),
        )
        for a in scn.agents
    )
    old_delay = set(delay_resolution_warnings(net, scn.algorithm, scn.run.dt))
    warnings = [w for w in scn.warnings if w not in old_delay]
    warnings += delay_resolution_warnings(network, scn.algorithm, dt)
    specs = [{"id": a.id, "plant": a.plant, "theta_hat0": a.theta_hat0, "gains": a.gains, "period": a.period}
             for a in agents]  # fmt: skip
    max_period = max(a.period for a in agents)
    accuracy = accuracy_warnings(scn.options, scn.stiffest_gain, dt, max_period, specs, scn.algorithm)
    accuracy += per_step_impairment_warnings(network, scn.algorithm, [lk for a in agents for lk in a.links()], held)
    return replace(scn, run=run, agents=agents, network=network, warnings=tuple(warnings), accuracy=tuple(accuracy))


def check_finest(scn: Scenario, batch: int = 1) -> None:
    """Refuse (ScenarioError) a scenario whose rerun at the finest step cannot fit or end, naming that step.

    As :func:`sim.scenario.budget.check` on :func:`rescale` ``(scn, max(FACTORS))``, for a batch
    of ``batch`` variants rerun at once.
    """
    finest = rescale(scn, max(FACTORS))
    try:
        budget.check(finest, batch=batch, mode="sim", figure=False)
    except ScenarioError as exc:
        raise ScenarioError(f"--converge: the rerun at dt / {max(FACTORS)} = {finest.run.dt:g} s: {exc}") from None


def step_notes(scn: Scenario, factors: Sequence[int] = FACTORS) -> list[str]:
    """What differs between the levels besides the step: delays that are whole steps at one level only.

    A delay that is not a whole number of steps acts as the next whole step, so at a
    coarse step it is longer than at a finer one: the runs then differ in delay too.
    Random impairments (loss, noise, drawn delays) are drawn per message, by its ordinal
    on its link: a link whose messages keep their times at every level (its sender's
    period and its interval given in seconds) draws the same realization at each; a
    link that carries a message every step carries more at a finer step, so there the
    levels compare different draws of the same distributions.
    """
    out = []
    coarse = delay_resolution_warnings(scn.network, scn.algorithm, scn.run.dt)
    if coarse:
        out.append(
            f"a delay is not a whole number of steps of dt = {scn.run.dt:g} s, so it acts longer there than at the "
            f"finer steps: the levels differ in delay as well as in dt ({coarse[0]})"
        )
    finest = scn.run.dt / max(factors)
    if delay_resolution_warnings(scn.network, scn.algorithm, finest):
        out.append(f"a delay is not a whole number of steps even at dt = {finest:g} s")
    if not same_realization(scn, factors):
        out.append(
            "random impairments are drawn per message, and a link that carries a message every step carries more "
            "at a finer step: the levels compare different draws (judge over repeats)"
        )
    return out


def random_links(scn: Scenario) -> list[Link]:
    """The links of ``scn`` that draw anything at random: loss, noise, a drawn delay or duplicates."""
    return [
        lk
        for lk in (() if scn.ideal_network else scn.links())
        if lk.model.loss.p > 0
        or lk.model.noise_std > 0
        or lk.model.delay.kind not in ("constant",)
        or lk.model.duplicate > 0
    ]


def same_realization(scn: Scenario, factors: Sequence[int] = FACTORS) -> bool:
    """Whether every level ``dt / f`` draws the same realization of the random impairments as ``dt``.

    True when nothing is random, or when each random link carries its messages at the same
    times at the finest level as at ``dt`` (the draws are keyed by a message's ordinal on its
    link, so the same messages get the same draws).
    """
    random = random_links(scn)
    return not random or _same_messages(scn, random, max(factors))


def _same_messages(scn: Scenario, links: Sequence[Link], factor: int) -> bool:
    """Whether each of ``links`` carries its messages at the same times at ``dt / factor`` as at ``dt``."""
    fine = {(lk.channel, lk.src, lk.dst): lk for lk in rescale(scn, factor).links()}
    for lk in links:
        f = fine[(lk.channel, lk.src, lk.dst)]
        first, spacing = message_steps(lk.src_period, lk.src_offset, lk.model.every)
        first_f, spacing_f = message_steps(f.src_period, f.src_offset, f.model.every)
        if (first_f, spacing_f) != ((first * factor if first >= 0 else -1), spacing * factor):
            return False
    return True


def metrics_of(scn: Scenario, res: Result) -> dict[str, Any]:
    """A single run's ``metrics`` block (as in ``summary.json``)."""
    m, _ = run_metrics(res.t, res.x, res.r, res.r_avg, scn.run.tail_from, bool(res.diverged), bool(res.complete))
    return m


def judge(
    dts: Sequence[float],
    metrics: Sequence[dict[str, Any]],
    scale: float,
    tolerance: float = TOLERANCE,
    notes: Sequence[str] = (),
) -> dict[str, Any]:
    """The ``convergence`` block from each level's ``metrics`` (coarsest first).

    Parameters
    ----------
    dts : sequence of float
        The steps, coarsest first.
    metrics : sequence of dict
        Each level's ``metrics`` block.
    scale : float
        The reference's scale (``max |r_avg|``), for the absolute floor of a relative change.
    tolerance : float
        The largest relative change allowed between consecutive levels.
    notes : sequence of str
        What else differs between the levels (:func:`step_notes`).
    """
    floor = ATOL_FRACTION * scale if math.isfinite(scale) and scale > 0 else ATOL_FRACTION
    values = {k: [m.get(k) for m in metrics] for k in TAIL_METRICS}
    diverged = [bool(m.get("diverged")) for m in metrics]
    changes: dict[str, list[float | None]] = {}
    for k, vals in values.items():
        row: list[float | None] = []
        for a, b in zip(vals[:-1], vals[1:], strict=True):
            ok = a is not None and b is not None and math.isfinite(a) and math.isfinite(b)
            row.append(abs(a - b) / max(abs(b), floor) if ok else None)  # type: ignore[operator, arg-type]
        changes[k] = row
    flat = [c for row in changes.values() for c in row]
    worst = None if any(c is None for c in flat) or not flat else max(flat)  # type: ignore[type-var]
    converged = not any(diverged) and worst is not None and worst <= tolerance
    return {
        "dt": list(dts),
        "metrics": values,
        "relative_change": changes,
        "worst_relative_change": worst,
        "tolerance": tolerance,
        "atol": floor,
        "diverged": diverged,
        "converged": bool(converged),
        "notes": list(notes),
    }


def convergence(
    scn: Scenario,
    first: dict[str, Any] | None = None,
    tolerance: float | None = None,
    factors: Sequence[int] = FACTORS,
    adaptive: bool = False,
    reseed: Callable[[int], Scenario] | None = None,
) -> dict[str, Any]:
    """Run ``scn`` at ``dt / f`` for each of ``factors`` and judge the tail metrics.

    Parameters
    ----------
    scn : Scenario
    first : dict, optional
        The ``metrics`` block of the run at ``factors[0] == 1`` when it was already done;
        it is reused instead of run again.
    tolerance : float, optional
        ``run.converge_tolerance`` when None.
    factors : sequence of int
        Whole numbers, ascending, the first 1.
    adaptive : bool
        Stop at the first finer level that agrees with the one before (``hetdat sim``'s default
        check: dt / 4 is run only where dt and dt / 2 disagree); otherwise every factor is run.
    reseed : callable, optional
        ``scn`` loaded at another ``run.seed`` (at the same dt). When the levels draw different
        realizations (:func:`same_realization`) every level is then run at ``run.check_seeds``
        seeds and judged on the seeds' means (:func:`judge_seeds`); without it they are judged
        run by run at the bare tolerance, and the notes say so.

    Returns
    -------
    dict
        :func:`judge`'s (or :func:`judge_seeds`'s) block over the levels run, with ``checked``
        (True), ``realization`` (``"same"`` or ``"different"``), ``worst_metric`` (the metric that
        moved most, None when none could be compared) and ``step_trend`` (per metric,
        :func:`step_trend` over the levels run, of the seeds' means where seeds were run).
    """
    tol = scn.run.converge_tolerance if tolerance is None else tolerance
    notes = step_notes(scn, factors)
    same = same_realization(scn, factors)
    over_seeds = not same and reseed is not None
    seeds = check_seeds(scn) if over_seeds else [scn.run.seed]
    if not same and reseed is None:
        # said, not hidden: a bare tolerance on two different realizations can pass or fail by chance
        notes.append(
            "the levels are judged at the bare tolerance, not against the seeds' interval (no other seed was "
            "given to this check): rerun with several run.seed values to see how far the seeds alone move the metrics"
        )
    bases = [scn] + [reseed(s) for s in seeds[1:]] if reseed is not None else [scn]  # type: ignore[misc]
    done: list[int] = []
    runs: list[list[dict[str, Any]]] = []  # per level, one metrics block per seed
    scale = math.nan

    def verdict(notes: Sequence[str] = ()) -> dict[str, Any]:
        dts = [scn.run.dt / g for g in done]
        if len(seeds) > 1:
            return judge_seeds(dts, runs, scale, tol, notes, seeds)
        return judge(dts, [level[0] for level in runs], scale, tol, notes)

    for f in factors:
        level: list[dict[str, Any]] = []
        for i, base in enumerate(bases):
            if f == 1 and i == 0 and first is not None:
                level.append(first)
                continue
            scaled = rescale(base, f)
            res = simulate(scaled)
            level.append(metrics_of(scaled, res))
            if i == 0:
                scale = float(np.nanmax(np.abs(res.r_avg))) if res.r_avg.size else math.nan
        done.append(f)
        runs.append(level)
        if adaptive and len(done) >= 2 and verdict()["converged"]:
            break
    block = verdict(notes)
    return {**block, "checked": True, "realization": "same" if same else "different", **trends(block)}


def check_seeds(scn: Scenario) -> list[int]:
    """The seeds a check over seeds runs: ``run.seed`` and the next ``run.check_seeds - 1`` (modulo 2^63)."""
    return [(scn.run.seed + i) % 2**63 for i in range(scn.run.check_seeds)]


SEEDS_RULE = (
    "each tail metric's mean over the seeds; converged when the change of the mean is within the tolerance "
    "(relative) or within the 95 % Student-t interval of the difference of the two means (pooled, the seeds' "
    "runs at two steps taken as independent; one seed has no interval: the tolerance alone)"
)
"""How :func:`judge_seeds` decides, as its block says it."""


def judge_seeds(
    dts: Sequence[float],
    runs: Sequence[Sequence[dict[str, Any]]],
    scale: float,
    tolerance: float = TOLERANCE,
    notes: Sequence[str] = (),
    seeds: Sequence[int] = (),
) -> dict[str, Any]:
    """The ``convergence`` block of levels that draw different realizations, each run at the same seeds.

    Parameters
    ----------
    dts : sequence of float
        The steps, coarsest first.
    runs : sequence of sequence of dict
        Per level, each seed's ``metrics`` block (the same seeds, in the same order, at every level).
    scale : float
        The reference's scale (``max |r_avg|``), for the absolute floor of a relative change.
    tolerance : float
        The largest relative change of a mean allowed between consecutive levels, unless the
        change lies within the seeds' interval.
    notes : sequence of str
        What else differs between the levels (:func:`step_notes`).
    seeds : sequence of int
        The seeds run, for the record.

    Returns
    -------
    dict
        As :func:`judge` (``metrics`` are the seeds' means, ``relative_change`` their changes),
        with ``seeds`` (how many), ``seed_values``, ``diverged_seeds`` (per level), ``rule``
        (:data:`SEEDS_RULE`) and ``by_seeds``: per metric, each level's ``values`` (per seed),
        ``means`` and ``half_widths`` (95 %), and per pair of levels the ``difference`` of the
        means, its ``difference_half_width`` and ``decided_by`` (``"tolerance"``, ``"interval"``,
        ``"neither"``, or None where a level has no value).
    """
    floor = ATOL_FRACTION * scale if math.isfinite(scale) and scale > 0 else ATOL_FRACTION
    diverged = [any(bool(m.get("diverged")) for m in level) for level in runs]
    by_seeds: dict[str, dict[str, Any]] = {}
    means: dict[str, list[float | None]] = {}
    changes: dict[str, list[float | None]] = {}
    for k in TAIL_METRICS:
        vals = [[_finite(m.get(k)) for m in level] for level in runs]
        stats = [mean_ci(v) for v in vals]
        pairs: list[tuple[float | None, float | None, float | None, str | None]] = []  # change, diff, half, rule
        for a, b in zip(vals[:-1], vals[1:], strict=True):
            if any(v is None for v in [*a, *b]):
                pairs.append((None, None, None, None))
                continue
            if min(len(a), len(b)) >= 2:
                d, h = difference_ci(a, b)  # type: ignore[arg-type]
            else:  # one seed has no spread: the tolerance alone decides
                d, h = float(np.mean(a)) - float(np.mean(b)), None  # type: ignore[arg-type]
            rel = abs(d) / max(abs(float(np.mean(b))), floor)  # type: ignore[arg-type]
            rule = "tolerance" if rel <= tolerance else "interval" if h is not None and abs(d) <= h else "neither"
            pairs.append((rel, d, h, rule))
        row = [p[0] for p in pairs]
        means[k], changes[k] = [m for m, _ in stats], row
        by_seeds[k] = {
            "values": vals,
            "means": means[k],
            "half_widths": [h for _, h in stats],
            "difference": [p[1] for p in pairs],
            "difference_half_width": [p[2] for p in pairs],
            "decided_by": [p[3] for p in pairs],
        }
    flat = [c for row in changes.values() for c in row]
    worst = None if any(c is None for c in flat) or not flat else max(flat)  # type: ignore[type-var]
    every = [d for v in by_seeds.values() for d in v["decided_by"]]
    converged = not any(diverged) and bool(every) and all(d in ("tolerance", "interval") for d in every)
    return {
        "dt": list(dts),
        "metrics": means,
        "relative_change": changes,
        "worst_relative_change": worst,
        "tolerance": tolerance,
        "atol": floor,
        "diverged": diverged,
        "converged": bool(converged),
        "notes": list(notes),
        "seeds": len(runs[0]) if runs else 0,
        "seed_values": list(seeds),
        "diverged_seeds": [[s for s, m in zip(seeds, level, strict=False) if m.get("diverged")] for level in runs],
        "rule": SEEDS_RULE,
        "by_seeds": by_seeds,
    }


def _finite(v: Any) -> float | None:
    """``v`` as a float, None when it is missing or not finite."""
    return float(v) if v is not None and math.isfinite(float(v)) else None


def trends(block: dict[str, Any]) -> dict[str, Any]:
    """The ``worst_metric`` and per-metric ``step_trend`` of a :func:`judge` block."""
    worst, most = None, -1.0
    for k, row in block["relative_change"].items():
        for c in row:
            if c is not None and c > most:
                worst, most = k, c
    out = {}
    for k, v in block["metrics"].items():
        tr = step_trend(block["dt"], v)
        out[k] = {**tr, "no_estimate_why": no_estimate_why(tr)}
    return {"worst_metric": worst, "step_trend": out}


def no_estimate_why(trend: dict[str, Any]) -> str | None:
    """Why :func:`step_trend` gave no Richardson estimate (None when it gave one)."""
    if trend["estimate"] is not None:
        return None
    if any(v is None for v in trend["values"]):
        return "a level has no value (diverged or not found)"
    if len(trend["values"]) < 3:
        return "only two levels were run (dt and dt / 2 agreed): the order needs three"
    if trend["ratio"] is None:
        return "the last change is zero: nothing to extrapolate"
    lo, hi = RICHARDSON_RATIO
    return f"the ratio of successive changes is {trend['ratio']:.3g}, not near 2 ({lo:g}-{hi:g}): not first order"


RICHARDSON_RATIO = (1.6, 2.5)
"""The ratio of successive differences read as first order (2 in the limit): only then is an estimate given."""


def step_trend(dts: Sequence[float], values: Sequence[float | None]) -> dict[str, Any]:
    """How a number moves as the step halves: its changes, their direction, and where first order, its limit.

    Parameters
    ----------
    dts : sequence of float
        The steps, coarsest first, each half the one before.
    values : sequence of float or None
        The number at each step (None or non-finite where it was not found).

    Returns
    -------
    dict
        ``dt`` and ``values`` as given; ``changes`` (each value minus the one before, None where
        either is missing); ``direction`` (``"falls"``, ``"rises"``, ``"mixed"``, ``"flat"`` or None) as
        dt shrinks; ``ratio`` of the last two changes (None with fewer than three values);
        ``first_order`` when that ratio lies in :data:`RICHARDSON_RATIO`; and ``estimate``, the
        Richardson extrapolation ``v_n + (v_n - v_{n-1})`` to dt = 0, only when first order.
    """
    vals = [float(v) if v is not None and math.isfinite(float(v)) else None for v in values]
    changes: list[float | None] = [
        None if a is None or b is None else b - a for a, b in zip(vals[:-1], vals[1:], strict=True)
    ]
    known = [c for c in changes if c is not None]
    if not known or len(known) < len(changes):
        direction = None
    elif all(c == 0 for c in known):
        direction = "flat"
    elif all(c <= 0 for c in known):
        direction = "falls"
    elif all(c >= 0 for c in known):
        direction = "rises"
    else:
        direction = "mixed"
    ratio = None
    if len(changes) >= 2 and changes[-1] is not None and changes[-2] is not None and changes[-1] != 0:
        ratio = changes[-2] / changes[-1]  # type: ignore[operator]
    first_order = ratio is not None and RICHARDSON_RATIO[0] <= ratio <= RICHARDSON_RATIO[1]
    estimate = vals[-1] + changes[-1] if first_order else None  # type: ignore[operator]
    return {
        "dt": list(dts),
        "values": vals,
        "changes": changes,
        "direction": direction,
        "ratio": ratio,
        "first_order": bool(first_order),
        "estimate": estimate,
    }
