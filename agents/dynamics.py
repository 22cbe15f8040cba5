"""Plants: single-integrator, double-integrator and Euler-Lagrange agents.

Pure functions and frozen parameter dataclasses; no I/O. Every function works on
one agent (``x`` of shape ``(p,)``) or on a stack of agents (``(..., p)``), with
plant parameters that are floats or arrays broadcasting against the leading
axes, so the in-process engine and an agent process share the same arithmetic.

Euler-Lagrange plants implement ``M(x) x'' + C(x, v) v + g(x) = u`` behind one
interface (``M``, ``C``, ``g``, regressor ``Y`` with
``M chi + C psi + g = Y(x, v, chi, psi) theta``). Two models are provided: the
paper's point mass ``m x'' + c x' = u`` and the planar two-link arm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

KINDS = ("single", "double", "euler-lagrange")
EL_MODELS = ("point-mass", "two-link-arm")


def single_rhs(u: NDArray) -> NDArray:
    """Velocity of a single integrator ``x' = u``; shape as ``u``, (..., p)."""
    return u


def double_rhs(v: NDArray, u: NDArray) -> tuple[NDArray, NDArray]:
    """Return ``(x', v') = (v, u)`` of a double integrator; shapes (..., p)."""
    return v, u


class EulerLagrangePlant(Protocol):
    """What the controllers and the engine need from an Euler-Lagrange model."""

    n_theta: int

    @property
    def theta(self) -> NDArray:
        """True parameter vector, shape (..., n_theta); unknown to the controller."""
        ...

    def M(self, x: NDArray) -> NDArray:
        """Inertia matrix, shape (..., p, p)."""
        ...

    def C(self, x: NDArray, v: NDArray) -> NDArray:
        """Coriolis/centrifugal matrix, shape (..., p, p)."""
        ...

    def g(self, x: NDArray) -> NDArray:
        """Gravity vector, shape (..., p)."""
        ...

    def Y(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray) -> NDArray:
        """Regressor, shape (..., p, n_theta)."""
        ...

    def Y_theta(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, theta: NDArray) -> NDArray:
        """``Y(x, v, chi, psi) @ theta``, shape (..., p)."""
        ...

    def Yt_s(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, s: NDArray) -> NDArray:
        """``Y(x, v, chi, psi).T @ s``, shape (..., n_theta)."""
        ...

    def acceleration(self, x: NDArray, v: NDArray, u: NDArray) -> NDArray:
        """``x'' = M^-1 (u - C v - g)``, shape (..., p)."""
        ...


@dataclass(frozen=True)
class PointMass:
    """The paper's example plant ``m x'' + c x' = u`` in any dimension p.

    ``theta = [m, c]``, ``Y(x, v, chi, psi) = [chi, psi]`` (a p x 2 matrix).

    Parameters
    ----------
    m, c : float or ndarray broadcasting against the leading axes of the state
        Mass (> 0) and viscous damping.
    """

    m: ArrayLike
    c: ArrayLike
    n_theta: int = 2

    @property
    def theta(self) -> NDArray:
        """``[m, c]``, shape (..., 2)."""
        return np.stack(np.broadcast_arrays(np.asarray(self.m, float), np.asarray(self.c, float)), -1)

    def __post_init__(self) -> None:
        """Cache m and c shaped (..., 1) so the hot loop broadcasts them without reshaping."""
        object.__setattr__(self, "_m1", np.asarray(self.m, float)[..., None])
        object.__setattr__(self, "_c1", np.asarray(self.c, float)[..., None])
        if np.ndim(self.m) == 0 and np.ndim(self.c) == 0:  # one agent's plant: its float methods may be used
            object.__setattr__(self, "_mc_floats", (float(self.m), float(self.c)))  # type: ignore[arg-type]

    def _mc(self) -> tuple[NDArray, NDArray]:
        return self._m1, self._c1  # type: ignore[attr-defined]

    def M(self, x: NDArray) -> NDArray:
        """``m I``, shape (..., p, p)."""
        m, _ = self._mc()
        eye = np.eye(x.shape[-1])
        return m[..., None] * np.broadcast_to(eye, x.shape[:-1] + eye.shape)

    def C(self, x: NDArray, v: NDArray) -> NDArray:
        """``c I``, shape (..., p, p)."""
        _, c = self._mc()
        eye = np.eye(x.shape[-1])
        return c[..., None] * np.broadcast_to(eye, x.shape[:-1] + eye.shape)

    def g(self, x: NDArray) -> NDArray:
        """Zero: the point mass moves in a horizontal plane."""
        return np.zeros_like(x)

    def Y(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray) -> NDArray:
        """``[chi, psi]``, shape (..., p, 2)."""
        return np.stack([chi, psi], axis=-1)

    def Y_theta(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, theta: NDArray) -> NDArray:
        """``chi theta_0 + psi theta_1`` (the product ``Y theta`` without forming Y)."""
        return chi * theta[..., 0:1] + psi * theta[..., 1:2]

    def Yt_s(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, s: NDArray) -> NDArray:
        """``[chi . s, psi . s]``, shape (..., 2)."""
        return np.concatenate((_dot_last(chi, s), _dot_last(psi, s)), -1)

    def acceleration(self, x: NDArray, v: NDArray, u: NDArray) -> NDArray:
        """``(u - c v) / m``, shape (..., p)."""
        return (u - self._c1 * v) / self._m1  # type: ignore[attr-defined]

    # One agent's plant on lists of floats: what an agent process steps with (a numpy call on a
    # 2-vector costs more than its arithmetic). The same operations in the same order as the
    # array methods above, so bit for bit their results; only for a plant of one agent.
    def Y_theta_floats(self, chi: list[float], psi: list[float], theta: list[float]) -> list[float]:
        """:meth:`Y_theta` of one agent, component by component."""
        t0, t1 = theta
        return [a * t0 + b * t1 for a, b in zip(chi, psi, strict=True)]

    def Yt_s_floats(self, chi: list[float], psi: list[float], s: list[float]) -> list[float]:
        """:meth:`Yt_s` of one agent: ``[chi . s, psi . s]``, summed in component order."""
        return [_dot_floats(chi, s), _dot_floats(psi, s)]

    def acceleration_floats(self, v: list[float], u: list[float]) -> list[float]:
        """:meth:`acceleration` of one agent, component by component."""
        m, c = self._mc_floats  # type: ignore[attr-defined]
        return [(uc - c * vc) / m for uc, vc in zip(u, v, strict=True)]


@dataclass(frozen=True)
class TwoLinkArm:
    """Planar two-link revolute arm in a vertical plane; ``x`` are the joint angles (p = 2).

    The standard five-parameter linear parameterisation (Spong, Hutchinson and
    Vidyasagar, *Robot Modeling and Control*, sec. 9.3):

    - theta_1 = m1 lc1^2 + m2 (l1^2 + lc2^2) + I1 + I2
    - theta_2 = m2 l1 lc2
    - theta_3 = m2 lc2^2 + I2
    - theta_4 = m1 lc1 + m2 l1
    - theta_5 = m2 lc2

    Parameters
    ----------
    m1, m2 : float or ndarray
        Link masses.
    l1 : float or ndarray
        Length of link 1.
    lc1, lc2 : float or ndarray
        Distance of each link's centre of mass from its joint.
    I1, I2 : float or ndarray
        Link inertias about their centres of mass.
    g0 : float
        Gravitational acceleration (0 for a horizontal arm).
    """

    m1: ArrayLike = 1.0
    m2: ArrayLike = 1.0
    l1: ArrayLike = 1.0
    lc1: ArrayLike = 0.5
    lc2: ArrayLike = 0.5
    I1: ArrayLike = 0.1
    I2: ArrayLike = 0.1
    g0: float = 9.81
    n_theta: int = 5

    @property
    def theta(self) -> NDArray:
        """The five grouped parameters, shape (..., 5)."""
        m1, m2, l1, lc1, lc2, i1, i2 = np.broadcast_arrays(
            *(np.asarray(a, float) for a in (self.m1, self.m2, self.l1, self.lc1, self.lc2, self.I1, self.I2))
        )
        return np.stack(
            [
                m1 * lc1**2 + m2 * (l1**2 + lc2**2) + i1 + i2,
                m2 * l1 * lc2,
                m2 * lc2**2 + i2,
                m1 * lc1 + m2 * l1,
                m2 * lc2,
            ],
            axis=-1,
        )

    def M(self, x: NDArray) -> NDArray:
        """Inertia matrix, shape (..., 2, 2)."""
        th = self.theta
        c2 = np.cos(x[..., 1])
        m11 = th[..., 0] + 2 * th[..., 1] * c2
        m12 = th[..., 2] + th[..., 1] * c2
        m22 = np.broadcast_to(th[..., 2], m11.shape)
        return np.stack([np.stack([m11, m12], -1), np.stack([m12, m22], -1)], -2)

    def C(self, x: NDArray, v: NDArray) -> NDArray:
        """Coriolis matrix (Christoffel form, so ``M' - 2C`` is skew), shape (..., 2, 2)."""
        th2 = self.theta[..., 1]
        h = th2 * np.sin(x[..., 1])
        q1d, q2d = v[..., 0], v[..., 1]
        zero = np.zeros_like(h * q1d)
        return np.stack([np.stack([-h * q2d, -h * (q1d + q2d)], -1), np.stack([h * q1d, zero], -1)], -2)

    def g(self, x: NDArray) -> NDArray:
        """Gravity torques, shape (..., 2)."""
        th = self.theta
        c1 = np.cos(x[..., 0])
        c12 = np.cos(x[..., 0] + x[..., 1])
        return np.stack([th[..., 3] * self.g0 * c1 + th[..., 4] * self.g0 * c12, th[..., 4] * self.g0 * c12], -1)

    def Y(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray) -> NDArray:
        """Regressor with ``M chi + C psi + g = Y theta``, shape (..., 2, 5)."""
        c2, s2 = np.cos(x[..., 1]), np.sin(x[..., 1])
        c1, c12 = np.cos(x[..., 0]), np.cos(x[..., 0] + x[..., 1])
        q1d, q2d = v[..., 0], v[..., 1]
        a1, a2 = chi[..., 0], chi[..., 1]
        b1, b2 = psi[..., 0], psi[..., 1]
        zero = np.zeros_like(a1 * c2)
        row1 = [
            a1 + zero,
            c2 * (2 * a1 + a2) - s2 * (q2d * b1 + (q1d + q2d) * b2),
            a2 + zero,
            self.g0 * c1 + zero,
            self.g0 * c12 + zero,
        ]
        row2 = [zero, c2 * a1 + s2 * q1d * b1, a1 + a2 + zero, zero, self.g0 * c12 + zero]
        return np.stack([np.stack(row1, -1), np.stack(row2, -1)], -2)

    def Y_theta(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, theta: NDArray) -> NDArray:
        """``Y theta``, shape (..., 2)."""
        return np.einsum("...ij,...j->...i", self.Y(x, v, chi, psi), theta)

    def Yt_s(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, s: NDArray) -> NDArray:
        """``Y^T s``, shape (..., 5)."""
        return np.einsum("...ij,...i->...j", self.Y(x, v, chi, psi), s)

    def acceleration(self, x: NDArray, v: NDArray, u: NDArray) -> NDArray:
        """Joint accelerations ``M^-1 (u - C v - g)``, shape (..., 2)."""
        rhs = u - np.einsum("...ij,...j->...i", self.C(x, v), v) - self.g(x)
        return np.linalg.solve(self.M(x), rhs[..., None])[..., 0]


def _dot_last(a: NDArray, b: NDArray) -> NDArray:
    """``sum_k a_k b_k`` over the last axis, keeping it (shape (..., 1)), summed in component order."""
    return sum_last(a * b)


def _dot_floats(a: list[float], b: list[float]) -> float:
    """:func:`_dot_last` of two lists of floats: the products summed in component order."""
    acc = a[0] * b[0]
    for k in range(1, len(a)):
        acc = acc + a[k] * b[k]
    return acc


def sum_last(a: NDArray) -> NDArray:
    """``a[..., 0] + a[..., 1] + ...`` in that order, keeping the last axis: shape (..., 1).

    For the 2 or 3 components of a position this beats a numpy reduction several
    times over, and the order of the additions is fixed (an agent process sums
    the same way).
    """
    p = a.shape[-1]
    acc = a[..., 0:1] if p == 1 else a[..., 0:1] + a[..., 1:2]
    for k in range(2, p):
        acc += a[..., k : k + 1]
    return acc


def el_plant(model: str, params: dict[str, ArrayLike]) -> PointMass | TwoLinkArm:
    """Build an Euler-Lagrange plant from its model name and parameters.

    Parameters
    ----------
    model : {"point-mass", "two-link-arm"}
    params : dict
        Keyword arguments of :class:`PointMass` or :class:`TwoLinkArm`.
    """
    if model == "point-mass":
        return PointMass(**params)  # type: ignore[arg-type]
    if model == "two-link-arm":
        return TwoLinkArm(**params)  # type: ignore[arg-type]
    raise ValueError(f"unknown Euler-Lagrange model {model!r}; allowed: {', '.join(EL_MODELS)}")
