"""A run's ``summary.json`` dictionary (schema 1), and how it is printed.

The same summary serves the in-process engine and the networked launcher, so
both write the same keys (the networked summary adds a ``network`` block).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from agents.model.controllers import ACCURACY_RATIO, EULER_LIMIT
from agents.model.plants import PointMass
from agents.model.stepper import DIVERGED_ABS
from sim.engine.batch import FirstBad, Result
from sim.results.colours import KINDS
from sim.results.impairments import impairments_block
from sim.results.metrics import run_metrics
from sim.results.provenance import provenance
from sim.scenario.model import Scenario
from sim.scenario.warnings import velocity_loop_ratios

SCHEMA = 1


def summary(scn: Scenario, res: Result, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``summary.json`` dictionary of a run (schema 1).

    Parameters
    ----------
    scn : Scenario
    res : Result
        A single-run result.
    extra : dict, optional
        Blocks merged at the top level (the launcher's ``network``, ``realtime``).
    """
    metrics, over = run_metrics(
        res.t, res.x, res.r, res.r_avg, scn.run.tail_from, bool(res.diverged), bool(res.complete)
    )
    out: dict[str, Any] = {
        "schema": SCHEMA,
        "stream_version": provenance()["stream_version"],
        "scenario": scn.name,
        "algorithm": scn.algorithm,
        "mode": scn.mode,
        "options": {
            "sign": scn.options.sign,
            "eps": scn.options.eps if scn.options.sign == "sat" else None,
            "eps_auto": scn.options.eps_auto,
            "eps_rule": scn.eps_rule or None,
            "coupling": scn.options.coupling if scn.algorithm == 2 else None,
            "adaptation": scn.options.adaptation,
            "sigma": scn.options.sigma if scn.options.adaptation == "sigma" else None,
        },
        "dt": scn.run.dt,
        "T": scn.run.T,
        "tail_from": scn.run.tail_from,
        "seed": scn.run.seed,
        "n_agents": len(scn.agents),
        "kinds": {k: sum(a.kind == k for a in scn.agents) for k in KINDS},
        "metrics": metrics,
        "metrics_over": over,
        "diverged_at": res.diverged_at,
        "complete": res.complete,
        "steps_done": res.steps_done,
        "wall_time_s": res.wall_time_s,
        "warnings": list(scn.warnings),
        "impairments": impairments_block(res.links, res.link_counts, scn.run.dt, res.stale_log),
        # Each agent's control period and offset, and its update rate in model time (a realtime run's
        # achieved rate in wall time is in its realtime block).
        "control": {
            str(a.id): {
                "period": a.period,
                "period_s": a.period * scn.run.dt,
                "offset": a.offset,
                "update_rate_hz": 1.0 / (a.period * scn.run.dt),
            }
            for a in scn.agents
        },
        "provenance": provenance(),
        "time_model": time_model(scn),
    }
    adapt, late = adaptation_block(scn, res)
    out["adaptation"] = adapt
    out["accuracy"] = list(scn.accuracy) + late
    diverged_agents = ((extra or {}).get("faults") or {}).get("diverged")  # a networked run's
    out["divergence"] = divergence_block(scn, res, adapt, diverged_agents) if res.diverged else None
    if extra:
        out.update(extra)
    return out


def time_model(scn: Scenario) -> dict[str, Any]:
    """The ``time_model`` block: the integration step, the controllers' periods and the width, kept apart.

    ``model`` is ``continuous-time`` when every controller updates at every step (the
    algorithm integrated by forward Euler at ``dt``) and ``digital`` when some hold their
    input for several steps or give their period in seconds (a controller at a stated rate
    on a plant integrated at ``dt``).
    """
    periods = {a.period for a in scn.agents}
    sat = scn.options.sign == "sat"
    k = scn.stiffest_gain
    return {
        # a period given in seconds is a controller's rate, even where it is one step of dt
        "model": "continuous-time" if periods == {1} and not scn.period_in_s else "digital",
        "dt": scn.run.dt,
        "control_period_s": sorted(p * scn.run.dt for p in periods),
        "eps": scn.options.eps if sat else None,
        "eps_rule": scn.eps_rule or None,
        "layer_s": scn.layer_s,
        "layer_rate_per_s": k / scn.options.eps if sat and k > 0 else None,
        "dt_k_over_eps": scn.run.dt * k / scn.options.eps if sat and k > 0 else None,
        "accuracy_ratio": ACCURACY_RATIO,
    }


def adaptation_block(scn: Scenario, res: Result) -> tuple[dict[str, Any], list[str]]:
    """Each Euler-Lagrange agent's largest ``|theta_hat|`` against its true parameters, and the warnings.

    For a point mass the velocity loop's rate is ``(alpha + m_hat) / m``; the run's step
    resolves it while ``dt (alpha + m_hat) / m <= ACCURACY_RATIO``, and forward Euler
    loses it near ``EULER_LIMIT`` (the study's runs explode at about 2.5). The estimate
    is read from the recorded samples (every ``run.sample_dt``), NaN samples skipped; the
    largest ``|theta_hat|`` is the engine's over every step (``theta_hat_max_over`` is
    ``steps``, a networked run's too, from the agents' files; ``samples`` where the result has no
    such max), up to the first state beyond the divergence bound. ``t_of_max`` is the sample
    time of the largest sampled value.

    Returns
    -------
    block : dict
        Agent id -> ``theta_true``, ``theta_hat_max_abs``, ``theta_hat_max_over``, ``t_of_max`` and, for a point
        mass, ``dt_rate_max`` (the largest ``dt (alpha + m_hat) / m``).
    warnings : list of str
        One per agent whose adaptation crossed the accuracy bound during the run.
    """
    block: dict[str, Any] = {}
    warnings: list[str] = []
    dt = scn.run.dt
    for i, a in enumerate(scn.agents):
        if a.kind != "euler-lagrange" or a.plant is None:
            continue
        n = a.plant.n_theta
        th = np.asarray(res.theta_hat[:, i, :n], dtype=float)
        absth = np.where(np.isfinite(th), np.abs(th), -np.inf)
        finite = np.isfinite(th).all(axis=1)
        stepped = res.theta_hat_max is not None
        # The engine's running max covers every step; without it (a networked run's files) the samples do.
        largest = np.asarray(res.theta_hat_max[i, :n]) if stepped else absth.max(axis=0, initial=-np.inf)
        entry: dict[str, Any] = {
            "theta_true": [float(v) for v in np.ravel(a.plant.theta)],
            "theta_hat_max_abs": [float(v) if np.isfinite(v) else None for v in largest],
            "theta_hat_max_over": "steps" if stepped else "samples",
            "t_of_max": float(res.t[int(np.argmax(absth.max(axis=1)))]) if finite.any() else None,
        }
        if isinstance(a.plant, PointMass) and finite.any():
            m = float(np.min(a.plant.m))
            rate = dt * (a.gains.alpha + np.maximum(th[finite, 0], 0.0)) / m
            j = int(np.argmax(rate))
            entry["dt_rate_max"] = float(rate[j])
            if rate[j] > ACCURACY_RATIO:
                m_hat = float(th[finite, 0][j])
                first = float(res.t[finite][int(np.argmax(rate > ACCURACY_RATIO))])
                warnings.append(
                    f"agents.{a.id}: the adaptation raised m_hat to {m_hat:.4g} (true m = {m:g}) by "
                    f"t = {float(res.t[finite][j]):.4g} s, so dt (alpha + m_hat) / m reached {rate[j]:.3g} "
                    f"(above {ACCURACY_RATIO:g} from t = {first:.4g} s; Euler loses the velocity loop near "
                    f"{EULER_LIMIT:g}-2.5); run.dt <= {ACCURACY_RATIO * m / (a.gains.alpha + m_hat):.3g} would resolve "
                    "it at that estimate (the estimate itself may move with dt: check with --converge)"
                )
        block[str(a.id)] = entry
    return block, warnings


def divergence_block(
    scn: Scenario, res: Result, adaptation: dict[str, Any], agents: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """A diverged run's cause: where the first value beyond the bound was, and the ratios beyond theirs.

    ``agent``, ``quantity``, ``component`` and ``t`` come from the engine's step-by-step check
    (a networked run's: the agents', from their files, :func:`sim.net.assemble.stepped_records`).
    A networked run whose files do not say (a missing, older or malformed one): ``agents`` (its
    ``faults.diverged``, each ``agent`` and ``t``) name the agent that diverged first when one
    alone did at the earliest time (its quantity None), and ``first_agents`` lists those that did.
    ``found_at`` is the sample the run stopped at. ``ratios`` are that agent's accuracy ratios beyond their bounds
    (:func:`cause_ratios`); ``cause`` says them in one line, or "none known".
    """
    first = res.first_bad if isinstance(res.first_bad, FirstBad) else None
    earliest = [d for d in agents or [] if d["t"] == agents[0]["t"]] if agents else []
    agent = first.agent if first else earliest[0]["agent"] if len(earliest) == 1 else None
    block: dict[str, Any] = {
        "agent": agent,
        "quantity": first.quantity if first else None,
        "component": first.component if first else None,
        "t": first.t if first else earliest[0]["t"] if earliest else None,
        "found_at": res.diverged_at,
        "bound": DIVERGED_ABS,
        "first_agents": [first.agent] if first else [d["agent"] for d in earliest],
    }
    ratios = cause_ratios(scn, agent, adaptation) if agent is not None else []
    block["ratios"] = ratios
    block["cause"] = "; ".join(r["text"] for r in ratios) if ratios else "none known"
    return block


def cause_ratios(scn: Scenario, agent_id: int, adaptation: dict[str, Any]) -> list[dict[str, Any]]:
    """Agent ``agent_id``'s accuracy ratios beyond their bounds: each ``name``, ``ratio``, ``bound``, ``text``.

    ``resolving_step`` is the step (``run.dt``, or the control period) at which the ratio is its
    bound, None where the estimate moved during the run (no step is known to resolve it).
    """
    agent = scn.agent(agent_id)
    dt = scn.run.dt
    out: list[dict[str, Any]] = []

    def beyond(name: str, ratio: float, step: float | None, text: str) -> None:
        out.append({"name": name, "ratio": ratio, "bound": ACCURACY_RATIO, "resolving_step": step, "text": text})

    spec = {"id": agent.id, "plant": agent.plant, "theta_hat0": agent.theta_hat0, "gains": agent.gains,
            "period": agent.period}  # fmt: skip
    for loop in velocity_loop_ratios(dt, [spec], scn.algorithm) if agent.plant is not None else []:
        if loop.beyond:
            name, fix = ("period", "control period") if loop.period > 1 else ("dt", "run.dt")
            name += " (alpha + M_hat) / M"
            text = f"its velocity loop's {name} = {loop.ratio:.3g} > {ACCURACY_RATIO:g}"
            beyond(name, loop.ratio, loop.resolving_s, f"{text} ({fix} <= {loop.resolving_s:.3g} s would resolve it)")
    late = (adaptation.get(str(agent_id)) or {}).get("dt_rate_max")
    if late is not None and late > ACCURACY_RATIO:
        name = "dt (alpha + m_hat) / m during the run"
        beyond(name, late, None, f"its adaptation raised dt (alpha + m_hat) / m to {late:.3g} > {ACCURACY_RATIO:g}")
    k = scn.stiffest_gain
    if scn.options.sign == "sat" and k > 0:
        layer = agent.period * dt * k / scn.options.eps
        if layer > ACCURACY_RATIO:
            name = "period dt k / eps" if agent.period > 1 else "dt k / eps"
            text = f"the boundary layer's {name} = {layer:.3g} > {ACCURACY_RATIO:g} (a bound for every agent)"
            beyond(name, layer, ACCURACY_RATIO * scn.options.eps / k, text)
    return out


def divergence_line(summ: dict[str, Any]) -> str | None:
    """The one line a diverged run's summary opens with (None when it did not diverge)."""
    if not summ["metrics"]["diverged"]:
        return None
    div = summ.get("divergence") or {}
    cause = f"cause: {div.get('cause') or 'none known'}"
    stop = f"the run stopped at the sample t = {fmt_value(summ.get('diverged_at'))} s"
    if div.get("quantity") is not None:
        what = f"agent {div['agent']}'s {div['quantity']}[{div['component']}] went beyond {div['bound']:g} first"
        return f"DIVERGED at t = {div['t']:.4g} s: {what} ({stop}); {cause}"
    firsts = div.get("first_agents") or []
    if len(firsts) == 1:
        return f"DIVERGED at t = {div['t']:.4g} s: agent {firsts[0]} first (which quantity is not recorded); {cause}"
    who = f"agents {', '.join(map(str, firsts))} at once (which began is not known)" if firsts else "agent not known"
    return f"DIVERGED ({stop}): {who}; {cause}"


def print_summary(summ: dict[str, Any], file: Any = None) -> None:
    """A readable summary of one run."""
    f = file or sys.stdout
    m = summ["metrics"]
    o = summ["options"]
    line = divergence_line(summ)
    if line:  # a diverged run says so before anything else
        print(line, file=f)
    for line in step_lines(summ):  # then the verdict on the step: an unconverged number is said first
        print(line, file=f)
    eps = f" eps={o['eps']:.3g}{' (auto)' if o.get('eps_auto') else ''}" if o["sign"] == "sat" else ""
    print(
        f"{summ['scenario']}: Algorithm {summ['algorithm']}, mode {summ['mode']} "
        f"(sign={o['sign']}{eps} coupling={o['coupling'] or 'n/a'}), {summ['n_agents']} agents, "
        f"T={summ['T']:g} s, dt={summ['dt']:g}",
        file=f,
    )
    for w in summ.get("warnings", []):
        print(f"  warning: {w}", file=f)
    for w in summ.get("accuracy", []):
        print(f"  accuracy: {w}", file=f)
    if not summ.get("complete", True):
        over = summ.get("metrics_over") or {}
        upto = f"; metrics over t <= {over['until_s']:g} s only" if over.get("partial") and over.get("until_s") else ""
        print(f"  INCOMPLETE: stopped after {summ['steps_done']} steps{upto}", file=f)
    rows = [
        ("tracking error, max over tail", m["tracking_error_max_tail"]),
        ("tracking error, RMS over tail", m["tracking_error_rms_tail"]),
        ("mean error, max over tail", m["mean_error_max_tail"]),
        ("consensus error, max over tail", m["consensus_error_max_tail"]),
        ("settling time [s]", m["settling_time"]),
    ]
    for name, val in rows:
        print(f"  {name:<34} {fmt_value(val)}", file=f)
    print(f"  tail is t >= {summ['tail_from']:g} s; wall time {summ['wall_time_s']:.2f} s", file=f)
    for aid, ent in (summ.get("adaptation") or {}).items():
        shown = ", ".join(
            f"{fmt_value(h)} ({t:.3g})" for h, t in zip(ent["theta_hat_max_abs"], ent["theta_true"], strict=True)
        )
        print(f"  agent {aid}: largest |theta_hat| (true) {shown}", file=f)


def step_lines(summ: dict[str, Any]) -> list[str]:
    """The step check's verdict as printed first: converged or NOT, the worst metric at each dt and its way."""
    conv = summ.get("convergence")
    if not conv:
        return []
    if conv.get("checked") is False:
        return [f"step not checked: {conv.get('why')}"]
    if conv.get("interrupted"):
        return ["step check interrupted: whether the result holds at a finer step is not known"]
    dts = ", ".join(f"{d:g}" for d in conv["dt"])
    worst, tol = conv.get("worst_metric"), conv["tolerance"]
    if worst is None:
        head = "NOT converged" if not conv["converged"] else "converged"
        return [f"{head} in dt over dt = {dts} s: no tail metric could be compared (diverged: {conv['diverged']})"]
    if conv.get("by_seeds"):
        return seeds_lines(conv)
    trend = conv["step_trend"][worst]
    values = ", ".join(fmt_value(v) for v in trend["values"])
    moved = fmt_value(conv["worst_relative_change"])
    if conv["converged"]:
        head = f"converged in dt: every tail metric moved by at most {moved} (tolerance {tol:g})"
    else:
        head = f"NOT converged in dt: {worst} moved by {moved}, more than the tolerance {tol:g}"
    est = trend["estimate"]
    limit = f"Richardson estimate {fmt_value(est)}" if est is not None else f"no estimate: {trend['no_estimate_why']}"
    lines = [head, f"  {worst} at dt = {dts} s: {values} ({trend['direction']} as dt shrinks; {limit})"]
    lines += [f"  step check note: {n}" for n in conv.get("notes", [])]
    return lines


def seeds_lines(conv: dict[str, Any]) -> list[str]:
    """:func:`step_lines` of a check judged over seeds: the verdict, the metric that decided it, its means."""
    dts, tol, n, by = ", ".join(f"{d:g}" for d in conv["dt"]), conv["tolerance"], conv["seeds"], conv["by_seeds"]

    def largest(rule: str) -> tuple[str, int] | None:
        """The metric and pair with the largest change among those ``rule`` decided (None when none)."""
        hits = []
        for key, v in by.items():
            for i, (c, r) in enumerate(zip(conv["relative_change"][key], v["decided_by"], strict=True)):
                if r == rule:
                    hits.append((c, key, i))
        return max(hits)[1:] if hits else None

    failed, noise = largest("neither"), largest("interval")
    lost = [(d, s) for d, seeds in zip(conv["dt"], conv.get("diverged_seeds", []), strict=False) for s in seeds]
    if lost:  # a seed with no result: no mean to judge
        k = conv["worst_metric"]
        which = ", ".join(f"run.seed {s} at dt = {d:g} s" for d, s in lost)
        head = f"NOT converged in dt over {n} seeds: a seed's run diverged ({which}), so a level has no mean"
    elif failed is not None:
        k, i = failed
        head = (
            f"NOT converged in dt over {n} seeds: {k}'s mean moved by {fmt_value(conv['relative_change'][k][i])}, "
            f"more than the tolerance {tol:g} and outside the seeds' 95 % interval of the change "
            f"({fmt_value(abs(by[k]['difference'][i]))} > {fmt_value(by[k]['difference_half_width'][i])})"
        )
    else:
        k = conv["worst_metric"]
        head = (
            f"converged in dt over {n} seeds: every tail metric's mean moved by at most the tolerance {tol:g} or "
            f"within the seeds' 95 % interval of the change"
        )
        if noise is not None:
            k, i = noise
            head += (
                f"; {k}'s mean moved by {fmt_value(conv['relative_change'][k][i])}, within the interval only "
                f"({fmt_value(abs(by[k]['difference'][i]))} <= {fmt_value(by[k]['difference_half_width'][i])}): "
                "the seeds do not resolve that change"
            )
    shown = ", ".join(
        f"{fmt_value(m)} +- {fmt_value(h)}" for m, h in zip(by[k]["means"], by[k]["half_widths"], strict=True)
    )
    trend = conv["step_trend"][k]
    est = trend["estimate"]
    limit = f"Richardson estimate {fmt_value(est)}" if est is not None else f"no estimate: {trend['no_estimate_why']}"
    way = f"{trend['direction']} as dt shrinks; {limit}"
    lines = [head, f"  {k}'s mean over {n} seeds (95 %) at dt = {dts} s: {shown} ({way})"]
    return lines + [f"  step check note: {note}" for note in conv.get("notes", [])]


def show_summary(summ: dict[str, Any], out: str | Path, figure: bool, as_json: bool) -> None:
    """Print a written run's summary: its JSON, or the table and the files written to ``out``."""
    if as_json:
        print(json.dumps(summ, indent=2))
    else:
        print_summary(summ)
        figures = ", trajectories.png, trajectories.pdf" if figure else ""
        print(f"  wrote {out}/summary.json, trajectory.npz{figures}")


def fmt_value(val: float | None) -> str:
    """A metric as printed: four significant digits, or ``n/a`` when there is none."""
    return "n/a" if val is None else f"{val:.4g}"
