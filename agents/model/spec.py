"""What one agent is, fully resolved: the frozen specification an agent runs from.

The scenario file is parsed once, in ``sim/``; it resolves each agent's own
``AgentSpec`` (kind, plant, gains, reference, neighbours, options with the
boundary-layer width already chosen) and hands it to the engine or to an agent
process, neither of which needs a parser of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

from agents.channel.models import IDEAL, Link
from agents.model.controllers import Switch
from agents.model.plants import PointMass, TwoLinkArm
from agents.model.references import Reference

TIME_MODES = ("lockstep", "realtime")
ADAPTATIONS = ("gradient", "sigma")  # the Euler-Lagrange adaptation laws (agents.model.laws.adapt)


@dataclass(frozen=True)
class Gains:
    """Controller gains of one agent (the paper's beta_i, alpha; eta_i, kappa, gamma, mu)."""

    beta: float = 25.0
    alpha: float = 15.0
    eta: float = 3.0
    kappa: float = 2.0
    gamma: float = 1.0
    mu: float = 2.0


@dataclass(frozen=True)
class Options:
    """Numerical options, resolved: ``eps`` is a number even when the scenario said ``"auto"``.

    Parameters
    ----------
    sign : {"sgn", "sat"}
    eps : float
        Boundary-layer width (unused by ``sgn``).
    coupling : {"node", "edge"}
        Algorithm 2's filter coupling.
    eps_auto : bool
        Whether ``eps`` was picked by :func:`agents.model.controllers.auto_eps`.
    adaptation : {"gradient", "sigma"}
        The Euler-Lagrange agents' parameter adaptation: the paper's gradient law, or
        the fixed sigma-modification (:func:`agents.model.laws.adapt`).
    sigma : float
        The sigma-modification's leakage rate, 1/s (read only under ``"sigma"``).
    """

    sign: str = "sgn"
    eps: float = 0.0
    coupling: str = "node"
    eps_auto: bool = False
    adaptation: str = "gradient"
    sigma: float = 0.0

    @property
    def leak(self) -> float:
        """The leakage rate the adaptation law applies: ``sigma`` under ``"sigma"``, else 0 (the gradient law)."""
        return self.sigma if self.adaptation == "sigma" else 0.0

    @property
    def switch(self) -> Switch:
        """The sign function in force."""
        return Switch(self.sign, self.eps)


@dataclass(frozen=True)
class AgentSpec:
    """One agent, as its process or the engine needs it.

    Parameters
    ----------
    id : int
        The agent's id in the scenario (not necessarily 1..N).
    kind : {"single", "double", "euler-lagrange"}
    x0, v0 : tuple of float, length p
    plant : PointMass or TwoLinkArm or None
        True plant of an Euler-Lagrange agent, None otherwise.
    theta_hat0 : tuple of float
        Initial parameter estimate (empty unless Euler-Lagrange).
    reference : Reference
    gains : Gains
    neighbours : tuple of int
        Neighbour ids, ascending; the order in which relative terms are summed.
    algorithm : {1, 2}
    options : Options
    incoming : tuple of Link
        The link from each neighbour, in ``neighbours`` order, on the channel the
        algorithm reads (``sensing`` for 1, ``comm`` for 2); empty means ideal
        links (see :meth:`links`).
    period : int
        The control updates every ``period`` base steps (the input held between,
        the plant integrated every step); >= 1.
    offset : int
        Base step of the first update; before it the input is zero.
    clock_skew : float
        Realtime only: the agent's clock runs at ``1 + clock_skew`` times real time.
    jitter : float
        Realtime only: standard deviation of each step's start time, seconds.
    """

    id: int
    kind: str
    x0: tuple[float, ...]
    v0: tuple[float, ...]
    plant: PointMass | TwoLinkArm | None
    theta_hat0: tuple[float, ...]
    reference: Reference
    gains: Gains
    neighbours: tuple[int, ...]
    algorithm: int
    options: Options
    incoming: tuple[Link, ...] = ()
    period: int = 1
    offset: int = 0
    clock_skew: float = 0.0
    jitter: float = 0.0

    @property
    def dim(self) -> int:
        """Dimension p of the agent's position."""
        return len(self.x0)

    @property
    def channel(self) -> str:
        """The channel the agent's algorithm reads: ``sensing`` (Algorithm 1) or ``comm`` (Algorithm 2)."""
        return "sensing" if self.algorithm == 1 else "comm"

    def links(self) -> tuple[Link, ...]:
        """The incoming link of every neighbour, in ``neighbours`` order (ideal ones when none were given)."""
        if self.incoming:
            return self.incoming
        return tuple(Link(self.channel, j, self.id, IDEAL) for j in self.neighbours)

    def updates_at(self, k: int) -> bool:
        """Whether the agent's control updates (and it publishes) at base step ``k``."""
        return k >= self.offset and (k - self.offset) % self.period == 0
