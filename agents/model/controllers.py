r"""The paper's control laws on stacks of agents, the switch, and the gain checks.

The equations of Rahili and Ren, "Heterogeneous Distributed Average Tracking",
are written once, on floats, in :mod:`agents.model.laws`; an agent process calls those
directly and the in-process engine compiles them. The array forms here are the
same functions cloned (:func:`agents.model.laws.bind`) so that they apply a
:class:`Switch` (or any callable of one argument) where the laws take the
switch's width: they work on stacks of agents, for tests, figures and the
scenario's checks. Pure functions, no I/O.

Shapes: states are ``(..., p)``; per-agent gains are floats or arrays of shape
``(..., 1)`` so they broadcast over the p components. ``switch`` is the
discontinuity in force: :class:`Switch` with ``kind="sgn"`` is the paper's sign
function, ``kind="sat"`` its boundary-layer replacement ``clip(z / eps, -1, 1)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.model import laws
from agents.model.plants import EulerLagrangePlant, sum_last

SIGNS = ("sgn", "sat")
COUPLINGS = ("node", "edge")
MODES = ("paper", "robust")


@dataclass(frozen=True)
class Switch:
    """The sign function of the laws, exact (``sgn``) or with a boundary layer (``sat``).

    Parameters
    ----------
    kind : {"sgn", "sat"}
    eps : float
        Boundary-layer width, used only by ``sat``; must be > 0 there.
    """

    kind: str = "sgn"
    eps: float = 0.0

    def __post_init__(self) -> None:
        """Reject an unknown kind or a non-positive width for ``sat``."""
        if self.kind not in SIGNS:
            raise ValueError(f"sign must be one of {SIGNS}, got {self.kind!r}")
        if self.kind == "sat" and not self.eps > 0:
            raise ValueError(f"sat needs eps > 0, got {self.eps!r}")

        object.__setattr__(self, "_sgn", self.kind == "sgn")

    def __call__(self, z: NDArray) -> NDArray:
        """Apply componentwise: ``sign(z)`` (with ``sgn(0) = 0``) or ``clip(z / eps, -1, 1)``."""
        if self._sgn:  # type: ignore[attr-defined]
            return np.sign(z)
        # np.clip is several times slower than this in-place pair on the hot loop's small arrays.
        out = z / self.eps
        np.maximum(out, -1.0, out=out)
        return np.minimum(out, 1.0, out=out)

    @property
    def width(self) -> float:
        """What the float laws of :mod:`agents.model.laws` take as ``sw``: ``eps`` for ``sat``, 0 for ``sgn``."""
        return float(self.eps) if self.kind == "sat" else 0.0

    def scalar(self) -> Callable[[float], float]:
        """Return the switch as a function of one Python float: :func:`agents.model.laws.switch` at this width.

        ``sgn`` keeps a NaN and maps both zeros to 0, ``sat`` bounds ``z / eps``
        below by -1 and then above by 1 and keeps a NaN, as ``np.sign``,
        ``np.maximum`` and ``np.minimum`` do.
        """
        width, f = self.width, laws.switch
        return lambda z: f(z, width)


def _apply(z: NDArray, switch: Callable[[NDArray], NDArray]) -> NDArray:
    """The array laws' switch: the callable given where the float laws take a width."""
    return switch(z)


_ARRAY = laws.bind(switch=_apply, math=np)

# --------------------------------------------------------------------------- Algorithm 1
alg1_single = _ARRAY["alg1_single"]
alg1_double = _ARRAY["alg1_double"]
alg1_el_signals = _ARRAY["alg1_el_signals"]
alg1_el_input = _ARRAY["alg1_el_input"]


def alg1_euler_lagrange(
    x: NDArray,
    v: NDArray,
    e: NDArray,
    r: NDArray,
    vr: NDArray,
    ar: NDArray,
    theta_hat: NDArray,
    beta: ArrayLike,
    alpha: ArrayLike,
    switch: Switch,
    plant: EulerLagrangePlant,
) -> tuple[NDArray, NDArray]:
    """Euler-Lagrange law ``u-euler-nofliter`` with its adaptation law.

    ``nu = -beta sgn(e) - (x - r) + vr`` (reference velocity),
    ``ups = -(v - vr) + ar`` (nu' almost everywhere), ``s = v - nu``,
    ``u = Y(x, v, ups, nu) theta_hat - alpha s - e``,
    ``theta_hat' = -Y(x, v, ups, nu)^T s``.

    Parameters
    ----------
    x, v, e, r, vr, ar : ndarray, shape (..., p)
    theta_hat : ndarray, shape (..., n_theta)
    beta, alpha : float or ndarray, shape (..., 1)
    switch : Switch
    plant : EulerLagrangePlant
        Supplies the regressor only; its true parameters are not used here.

    Returns
    -------
    u : ndarray, shape (..., p)
    theta_hat_dot : ndarray, shape (..., n_theta)
    """
    ups, nu, s = alg1_el_signals(x, v, e, r, vr, ar, beta, switch)
    return alg1_el_input(plant.Y_theta(x, v, ups, nu, theta_hat), s, e, alpha), -plant.Yt_s(x, v, ups, nu, s)


# --------------------------------------------------------------------------- Algorithm 2
def filter_gain(r: NDArray, vr: NDArray, ar: NDArray, eta: ArrayLike, gamma: ArrayLike) -> NDArray:
    """State-based filter gain ``beta_i = eta |r|_1 + eta |vr|_1 + |ar|_1 + gamma``.

    Parameters
    ----------
    r, vr, ar : ndarray, shape (..., p)
    eta, gamma : float or ndarray, shape (..., 1)

    Returns
    -------
    beta : ndarray, shape (..., 1)
    """
    return eta * l1_norm(r) + eta * l1_norm(vr) + l1_norm(ar) + gamma


def l1_norm(z: NDArray) -> NDArray:
    """``|z|_1`` over the last axis, keeping it: shape (..., 1), summed component by component."""
    return sum_last(np.abs(z))


def edge_gain(beta_i: NDArray, beta_j: NDArray) -> NDArray:
    """Edge-wise gain ``beta_ij = max(beta_i, beta_j)``: symmetric, so the coupling is antisymmetric."""
    return np.maximum(beta_i, beta_j)


node_coupling = _ARRAY["node_coupling"]
edge_coupling_terms = _ARRAY["edge_coupling_term"]
edge_gain_scalar = laws.edge_gain
filter_derivative = _ARRAY["filter_derivative"]
alg2_single = _ARRAY["alg2_single"]
alg2_double = _ARRAY["alg2_double"]
alg2_el_signals = _ARRAY["alg2_el_signals"]
alg2_el_input = _ARRAY["alg2_el_input"]


def alg2_euler_lagrange(
    x: NDArray,
    v: NDArray,
    p: NDArray,
    q: NDArray,
    q_dot: NDArray,
    theta_hat: NDArray,
    mu: ArrayLike,
    alpha: ArrayLike,
    plant: EulerLagrangePlant,
) -> tuple[NDArray, NDArray]:
    """Euler-Lagrange tracking law ``ucontrol-euler-nofliter`` and its adaptation.

    ``s = mu (x - p) + (v - q)``, ``chi = mu (q - v) + q'``, ``psi = mu (p - x) + q``,
    ``u = Y(x, v, chi, psi) theta_hat - alpha s``, ``theta_hat' = -Y^T s``.

    Parameters
    ----------
    x, v, p, q, q_dot : ndarray, shape (..., p)
    theta_hat : ndarray, shape (..., n_theta)
    mu, alpha : float or ndarray, shape (..., 1)
    plant : EulerLagrangePlant

    Returns
    -------
    u : ndarray, shape (..., p)
    theta_hat_dot : ndarray, shape (..., n_theta)
    """
    s, chi, psi = alg2_el_signals(x, v, p, q, q_dot, mu)
    return alg2_el_input(plant.Y_theta(x, v, chi, psi, theta_hat), s, alpha), -plant.Yt_s(x, v, chi, psi, s)


# --------------------------------------------------------------------------- gain checks
def theorem1_violations(beta_min: float, r_bar: float, vr_bar: float, alpha: float) -> list[str]:
    """Conditions of Theorem 1 that the gains break (empty when all hold).

    Theorem 1 asks ``min_i beta_i > r_bar + vr_bar`` and ``alpha > 0``, where
    ``r_bar`` and ``vr_bar`` bound ``|r_i|`` and ``|vr_i|`` (Assumption 2).
    """
    out = []
    if not beta_min > r_bar + vr_bar:
        out.append(
            f"Theorem 1 asks min beta_i > r_bar + vr_bar = {r_bar:.4g} + {vr_bar:.4g} = "
            f"{r_bar + vr_bar:.4g}, but min beta_i = {beta_min:.4g}"
        )
    if not alpha > 0:
        out.append(f"Theorem 1 asks alpha > 0, got alpha = {alpha:.4g}")
    return out


def theorem2_violations(eta_min: float, kappa: float, gamma: float, alpha: float, mu: float) -> list[str]:
    """Conditions of Theorem 2 that the gains break: ``eta_i > kappa > 1``; ``gamma, alpha, mu > 0``."""
    out = []
    if not eta_min > kappa:
        out.append(f"Theorem 2 asks eta_i > kappa, but min eta_i = {eta_min:.4g} <= kappa = {kappa:.4g}")
    if not kappa > 1:
        out.append(f"Theorem 2 asks kappa > 1, got kappa = {kappa:.4g}")
    for name, val in (("gamma", gamma), ("alpha", alpha), ("mu", mu)):
        if not val > 0:
            out.append(f"Theorem 2 asks {name} > 0, got {name} = {val:.4g}")
    return out


AUTO_EPS_STEP_RATIO = 1.6
"""``dt k / eps`` of the former step-bound width, kept for a digital controller's update interval."""

LAYER_TIME_S = 1e-3 / AUTO_EPS_STEP_RATIO
"""Time constant ``eps / k`` of the automatic boundary layer, seconds (0.625 ms: the layer relaxes at 1600 / s).

The value the former rule gave at the default step dt = 1e-3, so the widths of every
shipped scenario at that step (0.0625 for the paper's Algorithm 1, 0.291 for its
Algorithm 2) are kept, now as properties of the algorithm, not of the step."""

ACCURACY_RATIO = 0.25
"""``dt x rate`` above which a step does not resolve a loop (the layer, an Euler-Lagrange velocity loop).

Forward Euler is stable up to 2; on the study's Algorithm 1 the tail error is within
about 5 % of its limit in dt only from ``dt k / eps`` of 0.2-0.4 (docs/ALGORITHMS.md)."""

EULER_LIMIT = 2.0
"""``dt x rate`` at which forward Euler loses a linear mode ``z' = -rate z``."""


def auto_eps(stiffest_gain: float, control_interval_s: float = 0.0, layer_s: float = LAYER_TIME_S) -> float:
    """The automatic boundary-layer width: a time constant of the layer, independent of the step.

    Inside the layer ``z' = -(k / eps) z`` for the stiffest sign site, whose gain ``k``
    includes the coupling graph's largest Laplacian eigenvalue. The width is
    ``eps = k * layer_s``: the layer's time constant ``eps / k`` is fixed, so the
    continuous-time system does not change with the integration step, and a step that
    does not resolve it is warned about instead (:data:`ACCURACY_RATIO`). A controller
    that updates every ``control_interval_s`` seconds (``period dt``) holds its input for
    that long, an Euler step of the controller itself, so the width is widened to keep
    ``control_interval_s k / eps = AUTO_EPS_STEP_RATIO`` (stable, 25 % margin) when that
    needs more: at the default layer only for intervals above 1 ms (a realtime agent stepping every 10 ms).

    Parameters
    ----------
    stiffest_gain : float
        ``k`` of the stiffest site, > 0.
    control_interval_s : float
        The slowest controller's update interval in seconds (``period dt``); at most
        1 ms leaves the width at ``k layer_s``.
    layer_s : float
        The layer's time constant ``eps / k`` in seconds, > 0 (``algorithm.layer_s``);
        :data:`LAYER_TIME_S` by default.
    """
    return float(stiffest_gain * max(layer_s, control_interval_s / AUTO_EPS_STEP_RATIO))
