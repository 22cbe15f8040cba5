"""What a valid scenario is warned about: broken theorem conditions, unresolved loops, settings without effect.

Each function returns one line per finding, naming the field and what the run does
instead; none of them refuses the scenario.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.models import IDEAL, Link
from agents.model.controllers import (
    ACCURACY_RATIO,
    AUTO_EPS_STEP_RATIO,
    EULER_LIMIT,
    theorem1_violations,
    theorem2_violations,
)
from agents.model.plants import PointMass, TwoLinkArm
from agents.model.spec import Options
from sim.scenario.agents import TIMING_DEFAULTS, reference_bounds
from sim.scenario.algorithm import Algorithm
from sim.scenario.fields import STEP_TOL
from sim.scenario.network import LinkOverride, NetworkConfig
from sim.scenario.runconfig import RunConfig


def theorem_warnings(
    alg: Algorithm, run: RunConfig, specs: list[dict[str, Any]], nbrs: dict[int, list[int]]
) -> tuple[float, list[str]]:
    """The stiffest rate of the closed loop (for the boundary layer) and the theorems' broken conditions."""
    refs = [s["reference"] for s in specs]
    r_bar, vr_bar, filt = reference_bounds(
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


@dataclass(frozen=True)
class LoopRatio:
    """An Euler-Lagrange agent's velocity loop: its step times its rate, against the bound that resolves it.

    Attributes
    ----------
    agent : int
        The agent's id.
    ratio : float
        ``h (alpha + c M_hat) / M``: ``h`` the step the loop is stepped by (``run.dt``, or the
        control period ``period dt`` of a controller that holds its input), ``c`` 1 under
        Algorithm 1 and ``mu`` under Algorithm 2.
    rate : float
        The loop's rate, 1/s.
    period : int
        The controller's period in steps (1: continuous-time, the step is ``run.dt``).
    step_s : float
        ``h``, s.
    """

    agent: int
    ratio: float
    rate: float
    period: int
    step_s: float

    @property
    def beyond(self) -> bool:
        """Whether the step does not resolve the loop (``ratio > ACCURACY_RATIO``)."""
        return self.ratio > ACCURACY_RATIO

    @property
    def resolving_s(self) -> float:
        """The step (``run.dt``, or the control period) at which the ratio is ``ACCURACY_RATIO``."""
        return ACCURACY_RATIO / self.rate

    def describe(self) -> str:
        """The ratio, its bound and the step that would resolve it, in one clause."""
        unstable = f", at or beyond Euler's stability limit {EULER_LIMIT:g}" if self.ratio >= EULER_LIMIT else ""
        if self.period == 1:
            return (
                f"dt (alpha + M_hat) / M = {self.ratio:.3g} > {ACCURACY_RATIO:g}{unstable}: the step does not "
                f"resolve its Euler-Lagrange velocity loop (rate {self.rate:.4g} /s); run.dt <= "
                f"{self.resolving_s:.3g} would"
            )
        return (
            f"its control period {self.step_s:g} s ({self.period} steps) steps its Euler-Lagrange velocity loop "
            f"(rate {self.rate:.4g} /s) by period (alpha + M_hat) / M = {self.ratio:.3g} > {ACCURACY_RATIO:g}"
            f"{unstable}; a control period <= {self.resolving_s:.3g} s (agents.{self.agent}.period_s or "
            "run.control_period_s) would resolve it"
        )


def velocity_loop_rate(plant: Any, theta_hat0: Any, alpha: float, gain: float) -> float | None:
    """An Euler-Lagrange velocity loop's rate at the initial estimate: ``(alpha + gain M_hat) / M``, 1/s.

    The input holds ``-alpha v`` (from ``-alpha s``) and ``-gain M_hat v`` (from ``Y theta_hat``,
    whose acceleration argument holds ``-gain v``: 1 under Algorithm 1, ``mu`` under Algorithm 2),
    so ``M v' = -(alpha + gain M_hat) v + ...``. A point mass has the scalar ``m``; a two-link arm
    the bound ``(alpha + gain lambda_max(M_hat)) / lambda_min(M)`` with ``M_hat`` the inertia its
    initial estimate implies (a negative one counts as 0), worst over the elbow angle (``M``
    depends on ``cos q2`` only). None for another plant.
    """
    if isinstance(plant, PointMass):
        return (alpha + gain * max(0.0, float(theta_hat0[0]))) / float(np.min(plant.m))
    if not isinstance(plant, TwoLinkArm):
        return None
    c2 = np.linspace(-1.0, 1.0, 401)
    th = np.asarray(plant.theta, dtype=float).reshape(-1, 5)

    def eig(t1: Any, t2: Any, t3: Any) -> NDArray:
        m11, m12, m22 = t1 + 2.0 * t2 * c2, t3 + t2 * c2, t3 + 0.0 * c2
        return np.linalg.eigvalsh(np.stack([np.stack([m11, m12], -1), np.stack([m12, m22], -1)], -2))

    th0 = np.asarray(theta_hat0, dtype=float)
    hat_max = np.maximum(eig(th0[0], th0[1], th0[2])[:, 1], 0.0)
    worst = max(float(np.max((alpha + gain * hat_max) / eig(*row[:3])[:, 0])) for row in th)
    return worst


def velocity_loop_ratios(dt: float, specs: list[dict[str, Any]], algorithm: int = 1) -> list[LoopRatio]:
    """Every Euler-Lagrange agent's velocity loop (:class:`LoopRatio`), from the agents' parsed specs.

    ``specs`` give ``id``, ``plant``, ``theta_hat0``, ``gains`` and ``period`` (1 when absent).
    """
    out: list[LoopRatio] = []
    for s in specs:
        gains = s["gains"]
        rate = velocity_loop_rate(s["plant"], s["theta_hat0"], gains.alpha, 1.0 if algorithm == 1 else gains.mu)
        if rate is None:
            continue
        period = int(s.get("period", 1))
        out.append(LoopRatio(int(s["id"]), period * dt * rate, rate, period, period * dt))
    return out


def accuracy_warnings(
    options: Options,
    stiffest: float,
    dt: float,
    max_period: int,
    specs: list[dict[str, Any]],
    algorithm: int = 1,
) -> list[str]:
    """Steps that do not resolve the boundary layer or an Euler-Lagrange velocity loop, before the run.

    The layer's rate is ``k / eps``; the run resolves it when ``dt k / eps <= ACCURACY_RATIO``.
    A held input (``period`` > 1) makes ``period dt`` the sign sites' step, unstable from
    ``EULER_LIMIT``. An Euler-Lagrange agent's velocity loop (:func:`velocity_loop_ratios`:
    a point mass or a two-link arm, at its initial estimate) is stepped by ``run.dt``, or by
    its control period when it holds its input; its adaptation can raise ``M_hat`` during the
    run, which the summary checks for a point mass (:mod:`sim.results.summary`). A ``sgn``
    switch has no layer to resolve.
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
                f"{ACCURACY_RATIO * options.eps / stiffest:.3g} would (k is a bound: the step check decides)"
            )
        held = dt * max_period * stiffest / options.eps
        if max_period > 1 and held >= EULER_LIMIT:
            out.append(
                f"agents.*.period: a controller that updates every {max_period} steps ({max_period * dt:g} s) steps "
                f"its layer by period dt k / eps = {held:.3g} >= {EULER_LIMIT:g}, Euler's stability limit; "
                f'give algorithm.eps >= {max_period * dt * stiffest / AUTO_EPS_STEP_RATIO:.3g} or eps = "auto", '
                f"or a control period < {EULER_LIMIT * options.eps / stiffest:.3g} s"
            )
    for loop in velocity_loop_ratios(dt, specs, algorithm):
        if loop.beyond:
            out.append(f"agents.{loop.agent}: {loop.describe()}")
    return out


def network_warnings(network: NetworkConfig, algorithm: int, run: RunConfig, specs: list[dict[str, Any]]) -> list[str]:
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
        given = [f"agents.{s['id']}.{k}" for s in specs for k in ("clock_skew", "jitter") if s[k] != TIMING_DEFAULTS[k]]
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


def per_step_impairment_warnings(
    network: NetworkConfig, algorithm: int, links: Sequence[Link], period_in_s: frozenset[int] = frozenset()
) -> list[str]:
    """Loss or white sensing noise on links that carry a message at every step: numbers that depend on dt.

    In the continuous-time model (a sender updating every step, the channel's interval
    ``every = 1`` in steps) a link carries a message per step, so a loss probability per
    message is a rate that grows as dt shrinks and white noise drawn per message has a
    power that grows as dt shrinks. The run goes on as given; the line names the form
    defined per second. An interval given in seconds (``every_s``, ``period_s``) is a
    duration even when it is one step, and is not warned about.
    """
    used = "sensing" if algorithm == 1 else "comm"
    overridden = {(o.src, o.dst): (n, o) for n, o in enumerate(network.overrides) if o.channel == used}
    lossy: dict[str, int] = {}
    noisy: dict[str, int] = {}
    for lk in links:
        every_step = lk.src_period == 1 and lk.src not in period_in_s and lk.model.every == 1
        if lk.channel != used or not every_step or network.every_is_duration(used, lk.src, lk.dst):
            continue
        n, o = overridden.get((lk.src, lk.dst), (None, None))

        def where(key: str, n: int | None = n, o: LinkOverride | None = o) -> str:
            given = o is not None and (key in o.keys or (key == "every" and "every_s" in o.keys))
            return f"network.links[{n}]" if given else f"network.{used}"

        if not lk.model.loss.zero:
            w = where("loss")
            lossy[w] = lossy.get(w, 0) + 1
        if used == "sensing" and lk.model.noise_std > 0 and lk.model.noise_tau == 0:
            w = where("noise")
            noisy[w] = noisy.get(w, 0) + 1
    out = []
    for w, n in lossy.items():
        out.append(
            f"{w}.loss: a loss per message on {n} link(s) that carry a message every step is a loss rate that "
            "grows as run.dt shrinks, so the result depends on dt; give the interval in seconds "
            f"(network.{used}.every_s, e.g. 0.001) to lose messages of a fixed rate"
        )
    for w, n in noisy.items():
        out.append(
            f"{w}.noise: gaussian noise drawn at every step on {n} link(s) is white noise whose power grows as "
            'run.dt shrinks, so the result depends on dt; give noise = { kind = "ou", std = ..., tau_s = ... } '
            "(band-limited) or network.sensing.every_s (a sample every interval)"
        )
    return out
