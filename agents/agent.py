"""One agent, stepped alone: its state and one forward-Euler step from what it received.

This is the agent process's arithmetic, with no I/O: a :class:`AgentStepper` holds
one agent's state (x, v, theta_hat and, under Algorithm 2, the filter p, q) and
advances it by one step from its own state, its own reference and the neighbour
values of that step, calling the laws of :mod:`agents.controllers` and the
plant's ``acceleration`` exactly as the in-process engine (``sim/engine.py``)
does on its stacks of agents. Its conventions are the engine's, so a lockstep run
of stepper-per-agent reproduces the engine to rounding:

- t_k = k dt; every state is updated at once from the values of step k;
- a single integrator's velocity is the input it applied;
- neighbour sums run over the neighbours in ascending id order, difference first
  (``e_i = sum_j (x_i - x_j)``), summed one after the other;
- Algorithm 2: z = p + q, ``beta_i = filter_gain(r_i, vr_i, ar_i, eta_i, gamma_i)``
  at t_k; the edge-wise coupling ``sum_j edge_gain(beta_i, beta_j) switch(z_i - z_j)``
  takes beta_j from neighbour j's filter message of step k; the node-wise one is
  ``beta_i switch(sum_j (z_i - z_j))``; filter p(0) = x(0), q(0) = 0.

The reference and the filter gain are evaluated in chunks of steps with the same
vectorised functions the engine uses (:func:`agents.references.evaluate_bank`).

The state is held as Python floats, one per component, and the laws are called
on floats component by component; a point mass also uses its plant's float
methods (a two-link arm calls its law and plant on small arrays built from the
floats). Elementwise IEEE arithmetic is the same
on a float and on an array element, so the result is bit for bit the engine's;
the point is speed: an agent process steps once per message round trip, where a
few dozen numpy calls on 2-vectors would cost more than the messaging itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from agents import controllers as law
from agents.references import bank_of, evaluate_bank
from agents.spec import AgentSpec

_CHUNK = 4096
DIVERGED_ABS = 1e8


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
        Algorithm 1's ``e_i`` of the last step (what the agent's sensor saw).
    """

    def __init__(self, spec: AgentSpec, dt: float) -> None:
        self.spec = spec
        self.dt = float(dt)
        self.k = 0
        self.x = [float(c) for c in spec.x0]
        self.v = [float(c) for c in spec.v0]
        self.theta_hat = [float(c) for c in spec.theta_hat0]
        self.p = list(self.x) if spec.algorithm == 2 else None
        self.q = [0.0] * len(self.x) if spec.algorithm == 2 else None
        g = spec.gains
        self._beta, self._alpha, self._eta = g.beta, g.alpha, g.eta
        self._kappa, self._gamma, self._mu = g.kappa, g.gamma, g.mu
        self._sw = spec.options.switch
        self._ssw = self._sw.scalar()
        self._edge = spec.options.coupling == "edge"
        self._bank = bank_of([spec.reference])
        self._chunk_start = 0
        self._chunk_len = 0
        self._R: list = []
        self._VR: list = []
        self._AR: list = []
        self._BT: list = []
        self.last_e = [0.0] * len(self.x)
        # An Euler-Lagrange plant with float methods (the point mass) is stepped on floats
        # like the integrators; any other (the two-link arm) on small numpy arrays.
        plant = spec.plant
        self._floats_plant = (
            spec.kind == "euler-lagrange"
            and hasattr(plant, "acceleration_floats")
            and np.ndim(plant.m) == 0  # type: ignore[union-attr]
            and np.ndim(plant.c) == 0  # type: ignore[union-attr]
        )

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
        return self._R[c], self._VR[c], self._AR[c]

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
        self._R, self._VR, self._AR = R[:, 0].tolist(), VR[:, 0].tolist(), AR[:, 0].tolist()
        if self.spec.algorithm == 2:
            self._BT = law.filter_gain(R, VR, AR, self._eta, self._gamma)[:, 0, 0].tolist()
        self._chunk_start, self._chunk_len = k, _CHUNK
        return 0

    # ------------------------------------------------------------------ state
    def diverged(self, limit: float = DIVERGED_ABS) -> bool:
        """Whether any state is non-finite or above ``limit`` in magnitude (the engine's test)."""
        states = [self.x, self.v, self.theta_hat] + ([self.p, self.q] if self.p is not None else [])
        return any(not math.isfinite(c) or abs(c) > limit for arr in states for c in arr)  # type: ignore[union-attr]

    # ------------------------------------------------------------------ steps
    def _advance(self, x: list[float], v: list[float], rate: list[float], theta_dot: list[float] | None = None) -> None:
        """Euler step of the plant from step k's values: ``x' = rate`` (single) or ``x' = v, v' = rate``.

        Parameters
        ----------
        x, v : list of float
            The state at t_k.
        rate : list of float
            A single integrator's input, or the acceleration of the others.
        theta_dot : list of float, optional
            An Euler-Lagrange agent's adaptation rate.
        """
        dt = self.dt
        if self.spec.kind == "single":
            self.v = rate  # a single integrator's velocity is its input
            self.x = [a + dt * b for a, b in zip(x, rate)]
        else:
            self.x = [a + dt * b for a, b in zip(x, v)]
            self.v = [a + dt * b for a, b in zip(v, rate)]
        if theta_dot is not None:
            self.theta_hat = [a + dt * b for a, b in zip(self.theta_hat, theta_dot)]

    def _advance_point_mass(
        self, x: list[float], v: list[float], u: list[float], chi: list[float], psi: list[float], s: list[float]
    ) -> None:
        """Euler step of a point mass on floats: input ``u``, adaptation ``theta_hat' = -Y(chi, psi)^T s``."""
        plant = self.spec.plant
        thd = [-c for c in plant.Yt_s_floats(chi, psi, s)]  # type: ignore[union-attr]
        self._advance(x, v, plant.acceleration_floats(v, u), thd)  # type: ignore[union-attr]

    def step_alg1(self, neighbour_x: Sequence[Sequence[float]]) -> None:
        """One Euler step of Algorithm 1 from the neighbours' positions at t_k.

        Parameters
        ----------
        neighbour_x : sequence of sequence of float
            ``x_j(t_k)`` for each neighbour, in ascending id order.
        """
        x, v = self.x, self.v
        r, vr, ar = self.reference()
        e: list[float] | None = None
        for xj in neighbour_x:
            d = [a - b for a, b in zip(x, xj)]
            e = d if e is None else [a + b for a, b in zip(e, d)]
        if e is None:
            e = [0.0] * len(x)
        self.last_e = e
        kind, beta, sw = self.spec.kind, self._beta, self._ssw
        if kind == "single":
            f = law.alg1_single
            self._advance(x, v, [f(*c, beta, sw) for c in zip(x, e, r, vr)])
        elif kind == "double":
            f = law.alg1_double
            self._advance(x, v, [f(*c, beta, sw) for c in zip(x, v, e, r, vr, ar)])
        elif self._floats_plant:
            plant, f = self.spec.plant, law.alg1_el_signals
            ups, nu, s = (list(c) for c in zip(*[f(*c, beta, sw) for c in zip(x, v, e, r, vr, ar)]))
            inp, alpha = law.alg1_el_input, self._alpha
            u = [inp(*c, alpha) for c in zip(plant.Y_theta_floats(ups, nu, self.theta_hat), s, e)]
            self._advance_point_mass(x, v, u, ups, nu, s)
        else:
            plant = self.spec.plant
            xa, va = np.array(x), np.array(v)
            ua, thd_a = law.alg1_euler_lagrange(
                xa,
                va,
                np.array(e),
                np.array(r),
                np.array(vr),
                np.array(ar),
                np.array(self.theta_hat),
                beta,
                self._alpha,
                self._sw,
                plant,  # type: ignore[arg-type]
            )
            self._advance(x, v, plant.acceleration(xa, va, ua).tolist(), thd_a.tolist())  # type: ignore[union-attr]
        self.k += 1

    def step_alg2(self, neighbours: Sequence[NeighbourFilter]) -> None:
        """One Euler step of Algorithm 2 (filter and tracking law) from the neighbours' filters at t_k.

        Parameters
        ----------
        neighbours : sequence of NeighbourFilter
            ``(p_j, q_j, beta_j)(t_k)`` for each neighbour, in ascending id order (any
            object with those attributes, e.g. a :class:`agents.messages.FilterState`).
        """
        x, v, pf, qf, dt = self.x, self.v, self.p, self.q, self.dt
        assert pf is not None and qf is not None
        r, vr, ar = self.reference()
        sw = self._ssw
        z = [a + b for a, b in zip(pf, qf)]
        coupling: list[float] | None = None
        if self._edge:
            bi = self.filter_gain()
            gain, term = law.edge_gain_scalar, law.edge_coupling_terms
            for nb in neighbours:
                bij = gain(bi, nb.beta)
                t = [term(zc - (a + b), bij, sw) for zc, a, b in zip(z, nb.p, nb.q)]
                coupling = t if coupling is None else [a + b for a, b in zip(coupling, t)]
        elif neighbours:
            dz: list[float] | None = None
            for nb in neighbours:
                d = [zc - (a + b) for zc, a, b in zip(z, nb.p, nb.q)]
                dz = d if dz is None else [a + b for a, b in zip(dz, d)]
            bi, node = self.filter_gain(), law.node_coupling
            coupling = [node(d, bi, sw) for d in dz]  # type: ignore[union-attr]
        if coupling is None:
            coupling = [0.0] * len(x)
        kappa, fd = self._kappa, law.filter_derivative
        qd = [fd(*c, kappa)[1] for c in zip(pf, qf, coupling, r, vr, ar)]
        kind, eta = self.spec.kind, self._eta
        if kind == "single":
            f = law.alg2_single
            self._advance(x, v, [f(*c, eta, sw) for c in zip(x, pf, qf)])
        elif kind == "double":
            f = law.alg2_double
            self._advance(x, v, [f(*c, eta, sw) for c in zip(x, v, pf, qf, qd)])
        elif self._floats_plant:
            plant, f, mu = self.spec.plant, law.alg2_el_signals, self._mu
            s, chi, psi = (list(c) for c in zip(*[f(*c, mu) for c in zip(x, v, pf, qf, qd)]))
            inp, alpha = law.alg2_el_input, self._alpha
            u = [inp(*c, alpha) for c in zip(plant.Y_theta_floats(chi, psi, self.theta_hat), s)]
            self._advance_point_mass(x, v, u, chi, psi, s)
        else:
            plant = self.spec.plant
            xa, va = np.array(x), np.array(v)
            ua, thd_a = law.alg2_euler_lagrange(
                xa,
                va,
                np.array(pf),
                np.array(qf),
                np.array(qd),
                np.array(self.theta_hat),
                self._mu,
                self._alpha,
                plant,  # type: ignore[arg-type]
            )
            self._advance(x, v, plant.acceleration(xa, va, ua).tolist(), thd_a.tolist())  # type: ignore[union-attr]
        self.p = [a + dt * b for a, b in zip(pf, qf)]
        self.q = [a + dt * b for a, b in zip(qf, qd)]
        self.k += 1
