r"""The paper's control laws: Algorithm 1, Algorithm 2's filter and controllers.

This is the one place where the equations of Rahili and Ren, "Heterogeneous
Distributed Average Tracking", live (equation labels in the docstrings are the
paper's ``\label`` names). The in-process engine calls these functions on
stacks of agents and an agent process calls them on itself, so both run the
same arithmetic. Pure functions, no I/O.

Shapes: states are ``(..., p)``; per-agent gains are floats or arrays of shape
``(..., 1)`` so they broadcast over the p components without reshaping in the
hot loop. ``switch`` is the discontinuity in force: :class:`Switch` with
``kind="sgn"`` is the paper's sign function, ``kind="sat"`` its boundary-layer
replacement ``clip(z / eps, -1, 1)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.dynamics import EulerLagrangePlant, sum_last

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

    def scalar(self) -> Callable[[float], float]:
        """Return the switch as a function of one Python float, with the arithmetic used on arrays.

        An agent process steps its few components as floats (a numpy call on a
        2-vector costs more than the arithmetic); ``sgn`` keeps a NaN and maps
        both zeros to 0, ``sat`` bounds ``z / eps`` below by -1 and then above by 1
        and keeps a NaN, as ``np.sign``, ``np.maximum`` and ``np.minimum`` do.
        """
        if self.kind == "sgn":

            def sgn(z: float) -> float:
                if z > 0.0:
                    return 1.0
                if z < 0.0:
                    return -1.0
                return z if z != z else 0.0  # NaN stays NaN

            return sgn
        eps = self.eps

        def sat(z: float) -> float:
            out = z / eps
            if out < -1.0:
                out = -1.0
            if out > 1.0:
                out = 1.0
            return out

        return sat


# --------------------------------------------------------------------------- Algorithm 1
def alg1_single(x: NDArray, e: NDArray, r: NDArray, vr: NDArray, beta: ArrayLike, switch: Switch) -> NDArray:
    """Single-integrator law ``u-single-i``.

    ``u = -beta sgn(e) - (x - r) + vr``, with ``e = sum_j a_ij (x_i - x_j)``.

    Parameters
    ----------
    x, e, r, vr : ndarray, shape (..., p)
    beta : float or ndarray, shape (..., 1)
    switch : Switch

    Returns
    -------
    u : ndarray, shape (..., p)
    """
    # vr - (a + b) is -a - b + vr to the last bit (negation is exact) and one operation fewer.
    return vr - (beta * switch(e) + (x - r))


def alg1_double(
    x: NDArray,
    v: NDArray,
    e: NDArray,
    r: NDArray,
    vr: NDArray,
    ar: NDArray,
    beta: ArrayLike,
    switch: Switch,
) -> NDArray:
    """Double-integrator law ``u-double-i``.

    ``u = -beta sgn(e) - e - (x - r) - 2 (v - vr) + ar``.

    Parameters
    ----------
    x, v, e, r, vr, ar : ndarray, shape (..., p)
    beta : float or ndarray, shape (..., 1)
    switch : Switch

    Returns
    -------
    u : ndarray, shape (..., p)
    """
    return ar - (beta * switch(e) + e + (x - r) + 2.0 * (v - vr))  # the printed sum, negated exactly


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


def alg1_el_signals(
    x: NDArray, v: NDArray, e: NDArray, r: NDArray, vr: NDArray, ar: NDArray, beta: ArrayLike, switch: Switch
) -> tuple[NDArray, NDArray, NDArray]:
    """The componentwise signals of :func:`alg1_euler_lagrange`: ``(ups, nu, s)``.

    ``nu = -beta sgn(e) - (x - r) + vr``, ``ups = -(v - vr) + ar``, ``s = v - nu``.
    Elementwise, so it works on arrays (with a :class:`Switch`) or on one
    component's floats (with :meth:`Switch.scalar`), which is how an agent
    process with a point-mass plant calls it.
    """
    nu = vr - (beta * switch(e) + (x - r))  # = -beta sgn(e) - (x - r) + vr, bit for bit
    ups = ar - (v - vr)  # = -(v - vr) + ar exactly
    return ups, nu, v - nu


def alg1_el_input(y_theta: NDArray, s: NDArray, e: NDArray, alpha: ArrayLike) -> NDArray:
    """``u = Y theta_hat - alpha s - e`` from the regressor product ``y_theta``; elementwise."""
    return y_theta - alpha * s - e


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


def edge_gain_scalar(beta_i: float, beta_j: float) -> float:
    """:func:`edge_gain` of two floats, as ``np.maximum`` computes it (a NaN on either side wins).

    ``np.maximum`` on two floats costs about a microsecond, several times the
    rest of an agent's coupling term.
    """
    if beta_i >= beta_j or beta_i != beta_i:
        return beta_i
    return beta_j


def node_coupling(dz_sum: NDArray, beta: ArrayLike, switch: Switch) -> NDArray:
    """The paper's node-wise term ``beta_i sgn(sum_j a_ij (z_i - z_j))``, with ``z = p + q``.

    Parameters
    ----------
    dz_sum : ndarray, shape (..., p)
        ``sum_j a_ij ((p_i + q_i) - (p_j + q_j))``.
    beta : float or ndarray, shape (..., 1)
    switch : Switch

    Returns
    -------
    ndarray, shape (..., p)
    """
    return beta * switch(dz_sum)


def edge_coupling_terms(dz: NDArray, beta_ij: ArrayLike, switch: Switch) -> NDArray:
    """Per-edge terms ``beta_ij sgn(z_i - z_j)`` of the corrected, edge-wise coupling.

    Summed over agent i's neighbours they replace :func:`node_coupling`; since
    ``beta_ij = beta_ji`` and sgn is odd, the terms of an edge cancel and the sum
    of all filter inputs over the team is exactly zero.

    Parameters
    ----------
    dz : ndarray, shape (..., p)
        ``z_i - z_j`` for each directed edge.
    beta_ij : float or ndarray, shape (..., 1)
    switch : Switch

    Returns
    -------
    ndarray, shape (..., p)
    """
    return beta_ij * switch(dz)


def filter_derivative(
    p: NDArray,
    q: NDArray,
    coupling: NDArray,
    r: NDArray,
    vr: NDArray,
    ar: NDArray,
    kappa: ArrayLike,
) -> tuple[NDArray, NDArray]:
    """The filter ``filter-double-i``: ``p' = q``, ``q' = -coupling - kappa (p - r) - kappa (q - vr) + ar``.

    Parameters
    ----------
    p, q, coupling, r, vr, ar : ndarray, shape (..., p)
        ``coupling`` is the node-wise or the summed edge-wise term.
    kappa : float or ndarray, shape (..., 1)

    Returns
    -------
    p_dot, q_dot : ndarray, shape (..., p)
    """
    return q, -coupling - kappa * (p - r) - kappa * (q - vr) + ar


def alg2_single(x: NDArray, p: NDArray, q: NDArray, eta: ArrayLike, switch: Switch) -> NDArray:
    """Single-integrator tracking law ``ucontrol-single-i``: ``u = -eta sgn(x - p) + q``.

    Parameters
    ----------
    x, p, q : ndarray, shape (..., p)
    eta : float or ndarray, shape (..., 1)
    switch : Switch

    Returns
    -------
    u : ndarray, shape (..., p)
    """
    return q - eta * switch(x - p)


def alg2_double(
    x: NDArray, v: NDArray, p: NDArray, q: NDArray, q_dot: NDArray, eta: ArrayLike, switch: Switch
) -> NDArray:
    """Double-integrator tracking law ``ucontrol-double-i``.

    ``u = -eta sgn((x - p) + (v - q)) - eta (x - p) - eta (v - q) + q'``.

    Parameters
    ----------
    x, v, p, q, q_dot : ndarray, shape (..., p)
    eta : float or ndarray, shape (..., 1)
    switch : Switch

    Returns
    -------
    u : ndarray, shape (..., p)
    """
    ex, ev = x - p, v - q
    return q_dot - (eta * switch(ex + ev) + eta * ex + eta * ev)  # the printed sum, negated exactly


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


def alg2_el_signals(
    x: NDArray, v: NDArray, p: NDArray, q: NDArray, q_dot: NDArray, mu: ArrayLike
) -> tuple[NDArray, NDArray, NDArray]:
    """The componentwise signals of :func:`alg2_euler_lagrange`: ``(s, chi, psi)``.

    ``s = mu (x - p) + (v - q)``, ``chi = mu (q - v) + q'``, ``psi = mu (p - x) + q``;
    elementwise, so it works on arrays or on one component's floats.
    """
    return mu * (x - p) + (v - q), mu * (q - v) + q_dot, mu * (p - x) + q


def alg2_el_input(y_theta: NDArray, s: NDArray, alpha: ArrayLike) -> NDArray:
    """``u = Y theta_hat - alpha s`` from the regressor product ``y_theta``; elementwise."""
    return y_theta - alpha * s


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


def auto_eps(dt: float, stiffest_gain: float) -> float:
    """Smallest boundary-layer width that keeps the explicit Euler step stable, with a margin.

    Inside the layer ``z' = -(k / eps) z`` for the stiffest sign site, whose
    gain ``k`` includes the coupling graph's largest Laplacian eigenvalue. Forward
    Euler multiplies that mode by ``1 - dt k / eps``, which is stable only for
    ``dt k / eps < 2``. We take ``dt k / eps = AUTO_EPS_STEP_RATIO = 1.6``: a 25 %
    margin for the time variation of state-based gains and the coupling between
    sites. (On the paper's example at dt = 1e-3 the step diverges below
    eps = 0.17-0.23 and this picks 0.29.) A narrower layer tracks more closely,
    so the smallest stable width is the one to want.

    Parameters
    ----------
    dt : float
        Step size, > 0.
    stiffest_gain : float
        ``k`` of the stiffest site, > 0.
    """
    return float(dt * stiffest_gain / AUTO_EPS_STEP_RATIO)
