"""Plants: single-integrator, double-integrator and Euler-Lagrange agents, on stacks of agents.

Frozen parameter dataclasses; no I/O. The plant equations are written once, on
floats, in :mod:`agents.model.laws`; the array methods here are those functions cloned
with numpy for ``math`` (:func:`agents.model.laws.bind`), so they work on one agent
(``x`` of shape ``(p,)``) or on a stack of agents (``(..., p)``), with plant
parameters that are floats or arrays broadcasting against the leading axes.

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

from agents.model import laws

KINDS = ("single", "double", "euler-lagrange")
EL_MODELS = ("point-mass", "two-link-arm")
# The plant laws on arrays: component k of a vector is a[k] of its component-first view (see agents.model.laws).
_ARRAY = laws.bind(math=np)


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
        return _ARRAY["point_mass_y_theta"](chi, psi, theta[..., 0:1], theta[..., 1:2])

    def Yt_s(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, s: NDArray) -> NDArray:
        """``[chi . s, psi . s]``, shape (..., 2), summed in component order."""
        dot, sc = _ARRAY["dot"], _components(s)
        return np.stack((dot(_components(chi), sc), dot(_components(psi), sc)), -1)

    def acceleration(self, x: NDArray, v: NDArray, u: NDArray) -> NDArray:
        """``(u - c v) / m``, shape (..., p)."""
        return _ARRAY["point_mass_acceleration"](v, u, self._m1, self._c1)  # type: ignore[attr-defined]

    # One agent's plant on lists of floats, with the laws of agents.model.laws as an agent process calls them:
    # bit for bit the array methods' results; only for a plant of one agent.
    def Y_theta_floats(self, chi: list[float], psi: list[float], theta: list[float]) -> list[float]:
        """:meth:`Y_theta` of one agent, component by component."""
        t0, t1 = theta
        f = laws.point_mass_y_theta
        return [f(a, b, t0, t1) for a, b in zip(chi, psi, strict=True)]

    def Yt_s_floats(self, chi: list[float], psi: list[float], s: list[float]) -> list[float]:
        """:meth:`Yt_s` of one agent: ``[chi . s, psi . s]``, summed in component order."""
        return [laws.dot(chi, s), laws.dot(psi, s)]

    def acceleration_floats(self, v: list[float], u: list[float]) -> list[float]:
        """:meth:`acceleration` of one agent, component by component."""
        m, c = self._mc_floats  # type: ignore[attr-defined]
        f = laws.point_mass_acceleration
        return [f(vc, uc, m, c) for uc, vc in zip(u, v, strict=True)]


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
        m11, m12, m22 = np.broadcast_arrays(*_ARRAY["arm_inertia"](x[..., 1], th[..., 0], th[..., 1], th[..., 2]))
        return np.stack([np.stack([m11, m12], -1), np.stack([m12, m22], -1)], -2)

    def C(self, x: NDArray, v: NDArray) -> NDArray:
        """Coriolis matrix (Christoffel form, so ``M' - 2C`` is skew), shape (..., 2, 2)."""
        c11, c12, c21 = np.broadcast_arrays(
            *_ARRAY["arm_coriolis"](x[..., 1], v[..., 0], v[..., 1], self.theta[..., 1])
        )
        return np.stack([np.stack([c11, c12], -1), np.stack([c21, np.zeros_like(c11)], -1)], -2)

    def g(self, x: NDArray) -> NDArray:
        """Gravity torques, shape (..., 2)."""
        th = self.theta
        return np.stack(
            np.broadcast_arrays(*_ARRAY["arm_gravity"](x[..., 0], x[..., 1], self.g0, th[..., 3], th[..., 4])), -1
        )

    def Y(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray) -> NDArray:
        """Regressor with ``M chi + C psi + g = Y theta``, shape (..., 2, 5)."""
        y11, y12, y13, y14, y15, y22, y23, y25 = np.broadcast_arrays(
            *_ARRAY["arm_regressor"](*self._xvab(x, v, chi, psi))
        )
        zero = np.zeros_like(y11)
        row1, row2 = [y11, y12, y13, y14, y15], [zero, y22, y23, zero, y25]
        return np.stack([np.stack(row1, -1), np.stack(row2, -1)], -2)

    def Y_theta(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, theta: NDArray) -> NDArray:
        """``Y theta``, shape (..., 2)."""
        out = _ARRAY["arm_y_theta"](*self._xvab(x, v, chi, psi), *_components(theta))
        return np.stack(np.broadcast_arrays(*out), -1)

    def Yt_s(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray, s: NDArray) -> NDArray:
        """``Y^T s``, shape (..., 5)."""
        out = _ARRAY["arm_yt_s"](*self._xvab(x, v, chi, psi), s[..., 0], s[..., 1])
        return np.stack(np.broadcast_arrays(*out), -1)

    def acceleration(self, x: NDArray, v: NDArray, u: NDArray) -> NDArray:
        """Joint accelerations ``M^-1 (u - C v - g)``, shape (..., 2)."""
        xv = (x[..., 0], x[..., 1], v[..., 0], v[..., 1], u[..., 0], u[..., 1])
        return np.stack(np.broadcast_arrays(*_ARRAY["arm_acceleration"](*xv, self.g0, *_components(self.theta))), -1)

    def _xvab(self, x: NDArray, v: NDArray, chi: NDArray, psi: NDArray) -> tuple:
        """The regressor's leading arguments: components of x, v, chi, psi, then g0."""
        return x[..., 0], x[..., 1], v[..., 0], v[..., 1], chi[..., 0], chi[..., 1], psi[..., 0], psi[..., 1], self.g0


def _components(a: NDArray) -> NDArray:
    """The component-first view of a stack (..., p): ``[k]`` is component k of every agent."""
    return np.moveaxis(np.asarray(a, dtype=float), -1, 0)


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
