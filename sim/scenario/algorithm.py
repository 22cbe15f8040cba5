"""The ``[algorithm]`` table: its parser, and the options it resolves to (the boundary-layer width).

:func:`parse_algorithm` validates the table (``eps`` stays ``"auto"`` or a number, ``layer_s`` the
layer's time constant that ``"auto"`` uses); :func:`resolve_options` chooses the width once the
stiffest rate of the closed loop is known.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from agents.model.controllers import AUTO_EPS_STEP_RATIO, COUPLINGS, LAYER_TIME_S, MODES, SIGNS, auto_eps
from agents.model.spec import ADAPTATIONS, Gains, Options
from sim.scenario.fields import ScenarioError, as_choice, as_int, as_number, check_keys
from sim.scenario.runconfig import RunConfig

GAIN_KEYS = ("beta", "alpha", "eta", "kappa", "gamma", "mu")
"""The gains the ``[algorithm]`` table gives (:class:`agents.model.spec.Gains`'s fields)."""
_ALG_KEYS = ("id", "mode", "sign", "eps", "layer_s", "coupling", "adaptation", "sigma", *GAIN_KEYS)
DEFAULT_SIGMA = 0.1  # the sigma-modification's leakage rate, 1/s, when algorithm.sigma is not given


@dataclass(frozen=True)
class Algorithm:
    """The ``[algorithm]`` table, validated; ``eps`` is still ``"auto"`` or a number.

    ``layer_s`` is the boundary layer's time constant ``eps / k`` in seconds that ``eps = "auto"``
    keeps; ``layer_given`` says whether the table gave it (a numeric ``eps`` then ignores it).
    """

    id: int
    mode: str
    effective_mode: str
    sign: str
    coupling: str
    eps: str | float
    gains: Gains
    adaptation: str = "gradient"
    sigma: float = 0.0
    layer_s: float = LAYER_TIME_S
    layer_given: bool = False


def parse_algorithm(alg: Mapping[str, Any]) -> Algorithm:
    """The ``[algorithm]`` table validated, with the mode its options amount to.

    Raises
    ------
    ScenarioError
    """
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
    layer_given = "layer_s" in alg
    layer_s = as_number(alg.get("layer_s", LAYER_TIME_S), "algorithm.layer_s", "a time constant > 0, seconds")
    if not (layer_s > 0 and math.isfinite(layer_s)):
        raise ScenarioError(
            f"algorithm.layer_s: the boundary layer's time constant must be a finite number of seconds > 0 "
            f"(default {LAYER_TIME_S:g} s), got {alg['layer_s']!r}"
        )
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
    return Algorithm(
        algorithm, mode, effective_mode, sign, coupling, eps_raw, gains, adaptation, sigma, float(layer_s), layer_given
    )


def resolve_options(alg: Algorithm, run: RunConfig, stiffest: float, max_period: int = 1) -> tuple[Options, str]:
    """The resolved options and the rule that chose the width (docs/ALGORITHMS.md, "Time model")."""
    # A controller holds its input for period dt seconds, the sign sites' own Euler step: the width
    # is the layer's time constant, widened only where that interval would make it unstable.
    interval = run.dt * max_period
    sat = alg.sign == "sat"
    if alg.eps == "auto":
        layer = alg.layer_s
        eps, is_auto = auto_eps(stiffest, interval, layer) if stiffest > 0 else 1e-3, True
        if stiffest <= 0:
            rule = "auto: 1e-3 (no coupled sign site)"
        elif interval / AUTO_EPS_STEP_RATIO > layer:
            rule = (
                f"auto: eps = k x control interval / {AUTO_EPS_STEP_RATIO:g} = {stiffest:.4g} x {interval:g} s / "
                f"{AUTO_EPS_STEP_RATIO:g}, widened from k x layer_s = k x {layer * 1e3:g} ms because the slowest "
                f"controller updates only every {interval:g} s (period {max_period} x dt); "
                "k = the stiffest site's gain x 2 d_max"
            )
        else:
            rule = (
                f"auto: eps = k x tau_layer = {stiffest:.4g} x {layer * 1e3:g} ms (algorithm.layer_s, the layer's time "
                f"constant; the same at every step with control updates every <= {layer * AUTO_EPS_STEP_RATIO * 1e3:g} "
                "ms); k = the stiffest site's gain x 2 d_max"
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


def layer_warnings(alg: Algorithm) -> list[str]:
    """A given ``algorithm.layer_s`` that the run does not read: the width is a number, or there is no layer.

    A warning, not an error, so that a sweep may cross ``layer_s`` with a numeric ``eps``
    (its cells at that eps are then the same run).
    """
    if not alg.layer_given:
        return []
    if alg.sign != "sat":
        return ['algorithm.layer_s: set, but algorithm.sign is "sgn", which has no boundary layer; it has no effect']
    if alg.eps != "auto":
        return [
            f"algorithm.layer_s: set, but algorithm.eps = {alg.eps:g} is given as a number, so the width does not "
            'come from the layer\'s time constant; it has no effect in this run (eps = "auto" reads it)'
        ]
    return []


def given_rule(opts: Options) -> str:
    """The rule of a width set in code (:func:`sim.scenario.model.with_options`)."""
    return "given" if opts.sign == "sat" else ""
