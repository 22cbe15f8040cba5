"""One agent, stepped alone: its state and one forward-Euler step from what it received.

This is the agent process's arithmetic, with no I/O: a :class:`AgentStepper` holds
one agent's state (x, v, theta_hat and, under Algorithm 2, the filter p, q) and
advances it by one step from its own state, its own reference and the neighbour
values of that step, calling the laws and plant equations of :mod:`agents.model.laws`
that the in-process engine (``sim/engine/``) compiles and calls on its stacks
of agents. Its conventions are the engine's, so a lockstep run
of stepper-per-agent reproduces the engine to rounding:

- t_k = k dt; every state is updated at once from the values of step k;
- a single integrator's velocity is the input it applied;
- neighbour sums run over the neighbours in ascending id order, difference first
  (``e_i = sum_j (x_i - x_j)``), summed one after the other;
- Algorithm 2: z = p + q, ``beta_i = filter_gain(r_i, vr_i, ar_i, eta_i, gamma_i)``
  at t_k; the edge-wise coupling ``sum_j edge_gain(beta_i, beta_j) switch(z_i - z_j)``
  takes beta_j from neighbour j's filter message of step k; the node-wise one is
  ``beta_i switch(sum_j (z_i - z_j))``; filter p(0) = x(0), q(0) = 0;
- a neighbour given as None (its link is not active: nothing held yet, or stale)
  contributes a term of zeros, in its place in the sum.

Control period (``spec.period`` P, ``spec.offset`` O): the law runs only at the
update steps k >= O, (k - O) % P == 0, from the state and the neighbour values of
that step; its input u (a single integrator's velocity command, a double
integrator's acceleration, an Euler-Lagrange agent's torque) is held until the
next update (0 before the first), and the controller states (theta_hat, the
filter p, q) advance by ``h = P dt`` times their rates at each update only. The
plant integrates every step with dt and the held input. With P = 1, O = 0 this is
the plain Euler step of every state (``1.0 * dt == dt``).

The reference and the filter gain are evaluated in chunks of steps with the same
vectorised functions the engine uses (:func:`agents.model.references.evaluate_bank`).

The state is held as Python floats, one per component, and the laws are called
on floats component by component. The engine runs the same functions compiled,
without fast-math, and IEEE arithmetic is the same in both, so the result is bit
for bit the engine's; floats rather than numpy because an agent process steps
once per message round trip, where a few dozen numpy calls on 2-vectors would
cost more than the messaging itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from agents.model import controllers, laws
from agents.model.plants import TwoLinkArm
from agents.model.references import bank_of, evaluate_bank
from agents.model.spec import AgentSpec

_CHUNK = 4096
DIVERGED_ABS = 1e8
# The quantities a divergence is found in, by their code (the engine's and the agent file's).
QUANTITIES = ("x", "v", "theta_hat", "p", "q")


class NeighbourFilter(NamedTuple):
    """What Algorithm 2 uses of a neighbour: its filter state and gain at step k.

    Attributes
    ----------
    p, q : sequence of float, length p
    beta : float
    """

    p: Sequence[float]
    q: Sequence[float]
    beta: float


class AgentStepper:
    """State of one agent and its forward-Euler step.

    Parameters
    ----------
    spec : AgentSpec
    dt : float
        Step size.

    Attributes
    ----------
    k : int
        Index of the next step (the state is at t_k = k dt).
    x, v : list of float, length p
    theta_hat : list of float, length n_theta
        Empty unless the agent is Euler-Lagrange.
    p, q : list of float, length p, or None
        Algorithm 2's filter; None under Algorithm 1.
    last_e : list of float, length p
        Algorithm 1's ``e_i`` of the last update (what the agent's sensor saw).
    u : list of float, length p
        The input held since the last update (zeros before the first).
    h : float
        The controller's step ``period * dt``.
    updates : bool
        Whether the control updates (and the agent publishes) at the current step.
    """

    def __init__(self, spec: AgentSpec, dt: float) -> None:
        self.spec = spec
        self.dt = float(dt)
        self.k = 0
        self.x = [float(c) for c in spec.x0]
        self.v = [float(c) for c in spec.v0]
        self.theta_hat = [float(c) for c in spec.theta_hat0]
        self._theta0 = list(self.theta_hat)  # the sigma-modification leaks towards the initial estimate
        self._leak = spec.options.leak
        self.p = list(self.x) if spec.algorithm == 2 else None
        self.q = [0.0] * len(self.x) if spec.algorithm == 2 else None
        g = spec.gains
        self._beta, self._alpha, self._eta = g.beta, g.alpha, g.eta
        self._kappa, self._gamma, self._mu = g.kappa, g.gamma, g.mu
        self._w = spec.options.switch.width
        self._edge = spec.options.coupling == "edge"
        self._bank = bank_of([spec.reference])
        self._chunk_start = 0
        self._chunk_len = 0
        self._R: list = []
        self._VR: list = []
        self._AR: list = []
        self._BT: list = []
        self.last_e = [0.0] * len(self.x)
        self.u = [0.0] * len(self.x)
        self.h = float(spec.period) * self.dt
        self._plane = len(self.x) == 2  # the plane's steps written out per component (the same operations)
        self._every_step = spec.period == 1 and spec.offset == 0
        self.updates = spec.updates_at(0)
        # The plant's true parameters as floats: (m, c) of a point mass, (g0, theta_1..theta_5) of an arm.
        plant = spec.plant
        self._arm = isinstance(plant, TwoLinkArm)
        self._plant: tuple[float, ...] = ()
        if self._arm:
            self._plant = (float(plant.g0), *plant.theta.tolist())  # type: ignore[union-attr]
        elif plant is not None:
            self._plant = (float(plant.m), float(plant.c))  # type: ignore[arg-type]
        # The first chunk of reference now, not in the first step: a realtime agent's step 0 has one period
        # for its work like any other (the values are the same whenever a chunk is evaluated).
        self._locate(0)

    # ------------------------------------------------------------------ reference
    @property
    def dim(self) -> int:
        """Dimension p of the position."""
        return len(self.x)

    @property
    def t(self) -> float:
        """Time of the current state, ``k dt``."""
        return self.k * self.dt

    def reference(self, k: int | None = None) -> tuple[list[float], list[float], list[float]]:
        """``(r, vr, ar)`` at t_k (default: the current step), each a list of p floats."""
        c = self._locate(self.k if k is None else k)
        R, VR, AR = self._R, self._VR, self._AR
        if len(R) == 2:  # the plane: no comprehension (a third of the cost)
            return [R[0][c], R[1][c]], [VR[0][c], VR[1][c]], [AR[0][c], AR[1][c]]
        return [a[c] for a in R], [a[c] for a in VR], [a[c] for a in AR]

    def filter_gain(self, k: int | None = None) -> float:
        """Algorithm 2's state-based gain beta_i at t_k (default: the current step)."""
        c = self._locate(self.k if k is None else k)
        return self._BT[c]

    def _locate(self, k: int) -> int:
        c = k - self._chunk_start
        if 0 <= c < self._chunk_len:
            return c
        tc = (k + np.arange(_CHUNK)) * self.dt
        R, VR, AR = evaluate_bank(self._bank, tc)  # (CHUNK, 1, p), as the engine evaluates its bank
        # One list of CHUNK floats per component: a list per step (3 CHUNK small lists, kept for the chunk) cost
        # four times as much to build, and the garbage collector's full passes went through them all.
        self._R, self._VR, self._AR = R[:, 0].T.tolist(), VR[:, 0].T.tolist(), AR[:, 0].T.tolist()
        if self.spec.algorithm == 2:
            self._BT = controllers.filter_gain(R, VR, AR, self._eta, self._gamma)[:, 0, 0].tolist()
        self._chunk_start, self._chunk_len = k, _CHUNK
        return 0

    # ------------------------------------------------------------------ state
    def restore(
        self,
        k: int,
        x: Sequence[float],
        v: Sequence[float],
        theta_hat: Sequence[float],
        p: Sequence[float] | None = None,
        q: Sequence[float] | None = None,
    ) -> None:
        """Put the agent at step ``k`` with the given state (a rejoining agent resumes from its last sample)."""
        self.k = int(k)
        self.x, self.v, self.theta_hat = [float(c) for c in x], [float(c) for c in v], [float(c) for c in theta_hat]
        if self.spec.algorithm == 2:
            self.p = [float(c) for c in (p if p is not None else x)]
            self.q = [float(c) for c in (q if q is not None else [0.0] * len(self.x))]
        self.updates = self.spec.updates_at(self.k)

    def diverged(self, limit: float = DIVERGED_ABS) -> bool:
        """Whether any state is non-finite or above ``limit`` in magnitude (the engine's test)."""
        states = [self.x, self.v, self.theta_hat] + ([self.p, self.q] if self.p is not None else [])
        return any(not math.isfinite(c) or abs(c) > limit for arr in states for c in arr)  # type: ignore[union-attr]

    # ------------------------------------------------------------------ steps
    def _integrate(self) -> None:
        """One Euler step of the plant with dt and the held input, from step k's state."""
        dt, x, v, u = self.dt, self.x, self.v, self.u
        kind = self.spec.kind
        if kind == "single":
            self.v = u  # a single integrator's velocity is its input
            self.x = [x[0] + dt * u[0], x[1] + dt * u[1]] if self._plane else [a + dt * b for a, b in zip(x, u)]
            return
        if kind == "double":
            acc = u
        elif self._arm:
            acc = list(laws.arm_acceleration(x[0], x[1], v[0], v[1], u[0], u[1], *self._plant))
        else:
            m, c = self._plant
            f = laws.point_mass_acceleration
            acc = [f(vc, uc, m, c) for vc, uc in zip(v, u)]
        if self._plane:
            self.x = [x[0] + dt * v[0], x[1] + dt * v[1]]
            self.v = [v[0] + dt * acc[0], v[1] + dt * acc[1]]
            return
        self.x = [a + dt * b for a, b in zip(x, v)]
        self.v = [a + dt * b for a, b in zip(v, acc)]

    def _regressor(self, chi: list[float], psi: list[float], s: list[float]) -> tuple[list[float], list[float]]:
        """``Y(x, v, chi, psi) theta_hat`` and ``Y(x, v, chi, psi)^T s`` of the agent's plant."""
        th = self.theta_hat
        if self._arm:
            x, v = self.x, self.v
            args = (x[0], x[1], v[0], v[1], chi[0], chi[1], psi[0], psi[1], self._plant[0])
            return list(laws.arm_y_theta(*args, *th)), list(laws.arm_yt_s(*args, s[0], s[1]))
        t0, t1 = th
        f = laws.point_mass_y_theta
        return [f(a, b, t0, t1) for a, b in zip(chi, psi)], [laws.dot(chi, s), laws.dot(psi, s)]

    def _adapt(self, yt_s: Sequence[float]) -> None:
        """Advance an Euler-Lagrange agent's estimate by one controller step from ``Y^T s`` (:func:`laws.adapt`)."""
        h, th0, leak, f = self.h, self._theta0, self._leak, laws.adapt
        self.theta_hat = [f(a, b, c, h, leak) for a, b, c in zip(self.theta_hat, yt_s, th0)]

    def step_alg1(self, neighbour_x: Sequence[Sequence[float] | None] = ()) -> None:
        """One base step under Algorithm 1: the law if the agent updates now, then the plant.

        Parameters
        ----------
        neighbour_x : sequence of (sequence of float or None)
            What the agent holds of each neighbour's position at t_k (measurement
            noise included), in ascending id order; None for a neighbour whose link
            is not active. Read only at an update step.
        """
        if self.updates:
            self._law_alg1(neighbour_x)
        self._integrate()
        self._next()

    def _law_alg1(self, neighbour_x: Sequence[Sequence[float] | None]) -> None:
        x, v = self.x, self.v
        r, vr, ar = self.reference()
        e: list[float] | None = None
        for xj in neighbour_x:
            d = [0.0] * len(x) if xj is None else [a - b for a, b in zip(x, xj)]
            e = d if e is None else [a + b for a, b in zip(e, d)]
        if e is None:
            e = [0.0] * len(x)
        self.last_e = e
        kind, beta, w = self.spec.kind, self._beta, self._w
        if kind == "single":
            f = laws.alg1_single
            self.u = [f(*c, beta, w) for c in zip(x, e, r, vr)]
        elif kind == "double":
            f = laws.alg1_double
            self.u = [f(*c, beta, w) for c in zip(x, v, e, r, vr, ar)]
        else:
            f = laws.alg1_el_signals
            ups, nu, s = (list(c) for c in zip(*[f(*c, beta, w) for c in zip(x, v, e, r, vr, ar)]))
            y_theta, yt_s = self._regressor(ups, nu, s)
            inp, alpha = laws.alg1_el_input, self._alpha
            self.u = [inp(*c, alpha) for c in zip(y_theta, s, e)]
            self._adapt(yt_s)

    def step_alg2(self, neighbours: Sequence[NeighbourFilter | None] = ()) -> None:
        """One base step under Algorithm 2: filter and tracking law if the agent updates now, then the plant.

        Parameters
        ----------
        neighbours : sequence of (NeighbourFilter or None)
            ``(p_j, q_j, beta_j)`` of the message the agent holds of each neighbour
            at t_k, in ascending id order (any object with those attributes, e.g. a
            :class:`agents.wire.messages.FilterRecord`); None for a neighbour whose link
            is not active. Read only at an update step.
        """
        if self.updates:
            p_new, q_new = self._law_alg2(neighbours)
            self._integrate()
            self.p, self.q = p_new, q_new
        else:
            self._integrate()
        self._next()

    def _next(self) -> None:
        self.k += 1
        if not self._every_step:
            self.updates = self.spec.updates_at(self.k)

    def _law_alg2(self, neighbours: Sequence[NeighbourFilter | None]) -> tuple[list[float], list[float]]:
        """Set the held input and adapt; return the filter after one controller step."""
        if self._plane:
            return self._law_alg2_plane(neighbours)
        x, v, pf, qf, h = self.x, self.v, self.p, self.q, self.h
        assert pf is not None and qf is not None
        r, vr, ar = self.reference()
        w = self._w
        z = [a + b for a, b in zip(pf, qf)]
        coupling: list[float] | None = None
        if self._edge:
            bi = self.filter_gain()
            gain, term = laws.edge_gain, laws.edge_coupling_term
            for nb in neighbours:
                if nb is None:
                    t = [0.0] * len(z)
                else:
                    bij = gain(bi, nb.beta)
                    t = [term(zc - (a + b), bij, w) for zc, a, b in zip(z, nb.p, nb.q)]
                coupling = t if coupling is None else [a + b for a, b in zip(coupling, t)]
        elif neighbours:
            dz: list[float] | None = None
            for nb in neighbours:
                d = [0.0] * len(z) if nb is None else [zc - (a + b) for zc, a, b in zip(z, nb.p, nb.q)]
                dz = d if dz is None else [a + b for a, b in zip(dz, d)]
            bi, node = self.filter_gain(), laws.node_coupling
            coupling = [node(d, bi, w) for d in dz]  # type: ignore[union-attr]
        if coupling is None:
            coupling = [0.0] * len(x)
        kappa, fd = self._kappa, laws.filter_derivative
        qd = [fd(*c, kappa)[1] for c in zip(pf, qf, coupling, r, vr, ar)]
        kind, eta = self.spec.kind, self._eta
        if kind == "single":
            f = laws.alg2_single
            self.u = [f(*c, eta, w) for c in zip(x, pf, qf)]
        elif kind == "double":
            f = laws.alg2_double
            self.u = [f(*c, eta, w) for c in zip(x, v, pf, qf, qd)]
        else:
            f, mu = laws.alg2_el_signals, self._mu
            s, chi, psi = (list(c) for c in zip(*[f(*c, mu) for c in zip(x, v, pf, qf, qd)]))
            y_theta, yt_s = self._regressor(chi, psi, s)
            inp, alpha = laws.alg2_el_input, self._alpha
            self.u = [inp(*c, alpha) for c in zip(y_theta, s)]
            self._adapt(yt_s)
        return [a + h * b for a, b in zip(pf, qf)], [a + h * b for a, b in zip(qf, qd)]

    def _law_alg2_plane(self, neighbours: Sequence[NeighbourFilter | None]) -> tuple[list[float], list[float]]:
        """:meth:`_law_alg2` in the plane, component by component: the same operations in the same order.

        No per-neighbour lists and no ``zip``: an agent takes this once per step, and the general form's
        small lists cost more than the arithmetic.
        """
        pf, qf, h, w = self.p, self.q, self.h, self._w
        assert pf is not None and qf is not None
        c = self._locate(self.k)
        R, VR, AR = self._R, self._VR, self._AR
        p0, p1 = pf
        q0, q1 = qf
        z0, z1 = p0 + q0, p1 + q1
        c0 = c1 = 0.0
        if self._edge:
            bi = self._BT[c]
            gain, term = laws.edge_gain, laws.edge_coupling_term
            first = True
            for nb in neighbours:
                if nb is None:
                    t0 = t1 = 0.0
                else:
                    bij = gain(bi, nb.beta)
                    np_, nq = nb.p, nb.q
                    t0 = term(z0 - (np_[0] + nq[0]), bij, w)
                    t1 = term(z1 - (np_[1] + nq[1]), bij, w)
                if first:
                    c0, c1, first = t0, t1, False
                else:
                    c0, c1 = c0 + t0, c1 + t1
        elif neighbours:
            d0 = d1 = 0.0
            first = True
            for nb in neighbours:
                if nb is None:
                    e0 = e1 = 0.0
                else:
                    np_, nq = nb.p, nb.q
                    e0, e1 = z0 - (np_[0] + nq[0]), z1 - (np_[1] + nq[1])
                if first:
                    d0, d1, first = e0, e1, False
                else:
                    d0, d1 = d0 + e0, d1 + e1
            bi, node = self._BT[c], laws.node_coupling
            c0, c1 = node(d0, bi, w), node(d1, bi, w)
        kappa, fd = self._kappa, laws.filter_derivative
        R0, R1, VR0, VR1, AR0, AR1 = R[0], R[1], VR[0], VR[1], AR[0], AR[1]
        qd0 = fd(p0, q0, c0, R0[c], VR0[c], AR0[c], kappa)[1]
        qd1 = fd(p1, q1, c1, R1[c], VR1[c], AR1[c], kappa)[1]
        kind, eta, x = self.spec.kind, self._eta, self.x
        if kind == "single":
            f = laws.alg2_single
            self.u = [f(x[0], p0, q0, eta, w), f(x[1], p1, q1, eta, w)]
        elif kind == "double":
            f, v = laws.alg2_double, self.v
            self.u = [f(x[0], v[0], p0, q0, qd0, eta, w), f(x[1], v[1], p1, q1, qd1, eta, w)]
        else:
            f, mu, v = laws.alg2_el_signals, self._mu, self.v
            s0, chi0, psi0 = f(x[0], v[0], p0, q0, qd0, mu)
            s1, chi1, psi1 = f(x[1], v[1], p1, q1, qd1, mu)
            y_theta, yt_s = self._regressor([chi0, chi1], [psi0, psi1], [s0, s1])
            inp, alpha = laws.alg2_el_input, self._alpha
            self.u = [inp(y_theta[0], s0, alpha), inp(y_theta[1], s1, alpha)]
            self._adapt(yt_s)
        return [p0 + h * q0, p1 + h * q1], [q0 + h * qd0, q1 + h * qd1]
