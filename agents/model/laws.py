r"""The paper's equations, once, as functions of plain floats.

Rahili and Ren, "Heterogeneous Distributed Average Tracking": Algorithm 1's
laws, Algorithm 2's filter and tracking laws, and the Euler-Lagrange plants
(the paper's point mass ``m x'' + c x' = u`` and the planar two-link arm).
Equation labels in the docstrings are the paper's ``\label`` names.

Every function here is written on Python floats with operators, ``math`` and
loops over components, and nothing else, so that the same code runs three ways:

- an agent process calls it as plain Python, one component at a time;
- the in-process engine compiles it (``sim/engine/compiled.py`` clones each
  function with :func:`bind`, so that a law calling another law calls its
  compiled twin, and hands the clones to numba);
- :mod:`agents.model.controllers` and :mod:`agents.model.plants` clone it with numpy in
  place of ``math`` for their array forms (whole stacks of agents at once).

The agent process never imports numba; this module imports only ``math`` and
``types``.

``sw`` is the switch in force, the discontinuity of the laws: a float, the
boundary-layer width ``eps`` of ``sat(z) = clip(z / eps, -1, 1)``, or 0 for the
paper's sign function ``sgn`` (with ``sgn(0) = 0``). The array clones take a
callable there instead (see :func:`bind`).

A component ``k`` of a vector argument is ``a[k]``: for floats a list, for the
engine an array row, for the array clones the component-first view of a stack.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable, Sequence
from typing import Any


# --------------------------------------------------------------------------- the switch
def switch(z: float, sw: float) -> float:
    """``sat(z) = clip(z / sw, -1, 1)`` when ``sw > 0``, else ``sgn(z)``; a NaN stays NaN.

    ``sat`` bounds ``z / sw`` below by -1 and then above by 1, as ``np.maximum``
    then ``np.minimum`` do; ``sgn`` maps both zeros to 0, as ``np.sign`` does.
    """
    if sw > 0.0:
        out = z / sw
        if out < -1.0:
            out = -1.0
        if out > 1.0:
            out = 1.0
        return out
    if z > 0.0:
        return 1.0
    if z < 0.0:
        return -1.0
    return z if z != z else 0.0  # NaN stays NaN


# --------------------------------------------------------------------------- Algorithm 1
def alg1_single(x: float, e: float, r: float, vr: float, beta: float, sw: Any) -> float:
    """Single-integrator law ``u-single-i``: ``u = -beta sgn(e) - (x - r) + vr``.

    ``e = sum_j a_ij (x_i - x_j)`` is the sensed relative position.
    """
    # vr - (a + b) is -a - b + vr to the last bit (negation is exact) and one operation fewer.
    return vr - (beta * switch(e, sw) + (x - r))


def alg1_double(x: float, v: float, e: float, r: float, vr: float, ar: float, beta: float, sw: Any) -> float:
    """Double-integrator law ``u-double-i``: ``u = -beta sgn(e) - e - (x - r) - 2 (v - vr) + ar``."""
    return ar - (beta * switch(e, sw) + e + (x - r) + 2.0 * (v - vr))  # the printed sum, negated exactly


def alg1_el_signals(
    x: float, v: float, e: float, r: float, vr: float, ar: float, beta: float, sw: Any
) -> tuple[float, float, float]:
    """Componentwise signals of the Euler-Lagrange law ``u-euler-nofliter``: ``(ups, nu, s)``.

    ``nu = -beta sgn(e) - (x - r) + vr`` (reference velocity), ``ups = -(v - vr) + ar``
    (nu' almost everywhere), ``s = v - nu``. The input is then
    ``u = Y(x, v, ups, nu) theta_hat - alpha s - e`` (:func:`alg1_el_input`) and
    the adaptation ``theta_hat' = -Y(x, v, ups, nu)^T s`` (:func:`adapt`).
    """
    nu = vr - (beta * switch(e, sw) + (x - r))  # = -beta sgn(e) - (x - r) + vr, bit for bit
    ups = ar - (v - vr)  # = -(v - vr) + ar exactly
    return ups, nu, v - nu


def alg1_el_input(y_theta: float, s: float, e: float, alpha: float) -> float:
    """``u = Y theta_hat - alpha s - e`` of ``u-euler-nofliter``, from the regressor product ``y_theta``."""
    return y_theta - alpha * s - e


# --------------------------------------------------------------------------- Algorithm 2
def edge_gain(beta_i: float, beta_j: float) -> float:
    """Edge-wise gain ``beta_ij = max(beta_i, beta_j)``, as ``np.maximum`` computes it (a NaN on either side wins)."""
    if beta_i >= beta_j or beta_i != beta_i:
        return beta_i
    return beta_j


def node_coupling(dz_sum: float, beta: float, sw: Any) -> float:
    """The paper's node-wise term ``beta_i sgn(sum_j a_ij (z_i - z_j))``, with ``z = p + q``."""
    return beta * switch(dz_sum, sw)


def edge_coupling_term(dz: float, beta_ij: float, sw: Any) -> float:
    """One edge's term ``beta_ij sgn(z_i - z_j)`` of the corrected, edge-wise coupling.

    Summed over agent i's neighbours it replaces :func:`node_coupling`; since
    ``beta_ij = beta_ji`` and sgn is odd, the terms of an edge cancel and the sum
    of all filter inputs over the team is exactly zero.
    """
    return beta_ij * switch(dz, sw)


def filter_derivative(
    p: float, q: float, coupling: float, r: float, vr: float, ar: float, kappa: float
) -> tuple[float, float]:
    """The filter ``filter-double-i``: ``p' = q``, ``q' = -coupling - kappa (p - r) - kappa (q - vr) + ar``.

    ``coupling`` is the node-wise term or the sum of the edge-wise ones.
    """
    return q, -coupling - kappa * (p - r) - kappa * (q - vr) + ar


def alg2_single(x: float, p: float, q: float, eta: float, sw: Any) -> float:
    """Single-integrator tracking law ``ucontrol-single-i``: ``u = -eta sgn(x - p) + q``."""
    return q - eta * switch(x - p, sw)


def alg2_double(x: float, v: float, p: float, q: float, q_dot: float, eta: float, sw: Any) -> float:
    """Double-integrator tracking law ``ucontrol-double-i``.

    ``u = -eta sgn((x - p) + (v - q)) - eta (x - p) - eta (v - q) + q'``.
    """
    ex, ev = x - p, v - q
    return q_dot - (eta * switch(ex + ev, sw) + eta * ex + eta * ev)  # the printed sum, negated exactly


def alg2_el_signals(x: float, v: float, p: float, q: float, q_dot: float, mu: float) -> tuple[float, float, float]:
    """Componentwise signals of the tracking law ``ucontrol-euler-nofliter``: ``(s, chi, psi)``.

    ``s = mu (x - p) + (v - q)``, ``chi = mu (q - v) + q'``, ``psi = mu (p - x) + q``;
    then ``u = Y(x, v, chi, psi) theta_hat - alpha s`` (:func:`alg2_el_input`) and
    ``theta_hat' = -Y^T s``.
    """
    return mu * (x - p) + (v - q), mu * (q - v) + q_dot, mu * (p - x) + q


def alg2_el_input(y_theta: float, s: float, alpha: float) -> float:
    """``u = Y theta_hat - alpha s`` of ``ucontrol-euler-nofliter``, from the regressor product ``y_theta``."""
    return y_theta - alpha * s


# --------------------------------------------------------------------------- adaptation
def adapt(theta: float, yt_s: float, theta0: float, h: float, sigma: float) -> float:
    """One controller step ``h`` of one parameter estimate: ``theta_hat + h theta_hat'``.

    ``sigma == 0`` is the paper's gradient law ``theta_hat' = -(Y^T s)``; ``sigma > 0``
    is the fixed sigma-modification of Ioannou and Sun (Robust Adaptive Control,
    1996, section 8.5.2), ``theta_hat' = -(Y^T s) - sigma (theta_hat - theta0)``,
    which leaks the estimate towards its initial value ``theta0`` and so keeps it
    bounded under bounded disturbances (at the price of a bias of order sigma).
    """
    if sigma > 0.0:
        return theta + h * (-yt_s - sigma * (theta - theta0))
    return theta + h * -yt_s  # the gradient law, the same operations as before the option existed


# --------------------------------------------------------------------------- point mass
def dot(a: Sequence[float], b: Sequence[float]) -> float:
    """``sum_k a_k b_k``, the products summed in component order."""
    acc = a[0] * b[0]
    for k in range(1, len(a)):
        acc = acc + a[k] * b[k]
    return acc


def point_mass_y_theta(chi: float, psi: float, theta0: float, theta1: float) -> float:
    """One component of ``Y(x, v, chi, psi) theta`` of the point mass: ``chi theta_0 + psi theta_1``.

    ``theta = [m, c]`` and ``Y = [chi, psi]``, so ``M chi + C psi + g = m chi + c psi``;
    ``Y^T s = [chi . s, psi . s]`` is two :func:`dot` products.
    """
    return chi * theta0 + psi * theta1


def point_mass_acceleration(v: float, u: float, m: float, c: float) -> float:
    """One component of the point mass's ``x'' = (u - c v) / m``."""
    return (u - c * v) / m


# --------------------------------------------------------------------------- two-link arm
# The planar two-link arm of agents.model.plants.TwoLinkArm, in its grouped parameters
# theta_1..theta_5 (t1..t5); x1, x2 joint angles, v1, v2 their rates.
def arm_inertia(x2: float, t1: float, t2: float, t3: float) -> tuple[float, float, float]:
    """Inertia matrix ``M(x)``, as ``(m11, m12, m22)`` (it is symmetric)."""
    c2 = math.cos(x2)
    return t1 + 2.0 * t2 * c2, t3 + t2 * c2, t3


def arm_coriolis(x2: float, v1: float, v2: float, t2: float) -> tuple[float, float, float]:
    """Coriolis matrix ``C(x, v)`` in Christoffel form (``M' - 2C`` skew), as ``(c11, c12, c21)``; ``c22 = 0``."""
    h = t2 * math.sin(x2)
    return -h * v2, -h * (v1 + v2), h * v1


def arm_gravity(x1: float, x2: float, g0: float, t4: float, t5: float) -> tuple[float, float]:
    """Gravity torques ``g(x)``."""
    c12 = math.cos(x1 + x2)
    return t4 * g0 * math.cos(x1) + t5 * g0 * c12, t5 * g0 * c12


def arm_regressor(
    x1: float, x2: float, v1: float, v2: float, a1: float, a2: float, b1: float, b2: float, g0: float
) -> tuple[float, float, float, float, float, float, float, float]:
    """Regressor ``Y(x, v, chi, psi)`` with ``M chi + C psi + g = Y theta``; ``chi = (a1, a2)``, ``psi = (b1, b2)``.

    Returns its non-zero entries ``(y11, y12, y13, y14, y15, y22, y23, y25)``
    (``y21 = y24 = 0``).
    """
    c2, s2 = math.cos(x2), math.sin(x2)
    c1, c12 = math.cos(x1), math.cos(x1 + x2)
    y12 = c2 * (2.0 * a1 + a2) - s2 * (v2 * b1 + (v1 + v2) * b2)
    y22 = c2 * a1 + s2 * v1 * b1
    return a1, y12, a2, g0 * c1, g0 * c12, y22, a1 + a2, g0 * c12


def arm_y_theta(
    x1: float,
    x2: float,
    v1: float,
    v2: float,
    a1: float,
    a2: float,
    b1: float,
    b2: float,
    g0: float,
    t1: float,
    t2: float,
    t3: float,
    t4: float,
    t5: float,
) -> tuple[float, float]:
    """``Y(x, v, chi, psi) theta``, each row's products summed in parameter order."""
    y11, y12, y13, y14, y15, y22, y23, y25 = arm_regressor(x1, x2, v1, v2, a1, a2, b1, b2, g0)
    return y11 * t1 + y12 * t2 + y13 * t3 + y14 * t4 + y15 * t5, y22 * t2 + y23 * t3 + y25 * t5


def arm_yt_s(
    x1: float,
    x2: float,
    v1: float,
    v2: float,
    a1: float,
    a2: float,
    b1: float,
    b2: float,
    g0: float,
    s1: float,
    s2: float,
) -> tuple[float, float, float, float, float]:
    """``Y(x, v, chi, psi)^T s``, one entry per parameter."""
    y11, y12, y13, y14, y15, y22, y23, y25 = arm_regressor(x1, x2, v1, v2, a1, a2, b1, b2, g0)
    return y11 * s1, y12 * s1 + y22 * s2, y13 * s1 + y23 * s2, y14 * s1, y15 * s1 + y25 * s2


def arm_acceleration(
    x1: float,
    x2: float,
    v1: float,
    v2: float,
    u1: float,
    u2: float,
    g0: float,
    t1: float,
    t2: float,
    t3: float,
    t4: float,
    t5: float,
) -> tuple[float, float]:
    """Joint accelerations ``M^-1 (u - C v - g)``; M is symmetric positive definite, solved by Cramer's rule."""
    m11, m12, m22 = arm_inertia(x2, t1, t2, t3)
    c11, c12, c21 = arm_coriolis(x2, v1, v2, t2)
    g1, g2 = arm_gravity(x1, x2, g0, t4, t5)
    r1 = u1 - (c11 * v1 + c12 * v2) - g1
    r2 = u2 - c21 * v1 - g2
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


# --------------------------------------------------------------------------- clones
LAWS: tuple[Callable[..., Any], ...] = (
    switch,
    alg1_single,
    alg1_double,
    alg1_el_signals,
    alg1_el_input,
    edge_gain,
    node_coupling,
    edge_coupling_term,
    filter_derivative,
    alg2_single,
    alg2_double,
    alg2_el_signals,
    alg2_el_input,
    adapt,
    dot,
    point_mass_y_theta,
    point_mass_acceleration,
    arm_inertia,
    arm_coriolis,
    arm_gravity,
    arm_regressor,
    arm_y_theta,
    arm_yt_s,
    arm_acceleration,
)


def bind(wrap: Callable[[Callable[..., Any]], Any] | None = None, **names: Any) -> dict[str, Any]:
    """Every law of :data:`LAWS` cloned against new globals: ``names`` replace module names, laws call clones.

    Parameters
    ----------
    wrap : callable, optional
        Applied to each clone (``numba.njit`` in the engine); the wrapped clones
        are what the other clones call.
    **names
        Globals of the clones that differ from this module's: ``math`` (numpy
        for array forms) or a law itself (its replacement is used as is, not
        cloned; e.g. an array ``switch``).

    Returns
    -------
    dict
        Law name to its clone (wrapped), or to its replacement.
    """
    env = dict(globals())
    env.update(names)
    for fn in LAWS:
        if fn.__name__ in names:
            continue
        clone = types.FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, fn.__closure__)
        clone.__doc__, clone.__qualname__ = fn.__doc__, fn.__qualname__
        env[fn.__name__] = wrap(clone) if wrap is not None else clone
    return {fn.__name__: env[fn.__name__] for fn in LAWS}
