"""The named records the compiled engine's kernels take: what a chunk of steps reads and writes, field by field.

Each is a :class:`typing.NamedTuple`: numba compiles one as a tuple (a field read
by name costs nothing at run time) and caches the code that takes it
(``cache=True``), which a jitclass would not. :mod:`sim.engine.batch` and
:mod:`sim.engine.linkfeed` build them; :mod:`sim.engine.compiled` reads them.
A field keeps one type from call to call (``int``, ``float``, ``bool``, arrays of
one dtype and rank), so that the kernels compile once.

Layouts: internal agent ``n`` (agents sorted by kind), variant ``b``, component
``j``; link row ``r = e * B + b`` for directed edge ``e`` (sorted by receiver,
then neighbour id) of variant ``b``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from numpy.typing import NDArray

from agents.model.spec import AgentSpec
from agents.model.stepper import QUANTITIES  # a divergence's quantity by its code in ``Divergence.quantity``

KIND_ORDER = {"single": 0, "double": 1, "euler-lagrange": 2}


def engine_order(agents: Sequence[AgentSpec]) -> list[int]:
    """The compiled loop's order of the agents: by kind, then plant, then scenario order (their indices).

    Within a step the loop checks the agents in this order, so of two values beyond the
    divergence bound at one step the first found is that of the agent first here.
    """

    def key(i: int) -> tuple[int, str, int]:
        a = agents[i]
        return KIND_ORDER[a.kind], type(a.plant).__name__ if a.plant is not None else "", i

    return sorted(range(len(agents)), key=key)


class RunSettings(NamedTuple):
    """What every chunk of a run reads alike: the algorithm and its options, the step, the sampling.

    Attributes
    ----------
    algorithm : int
        1 or 2.
    edge_wise : bool
        Algorithm 2 couples edge by edge (else agent by agent).
    impaired : bool
        Some link is not ideal: receivers read the values they hold of their links (:class:`LinkArrays`).
    noise_on : bool
        The held values carry sensing noise.
    shared_refs : bool
        Every variant has the same references: one bank, broadcast over B.
    sample_every : int
        Steps from one sample to the next.
    dt : float
    switch_width : float
        The switch's boundary layer.
    limit : float
        A state above it in magnitude has diverged.
    leak : float
        The adaptation's leak sigma (0: the gradient law).
    """

    algorithm: int
    edge_wise: bool
    impaired: bool
    noise_on: bool
    shared_refs: bool
    sample_every: int
    dt: float
    switch_width: float
    limit: float
    leak: float


class ChunkSpan(NamedTuple):
    """The steps of one chunk: ``first .. first + n_steps - 1``."""

    first: int
    n_steps: int


class AgentTables(NamedTuple):
    """What the compiled loop knows of every agent of every variant, internal order.

    Attributes
    ----------
    kinds : ndarray of int, shape (N,)
        ``compiled.SINGLE``, ``DOUBLE``, ``POINT_MASS`` or ``ARM``.
    gains : ndarray, shape (N, B, 6)
        beta, alpha, eta, kappa, gamma, mu.
    plant : ndarray, shape (N, B, 6)
        The true plant: ``(m, c)`` of a point mass, ``(g0, theta_1, ..., theta_5)`` of an arm.
    period, offset : ndarray of int, shape (N, B)
        An agent updates at the steps ``k >= offset`` with ``(k - offset) % period == 0``.
    theta_hat0 : ndarray, shape (N, B, n_theta_max)
        Initial estimates, zero-padded (NaN-free, never read beyond an agent's own length).
    """

    kinds: NDArray
    gains: NDArray
    plant: NDArray
    period: NDArray
    offset: NDArray
    theta_hat0: NDArray


class Neighbours(NamedTuple):
    """The graph as the loop walks it: agent ``n``'s edges are ``first[n]:first[n + 1]``.

    Attributes
    ----------
    first : ndarray of int64, shape (N + 1,)
    ids : ndarray of int64, shape (M,)
        The neighbour (internal index) of each directed edge, ascending within an agent.
    """

    first: NDArray
    ids: NDArray


class State(NamedTuple):
    """The state of every agent of every variant, each array (N, B, ·), stepped in place.

    Attributes
    ----------
    x, v : ndarray, shape (N, B, p)
    theta_hat : ndarray, shape (N, B, n_theta_max)
    p, q : ndarray, shape (N, B, p)
        Algorithm 2's filter (zeros under Algorithm 1).
    u_held : ndarray, shape (N, B, p)
        The input each agent applies until its next update.
    theta_hat_max : ndarray, shape (N, B, n_theta_max)
        The largest ``|theta_hat|`` of every step so far (its initial value included), up to the first
        state with a value beyond the divergence bound (:class:`Divergence` ``first_step``), excluded.
    """

    x: NDArray
    v: NDArray
    theta_hat: NDArray
    p: NDArray
    q: NDArray
    u_held: NDArray
    theta_hat_max: NDArray


class ChunkReferences(NamedTuple):
    """The references of a chunk's steps (evaluated in numpy) and Algorithm 2's filter gains.

    Attributes
    ----------
    r, vr, ar : ndarray, shape (K, N, B or 1, p)
        Reference, its velocity and its acceleration at each step (one column when shared).
    beta : ndarray, shape (K, N, B)
        The filter gain of each agent at each step; a (1, 1, 1) placeholder under Algorithm 1.
    """

    r: NDArray
    vr: NDArray
    ar: NDArray
    beta: NDArray


class RingLayout(NamedTuple):
    """Where a message lies in the ring of the senders' published values.

    Attributes
    ----------
    n_variants : int
        B.
    per_step : int
        Ring rows per step (N * B).
    length : int
        Steps the ring holds (L): message ``h`` of row ``r`` is at ``(h % L) * per_step + row_sender[r]``.
    row_sender : ndarray of int64, shape (R,)
        The sender's row within a step, of each link row.
    """

    n_variants: int
    per_step: int
    length: int
    row_sender: NDArray


class HeldChanges(NamedTuple):
    """The changes of the held messages of a chunk, in (variant, step, row) order.

    Attributes
    ----------
    bounds : ndarray of int64, shape (B, K + 1)
        The changes of variant b at chunk step c are ``bounds[b, c]:bounds[b, c + 1]`` of the arrays below.
    rows : ndarray of int64
        The held row that changes.
    ring_rows : ndarray of int64
        The ring row of its new message.
    messages : ndarray of int64
        The new message's step.
    active : ndarray of bool, shape (K, R)
        Whether each row's link is active at each step.
    all_active : ndarray of bool, shape (K,)
        Whether every row is active at each step.
    """

    bounds: NDArray
    rows: NDArray
    ring_rows: NDArray
    messages: NDArray
    active: NDArray
    all_active: NDArray


class LinkArrays(NamedTuple):
    """What the receivers of a chunk hold of their links (placeholders when every link is ideal).

    Attributes
    ----------
    ring : ndarray, shape (L * N * B, width)
        The senders' published values of the last L steps (x, or z = p + q and beta).
    ring_len : int
        L.
    held : ndarray, shape (R, width)
        Each link row's held value.
    changes : HeldChanges
    noise : ndarray, shape (n_changes, width)
        The sensing noise of each change (empty without noise).
    """

    ring: NDArray
    ring_len: int
    held: NDArray
    changes: HeldChanges
    noise: NDArray


class Samples(NamedTuple):
    """The recorded samples, each array (S, N, B, ·), NaN where not reached.

    Attributes
    ----------
    x, v : ndarray, shape (S, N, B, p)
    theta_hat : ndarray, shape (S, N, B, n_theta_max)
    p, q : ndarray, shape (S, N, B, p)
        Under Algorithm 1, (1, 1, 1, 1) placeholders that are never written.
    """

    x: NDArray
    v: NDArray
    theta_hat: NDArray
    p: NDArray
    q: NDArray


class Divergence(NamedTuple):
    """Which variants diverged, when, where each stopped, and the first value found beyond the bound.

    Attributes
    ----------
    diverged : ndarray of bool, shape (B,)
    at : ndarray, shape (B,)
        Time of the sample found diverged (NaN when none).
    stop_step : ndarray of int64, shape (B,)
        The step of that sample (the run's steps when none).
    first_step : ndarray of int64, shape (B,)
        The first step whose state holds a non-finite value or one above ``RunSettings.limit``
        (-1 when none): every state is checked after every step, the run stopped only at a sample.
    agent, quantity, component : ndarray of int64, shape (B,)
        Where that value is: the internal agent, the quantity's index in :data:`QUANTITIES`, its
        component (-1 when none).
    """

    diverged: NDArray
    at: NDArray
    stop_step: NDArray
    first_step: NDArray
    agent: NDArray
    quantity: NDArray
    component: NDArray


__all__ = [
    "AgentTables",
    "ChunkReferences",
    "ChunkSpan",
    "Divergence",
    "HeldChanges",
    "LinkArrays",
    "Neighbours",
    "KIND_ORDER",
    "QUANTITIES",
    "RingLayout",
    "RunSettings",
    "Samples",
    "State",
    "engine_order",
]
