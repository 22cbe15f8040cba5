"""The in-process, vectorised simulator: forward Euler of the whole closed loop.

One call integrates a batch of B variants of a scenario that share the agents'
ids, kinds, plant models, graph, algorithm, options, dt and T (gains,
references, plant parameters and initial states may differ). State arrays are
``(B, N, p)``; agents are permuted internally so each (kind, model) group is a
contiguous slice, and the laws of :mod:`agents.controllers` are called once per
group per step, on views. Neighbour sums run over a directed edge list with
``np.add.reduceat``, so a sparse graph of 10,000 agents costs O(E) per step,
and every sum runs in the same order (ascending neighbour id) as an agent
process computes it.

Conventions (those of the independent reference in ``tests/data``): every state
(x, v, theta_hat, p, q) is updated at once from the previous step's values; the
sample at t is taken before the step from t; t_k = k dt; filter p(0) = x(0),
q(0) = 0. A single integrator's recorded velocity is the input it last applied.

Divergence (a non-finite state, or one above ``DIVERGED_ABS``) is checked at
every sample; a diverged variant is frozen at NaN and reported, and the run
stops early once every variant has diverged.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agents import controllers as law
from agents.agent import DIVERGED_ABS
from agents.channel import Link, LinkCounts
from agents.dynamics import PointMass, TwoLinkArm
from agents.references import bank_of, evaluate_bank
from agents.spec import AgentSpec
from sim.engine.linkfeed import LinkFeed
from sim.scenario.budget import CHUNK_ELEMENTS
from sim.scenario.model import Scenario

_KIND_ORDER = {"single": 0, "double": 1, "euler-lagrange": 2}


@dataclass
class Result:
    """Samples of one run (or, from :func:`simulate_batch`, of every variant).

    Arrays carry a leading batch axis ``B`` only in batch results.

    Attributes
    ----------
    t : ndarray, shape (S,)
    x, v : ndarray, shape ([B,] S, N, p)
        Positions and velocities, agents in scenario order.
    theta_hat : ndarray, shape ([B,] S, N, n_theta_max)
        NaN for agents that are not Euler-Lagrange and for padding.
    p, q : ndarray or None, shape ([B,] S, N, p)
        Algorithm 2's filter states; None for Algorithm 1.
    r : ndarray, shape ([B,] S, N, p)
        Each agent's reference.
    r_avg : ndarray, shape ([B,] S, p)
    diverged : bool or ndarray, shape (B,)
    diverged_at : float or None, or ndarray, shape (B,)
        Time of the first sample found diverged (NaN in a batch when none).
    complete : bool
        False when the run was interrupted (Ctrl-C) before T.
    steps_done : int
    wall_time_s : float
    """

    t: NDArray
    x: NDArray
    v: NDArray
    theta_hat: NDArray
    p: NDArray | None
    q: NDArray | None
    r: NDArray
    r_avg: NDArray
    diverged: NDArray | bool
    diverged_at: NDArray | float | None
    complete: bool = True
    steps_done: int = 0
    wall_time_s: float = 0.0
    ids: tuple[int, ...] = field(default_factory=tuple)
    kinds: tuple[str, ...] = field(default_factory=tuple)
    links: tuple[Link, ...] = ()
    link_counts: LinkCounts | None = None
    stale_log: NDArray | None = None

    def variant(self, b: int) -> Result:
        """Variant ``b`` of a batch result, as a single-run result."""

        def pick(a: NDArray | None) -> NDArray | None:
            return None if a is None else a[b]

        da = float(self.diverged_at[b])  # type: ignore[index]
        return Result(
            self.t,
            self.x[b],
            self.v[b],
            self.theta_hat[b],
            pick(self.p),
            pick(self.q),
            self.r[b],
            self.r_avg[b],
            bool(self.diverged[b]),  # type: ignore[index]
            None if np.isnan(da) else da,
            self.complete,
            self.steps_done,
            self.wall_time_s,
            self.ids,
            self.kinds,
            self.links[b * self._n_links : (b + 1) * self._n_links] if self.links else (),
            None if self.link_counts is None else self.link_counts.rows(self._variant_rows(b)),
            self._variant_stale_log(b),
        )

    def _variant_stale_log(self, b: int) -> NDArray | None:
        if self.stale_log is None:
            return None
        n = self._n_links
        log = self.stale_log[(self.stale_log[:, 0] >= b * n) & (self.stale_log[:, 0] < (b + 1) * n)].copy()
        log[:, 0] -= b * n
        return log

    @property
    def _n_links(self) -> int:
        n_var = 1 if np.ndim(self.diverged) == 0 else len(self.diverged)  # type: ignore[arg-type]
        return len(self.links) // max(1, n_var)

    def _variant_rows(self, b: int) -> NDArray:
        return np.arange(b * self._n_links, (b + 1) * self._n_links)


@dataclass(frozen=True)
class _Group:
    kind: str
    sl: slice
    plant: PointMass | TwoLinkArm | None
    n_theta: int


def simulate(
    scn: Scenario, progress: Callable[[float], None] | None = None, stop: threading.Event | None = None
) -> Result:
    """Run one scenario in process.

    Parameters
    ----------
    scn : Scenario
    progress : callable, optional
        Called with the fraction done, a few times a second at most.
    stop : threading.Event, optional
        Set (e.g. by a SIGINT handler) to end the run after the current step; the
        result then holds what was run, ``complete=False``.
    """
    return simulate_batch([scn], progress, stop).variant(0)


def simulate_batch(
    scns: Sequence[Scenario],
    progress: Callable[[float], None] | None = None,
    stop: threading.Event | None = None,
) -> Result:
    """Run B compatible variants of a scenario at once; see the module docstring.

    Internally the state is laid out ``(N, B, p)``: a (kind, model) group is then
    one contiguous block, and gathering neighbours or summing per agent moves
    whole contiguous ``(B, p)`` rows, which is what makes large batches and
    large graphs fast; the laws see ``(..., p)`` as everywhere else.

    Raises
    ------
    ValueError
        If the variants differ in anything but gains, references, plant
        parameters and initial states.
    """
    start = time.perf_counter()
    base = scns[0]
    _check_compatible(scns)
    B, N, P = len(scns), len(base.agents), base.dim
    run = base.run
    dt, n_steps, every = run.dt, run.n_steps, run.sample_every
    alg = base.algorithm
    sw = base.options.switch
    edge_wise = base.options.coupling == "edge"

    # Permute agents so each (kind, model) group is contiguous; `perm[k]` is the
    # scenario index of internal agent k, `inv[i]` the internal index of agent i.
    def group_key(i: int) -> tuple[int, str, int]:
        a = base.agents[i]
        return _KIND_ORDER[a.kind], type(a.plant).__name__ if a.plant is not None else "", i

    perm = np.array(sorted(range(N), key=group_key))
    inv = np.empty(N, dtype=int)
    inv[perm] = np.arange(N)
    cols = [[s.agents[i] for s in scns] for i in perm]  # cols[k][b]: internal agent k of variant b
    groups = _groups(cols)

    # Directed edges sorted by (source, neighbour id): the order of every neighbour sum.
    id_to_int = {base.agents[i].id: int(inv[i]) for i in range(N)}
    src_l: list[int] = []
    dst_l: list[int] = []
    for k in range(N):
        for j in cols[k][0].neighbours:
            src_l.append(k)
            dst_l.append(id_to_int[j])
    src, dst = np.array(src_l, dtype=np.intp), np.array(dst_l, dtype=np.intp)
    nsum = NeighbourSum(src, dst, N)
    edge_diff = EdgeDiff(src, dst)

    gains = np.array(
        [
            [(a.gains.beta, a.gains.alpha, a.gains.eta, a.gains.kappa, a.gains.gamma, a.gains.mu) for a in col]
            for col in cols
        ],
        dtype=float,
    )  # (N, B, 6)
    gain_index = {"beta": 0, "alpha": 1, "eta": 2, "kappa": 3, "gamma": 4, "mu": 5}

    def per_agent(attr: str, width: int = P) -> NDArray:
        # Gains are spread over the p components up front: a multiply against a
        # trailing axis of length 1 broadcasts two elements at a time and costs
        # several times a same-shape multiply on large arrays.
        return _spread(gains[:, :, gain_index[attr], None], width)

    beta, eta = per_agent("beta"), per_agent("eta")
    alpha, kappa, mu = (per_agent(k) for k in ("alpha", "kappa", "mu"))
    eta1, gamma1 = per_agent("eta", 1), per_agent("gamma", 1)

    x = np.array([[a.x0 for a in col] for col in cols], dtype=float)
    v = np.array([[a.v0 for a in col] for col in cols], dtype=float)
    th = {
        g.sl.start: np.array([[a.theta_hat0 for a in col] for col in cols[g.sl]], dtype=float)
        for g in groups
        if g.kind == "euler-lagrange"
    }
    pf = x.copy() if alg == 2 else None
    qf = np.zeros_like(x) if alg == 2 else None
    # Variants sharing their references share one bank, broadcast over B.
    shared_refs = all(len({a.reference for a in col}) == 1 for col in cols)
    bank = bank_of([[col[0].reference] if shared_refs else [a.reference for a in col] for col in cols])

    n_samples = n_steps // every + 1 + (1 if n_steps % every else 0)
    n_theta_max = max((g.n_theta for g in groups), default=0) or 1
    rec_t = np.full(n_samples, np.nan)
    rec_x = np.full((n_samples, N, B, P), np.nan)  # internal layout; reordered once at the end
    rec_v = np.full_like(rec_x, np.nan)
    rec_th = np.full((n_samples, N, B, n_theta_max), np.nan)
    rec_p = np.full_like(rec_x, np.nan) if alg == 2 else None
    rec_q = np.full_like(rec_x, np.nan) if alg == 2 else None
    diverged = np.zeros(B, dtype=bool)
    diverged_at = np.full(B, np.nan)
    s_idx = 0
    states = [x, v, *th.values()] + ([pf, qf] if alg == 2 else [])

    def record(k: int) -> None:
        nonlocal s_idx
        t = k * dt
        bad = np.zeros(B, dtype=bool)
        for arr in states:
            flat = np.moveaxis(arr, 1, 0).reshape(B, -1)
            bad |= ~np.isfinite(flat).all(1) | (np.abs(flat) > DIVERGED_ABS).any(1)
        new = bad & ~diverged
        if new.any():
            diverged_at[new] = t
            diverged[new] = True
            for arr in states:
                arr[:, new] = np.nan
        rec_t[s_idx] = t
        rec_x[s_idx] = x
        rec_v[s_idx] = v
        for g in groups:
            if g.kind == "euler-lagrange":
                rec_th[s_idx, g.sl, :, : g.n_theta] = th[g.sl.start]
        if alg == 2:
            rec_p[s_idx] = pf  # type: ignore[index]
            rec_q[s_idx] = qf  # type: ignore[index]
        s_idx += 1

    # Impairments: links that are not ideal (delay, loss, noise, hold, a sender that updates
    # less often) make every receiver read a per-link held value instead of its neighbour's state.
    row_links = [
        cols[k][b].links()[cols[k][b].neighbours.index(base.agents[perm[n]].id)]
        for k, n in zip(src_l, dst_l, strict=True)
        for b in range(B)
    ]
    impaired = not all(lk.ideal for lk in row_links)
    period = np.array([[a.period for a in col] for col in cols], dtype=np.int64)  # (N, B)
    offset = np.array([[a.offset for a in col] for col in cols], dtype=np.int64)
    asynch = bool((period != 1).any() or (offset != 0).any())
    hold = _Hold(groups, x, period, offset, dt) if asynch else None
    feed = (
        LinkFeed(row_links, src, dst, N, B, P + (1 if alg == 2 else 0), P if alg == 1 else 0, dt, n_steps)
        if impaired
        else None
    )
    if alg == 1:
        step1 = _build_alg1(x, v, th, beta, alpha, sw, groups, dt, hold)
    else:
        step2 = _build_alg2(x, v, th, pf, qf, eta, kappa, alpha, mu, sw, groups, edge_wise, dt, hold)
    neighbours = _neighbour_terms(alg, edge_wise, sw, x, pf, qf, src, dst, nsum, edge_diff, feed, B, P)
    # Chunk arrays scale with agents (references, gains) and, under impairments, with links (schedule).
    per_step = B * N * P + (2 * len(src) * B if feed is not None else 0)
    chunk = max(1, min(n_steps, CHUNK_ELEMENTS // max(1, per_step)))
    complete = True
    k = 0
    last_progress = time.perf_counter()
    try:
        with np.errstate(all="ignore"):  # divergence is detected explicitly at samples
            while k < n_steps:
                kk = min(chunk, n_steps - k)
                tc = (k + np.arange(kk)) * dt
                R, VR, AR = evaluate_bank(bank, tc)  # (kk, N, B or 1, P)
                if shared_refs and B > 1:
                    # Materialised once per chunk: the laws then multiply same-shape
                    # arrays, several times faster than broadcasting over B every step.
                    R, VR, AR = (np.repeat(a, B, axis=2) for a in (R, VR, AR))
                if alg == 2:
                    bt1 = law.filter_gain(R, VR, AR, eta1, gamma1)  # (kk, N, B, 1)
                    # What the coupling multiplies: the edge gains (ideal, edge-wise), the receivers' own
                    # gains per edge (impaired, edge-wise: the sender's comes with its message), or the
                    # node-wise gains.
                    if edge_wise and feed is None:
                        G = _spread(law.edge_gain(bt1[:, src], bt1[:, dst]), P)  # (kk, M, B, P)
                    elif edge_wise:
                        G = bt1[:, src]  # (kk, M, B, 1)
                    else:
                        G = _spread(bt1, P)
                if feed is not None:
                    feed.start_chunk(kk)
                for c in range(kk):
                    if stop is not None and stop.is_set():
                        raise KeyboardInterrupt  # between two steps, so the state is whole
                    if k % every == 0:
                        record(k)
                        if diverged.all():
                            raise _AllDiverged
                    upd = hold.at(k) if hold is not None else None
                    if alg == 1:
                        step1(R[c], VR[c], AR[c], neighbours(c, k, None, None), upd)
                    else:
                        coupling = neighbours(c, k, bt1[c], G[c])
                        step2(R[c], VR[c], AR[c], coupling, upd)
                    k += 1
                    if progress is not None and k % 1024 == 0 and time.perf_counter() - last_progress > 0.25:
                        progress(k / n_steps)
                        last_progress = time.perf_counter()
            record(k)
    except _AllDiverged:
        pass
    except KeyboardInterrupt:
        complete = False
        if s_idx < n_samples and not np.isclose(rec_t[max(0, s_idx - 1)], k * dt):
            record(k)

    # Samples never reached (early stop) stay NaN; their times are still laid out.
    all_t = np.minimum(np.arange(n_samples) * every, n_steps) * dt
    rec_t = np.where(np.isnan(rec_t), all_t, rec_t)
    r_s, _, _ = evaluate_bank(bank, rec_t)  # (S, N, B, P)

    def out(a: NDArray | None) -> NDArray | None:
        """(S, N_internal, B, ...) -> (B, S, N_scenario, ...)."""
        return None if a is None else np.ascontiguousarray(np.moveaxis(a[:, inv], 2, 0))

    r_out = out(np.broadcast_to(r_s, r_s.shape[:2] + (B, P)))
    links, counts, stale_log = _links_by_variant(base, src, dst, perm, row_links, feed, k, B)
    return Result(
        t=rec_t,
        x=out(rec_x),
        v=out(rec_v),
        theta_hat=out(rec_th),
        p=out(rec_p),
        q=out(rec_q),
        r=r_out,
        r_avg=r_out.mean(axis=2),
        diverged=diverged,
        diverged_at=diverged_at,
        complete=complete,
        steps_done=k,
        wall_time_s=time.perf_counter() - start,
        ids=base.ids,
        kinds=tuple(a.kind for a in base.agents),
        links=links,
        link_counts=counts,
        stale_log=stale_log,
    )


class _AllDiverged(Exception):
    pass


def _spread(a: NDArray, p: int) -> NDArray:
    """``a`` of shape (..., 1) copied out to (..., p), contiguous (np.repeat is the fastest such copy)."""
    return np.repeat(a, p, axis=-1)


class NeighbourSum:
    """Per-agent sums of per-edge terms, strictly sequential in neighbour order.

    ``terms`` rows are directed edges sorted by source, then by neighbour id;
    agent i's sum is ``((t_i1 + t_i2) + t_i3) + ...`` in that order, which is
    exactly what an agent process computes from its neighbours' messages. (numpy's
    ``add.reduceat`` and ``add.at`` reorder the additions, and are slower.)
    Agents are visited by decreasing degree so that the k-th neighbour slot is a
    prefix of them (an ELL layout): the work is O(E) with dmax vector operations.

    Parameters
    ----------
    src : ndarray of int, shape (M,)
        Source agent of each directed edge, sorted.
    dst : ndarray of int, shape (M,)
        Neighbour of each directed edge, ascending by id within a source.
    n : int
        Number of agents.
    """

    def __init__(self, src: NDArray, dst: NDArray, n: int) -> None:
        deg = np.bincount(src, minlength=n)
        first = np.r_[0, np.cumsum(deg)[:-1]]
        order = np.argsort(-deg, kind="stable")
        self.n = n
        self.slots = [
            (int((deg > k).sum()), first[order[: int((deg > k).sum())]] + k) for k in range(int(deg.max(initial=0)))
        ]
        self.order = order
        self.rank = np.empty(n, dtype=np.intp)
        self.rank[order] = np.arange(n)
        self.nbr = [dst.take(rows) for _, rows in self.slots]  # the k-th neighbour of each agent in slot k
        self.sorted = bool((order == np.arange(n)).all())
        self.full = bool(deg.min(initial=0) > 0)

    def __call__(self, terms: NDArray) -> NDArray:
        """Sum ``terms`` of shape (M, *rest) per agent, to shape (n, *rest)."""
        rest = terms.shape[1:]
        if not self.slots:
            return np.zeros((self.n, *rest))
        t2 = terms.reshape(terms.shape[0], -1)
        acc = t2.take(self.slots[0][1], axis=0)  # the method: np.take adds a Python wrapper per call
        if len(acc) < self.n:  # agents without neighbours (a one-agent run) sum to zero
            acc = np.concatenate([acc, np.zeros((self.n - len(acc), t2.shape[1]))])
        for nk, rows in self.slots[1:]:
            acc[:nk] += t2.take(rows, axis=0)
        if not self.sorted:
            acc = acc.take(self.rank, axis=0)
        return acc.reshape(self.n, *rest)

    def laplacian(self, x: NDArray) -> NDArray:
        """``sum_j (x_i - x_j)`` per agent, the same sequential sum as ``self(EdgeDiff(src, dst)(x))``.

        Slot by slot, without materialising the per-edge differences: about 40 % less memory traffic.
        """
        rest = x.shape[1:]
        if not self.slots:
            return np.zeros_like(x)
        x2 = x.reshape(self.n, -1)
        xs = x2 if self.sorted else x2.take(self.order, axis=0)
        nbr = self.nbr
        n0 = self.slots[0][0]
        acc = (xs if n0 == self.n else xs[:n0]) - x2.take(nbr[0], axis=0)
        if n0 < self.n:
            acc = np.concatenate([acc, np.zeros((self.n - n0, x2.shape[1]))])
        for (nk, _), cols in zip(self.slots[1:], nbr[1:], strict=True):
            if nk == self.n:  # every agent has a k-th neighbour (a regular graph): no prefix views
                acc += xs - x2.take(cols, axis=0)
            else:
                acc[:nk] += xs[:nk] - x2.take(cols, axis=0)
        if not self.sorted:
            acc = acc.take(self.rank, axis=0)
        return acc.reshape(self.n, *rest)


class EdgeDiff:
    """``z_i - z_j`` for every directed edge (i, j), shape (M, *rest), from z of shape (N, *rest)."""

    def __init__(self, src: NDArray, dst: NDArray) -> None:
        self.src, self.dst = src, dst
        self.n_edges = len(src)

    def __call__(self, z: NDArray) -> NDArray:
        """Gather both ends with ``np.take`` on a 2-D view (an order of magnitude faster than 3-D fancy indexing)."""
        z2 = z.reshape(z.shape[0], -1)
        d = z2.take(self.src, axis=0) - z2.take(self.dst, axis=0)
        return d.reshape(self.n_edges, *z.shape[1:])


class _Hold:
    """Control periods: which agents update at a step, each group's held input, the controller step ``period dt``.

    An agent with period P and offset O updates at steps k >= O with (k - O) % P == 0;
    between updates its input is held (zero before the first), and its controller
    states (theta_hat, the filter) move by ``P dt`` times their rate at each update.
    """

    def __init__(self, groups: list[_Group], x: NDArray, period: NDArray, offset: NDArray, dt: float) -> None:
        self.period, self.offset = period, offset
        h1 = (period.astype(float) * dt)[:, :, None]
        self.h = _spread(h1, x.shape[-1])  # (N, B, P), for the filter
        self.h1 = h1  # (N, B, 1), for theta_hat (of any length)
        self.u = {g.sl.start: np.zeros_like(x[g.sl]) for g in groups if g.kind != "single"}

    def at(self, k: int) -> NDArray:
        """Which agents update at step k, shape (N, B, 1)."""
        return (((k - self.offset) % self.period == 0) & (k >= self.offset))[:, :, None]

    def input(self, sl: slice, upd: NDArray, u: NDArray) -> NDArray:
        """The input group ``sl`` applies: the law's ``u`` where it updates, the held one elsewhere (kept)."""
        held = self.u[sl.start]
        held[...] = np.where(upd[sl], u, held)
        return held


def _el_update(
    plant: PointMass | TwoLinkArm,
    xs: NDArray,
    vs: NDArray,
    ths: NDArray,
    u: NDArray,
    thd: NDArray,
    sl: slice,
    upd: NDArray | None,
    hold: _Hold | None,
    dt: float,
) -> NDArray:
    """An Euler-Lagrange group's adaptation step (in place) and its plant's acceleration under the input applied.

    Without control periods (``upd`` None) the input is the law's and theta_hat moves by
    ``dt`` times its rate; with them, the held input and ``period dt`` at the group's updates.
    """
    if upd is None:
        ths += dt * thd
        return plant.acceleration(xs, vs, u)
    assert hold is not None
    ths[...] = np.where(upd[sl], ths + hold.h1[sl] * thd, ths)
    return plant.acceleration(xs, vs, hold.input(sl, upd, u))


def _neighbour_terms(
    alg: int,
    edge_wise: bool,
    sw: law.Switch,
    x: NDArray,
    pf: NDArray | None,
    qf: NDArray | None,
    recv: NDArray,
    send: NDArray,
    nsum: NeighbourSum,
    edge_diff: EdgeDiff,
    feed: LinkFeed | None,
    B: int,
    P: int,
) -> Callable[[int, int, NDArray | None, NDArray | None], NDArray]:
    """The one place neighbour data enters a step, as ``f(c, k, beta_i, gain)``.

    It returns Algorithm 1's ``e_i`` or Algorithm 2's filter coupling, shape (N, B, P).
    Without impairments the neighbours' states of step k are read directly; with
    them, each receiver's held value of each link (``feed``), an inactive link's
    term being 0. ``beta_i`` is the filter gain of step k, shape (N, B, 1);
    ``gain`` the node-wise gain (N, B, P) or, unimpaired, the edge-wise one (M, B, P).
    """
    has_edges = edge_diff.n_edges > 0
    M = len(recv)

    if feed is None:
        if alg == 1:
            return lambda c, k, bt, gain: nsum.laplacian(x) if has_edges else np.zeros_like(x)

        def ideal2(c: int, k: int, bt: NDArray | None, gain: NDArray | None) -> NDArray:
            z = pf + qf  # type: ignore[operator]
            if edge_wise:
                return nsum(law.edge_coupling_terms(edge_diff(z), gain, sw))
            return law.node_coupling(nsum.laplacian(z), gain, sw)

        return ideal2

    N = x.shape[0]

    def own(a: NDArray) -> NDArray:
        """Receiver-side values of every edge, shape (M, B, width)."""
        return a.reshape(N, -1).take(recv, axis=0).reshape(M, B, a.shape[-1])

    if alg == 1:

        def sensed(c: int, k: int, bt: NDArray | None, gain: NDArray | None) -> NDArray:
            held, active = feed.feed(c, k, x)
            terms = own(x) - held.reshape(M, B, P)
            return nsum(terms if active is None else np.where(active.reshape(M, B, 1), terms, 0.0))

        return sensed

    def communicated(c: int, k: int, bt: NDArray | None, gain: NDArray | None) -> NDArray:
        # gain: the receiver's beta_i per edge (M, B, 1) edge-wise, its node-wise gain (N, B, P) otherwise.
        z = pf + qf  # type: ignore[operator]
        held, active = feed.feed(c, k, z, bt)  # type: ignore[arg-type]
        h3 = held.reshape(M, B, P + 1)
        dz = own(z) - h3[..., :P]

        def masked(terms: NDArray) -> NDArray:  # an inactive link's term is 0 on the receiver's side
            return terms if active is None else np.where(active.reshape(M, B, 1), terms, 0.0)

        if edge_wise:
            bij = _spread(law.edge_gain(gain, h3[..., P:]), P)  # type: ignore[arg-type]
            return nsum(masked(law.edge_coupling_terms(dz, bij, sw)))
        return law.node_coupling(nsum(masked(dz)), gain, sw)

    return communicated


def _build_alg1(
    x: NDArray,
    v: NDArray,
    th: dict[int, NDArray],
    beta: NDArray,
    alpha: NDArray,
    sw: law.Switch,
    groups: list[_Group],
    dt: float,
    hold: _Hold | None,
) -> Callable[[NDArray, NDArray, NDArray, NDArray, NDArray | None], None]:
    """The in-place Euler step of Algorithm 1, over views sliced once (the arrays are updated in place).

    ``step(r, vr, ar, e, upd)``: ``e`` is each agent's sensed ``sum_j (x_i - x_j)``;
    ``upd`` which agents update their control (None: all, every step).
    """
    laws = []
    for g in groups:
        sl = g.sl
        xs, vs, bs = x[sl], v[sl], beta[sl]
        if g.kind == "single":
            laws.append((0, sl, xs, vs, bs, None, None, None))
        elif g.kind == "double":
            laws.append((1, sl, xs, vs, bs, None, None, None))
        else:
            laws.append((2, sl, xs, vs, bs, alpha[sl], th[sl.start], g.plant))

    def step(r: NDArray, vr: NDArray, ar: NDArray, e: NDArray, upd: NDArray | None) -> None:
        updates = []
        for code, sl, xs, vs, bs, als, ths, plant in laws:
            if code == 0:
                u = law.alg1_single(xs, e[sl], r[sl], vr[sl], bs, sw)
                # a single integrator's velocity is its (held) input
                vs[...] = u if upd is None else np.where(upd[sl], u, vs)
            elif code == 1:
                u = law.alg1_double(xs, vs, e[sl], r[sl], vr[sl], ar[sl], bs, sw)
                updates.append((vs, u if upd is None else hold.input(sl, upd, u)))  # type: ignore[union-attr]
            else:
                u, thd = law.alg1_euler_lagrange(xs, vs, e[sl], r[sl], vr[sl], ar[sl], ths, bs, als, sw, plant)
                updates.append((vs, _el_update(plant, xs, vs, ths, u, thd, sl, upd, hold, dt)))
        np.add(x, dt * v, out=x)  # closure over x: no augmented assignment
        for vs, acc in updates:
            vs += dt * acc

    return step


def _build_alg2(
    x: NDArray,
    v: NDArray,
    th: dict[int, NDArray],
    pf: NDArray,
    qf: NDArray,
    eta: NDArray,
    kappa: NDArray,
    alpha: NDArray,
    mu: NDArray,
    sw: law.Switch,
    groups: list[_Group],
    edge_wise: bool,
    dt: float,
    hold: _Hold | None,
) -> Callable[[NDArray, NDArray, NDArray, NDArray, NDArray | None], None]:
    """The in-place Euler step of Algorithm 2 (filter and tracking laws), over views sliced once.

    ``step(r, vr, ar, coupling, upd)``: ``coupling`` is each agent's filter
    coupling; ``upd`` which agents update (None: all, every step).
    """
    laws = []
    for g in groups:
        sl = g.sl
        views = (x[sl], v[sl], pf[sl], qf[sl])
        if g.kind == "euler-lagrange":
            laws.append((2, sl, *views, mu[sl], alpha[sl], th[sl.start], g.plant))
        else:
            laws.append((0 if g.kind == "single" else 1, sl, *views, eta[sl], None, None, None))

    def step(r: NDArray, vr: NDArray, ar: NDArray, coupling: NDArray, upd: NDArray | None) -> None:
        _, qd = law.filter_derivative(pf, qf, coupling, r, vr, ar, kappa)
        updates = []
        for code, sl, xs, vs, ps, qs, g1, g2, ths, plant in laws:
            if code == 0:
                u = law.alg2_single(xs, ps, qs, g1, sw)
                vs[...] = u if upd is None else np.where(upd[sl], u, vs)
            elif code == 1:
                u = law.alg2_double(xs, vs, ps, qs, qd[sl], g1, sw)
                updates.append((vs, u if upd is None else hold.input(sl, upd, u)))  # type: ignore[union-attr]
            else:
                u, thd = law.alg2_euler_lagrange(xs, vs, ps, qs, qd[sl], ths, g1, g2, plant)
                updates.append((vs, _el_update(plant, xs, vs, ths, u, thd, sl, upd, hold, dt)))
        np.add(x, dt * v, out=x)  # closure over x: no augmented assignment
        for vs, acc in updates:
            vs += dt * acc
        if upd is None:
            np.add(pf, dt * qf, out=pf)
            np.add(qf, dt * qd, out=qf)
        else:
            h = hold.h  # type: ignore[union-attr]
            pf[...] = np.where(upd, pf + h * qf, pf)
            qf[...] = np.where(upd, qf + h * qd, qf)

    return step


def _links_by_variant(
    base: Scenario,
    recv: NDArray,
    send: NDArray,
    perm: NDArray,
    row_links: list[Link],
    feed: LinkFeed | None,
    steps_done: int,
    B: int,
) -> tuple[tuple[Link, ...], LinkCounts, NDArray]:
    """Every variant's links in scenario order (receivers in file order, senders ascending), counts, stale log.

    Ideal links have the counts of a perfect network: every message of every step
    offered and delivered at once. The stale log's rows are renumbered to that order.
    """
    M = len(recv)
    by_ends = {(int(perm[recv[e]]), int(perm[send[e]])): e for e in range(M)}
    index = {agent_id: n for n, agent_id in enumerate(base.ids)}
    order = [by_ends[(i, index[j])] for i, a in enumerate(base.agents) for j in a.neighbours]  # internal edges
    rows = np.array([e * B + b for b in range(B) for e in order], dtype=np.int64)
    links = tuple(row_links[r] for r in rows)
    if feed is not None:
        log = feed.sched.stale_log_array()
        where = np.empty(len(rows), dtype=np.int64)
        where[rows] = np.arange(len(rows))
        log[:, 0] = where[log[:, 0]]
        return links, feed.counts.rows(rows), log
    counts = LinkCounts.zeros(len(rows))
    counts.offered[:] = steps_done
    counts.delivered[:] = steps_done
    counts.delay_hist[:, 0] = steps_done
    return links, counts, np.zeros((0, 3), dtype=np.int64)


def _groups(cols: list[list[AgentSpec]]) -> list[_Group]:
    """Contiguous (kind, model) groups with batched plant parameters, shape (n_g, B)."""
    row0 = [col[0] for col in cols]
    out: list[_Group] = []
    k = 0
    while k < len(row0):
        kind, model = row0[k].kind, type(row0[k].plant)
        j = k
        while j < len(row0) and row0[j].kind == kind and type(row0[j].plant) is model:
            j += 1
        sl = slice(k, j)
        plant = None
        n_theta = 0
        if kind == "euler-lagrange":
            fields = [f for f in row0[k].plant.__dataclass_fields__ if f not in ("n_theta", "g0")]
            params = {
                f: np.array([[getattr(a.plant, f) for a in col] for col in cols[sl]], dtype=float) for f in fields
            }
            if model is TwoLinkArm:
                g0s = {a.plant.g0 for col in cols[sl] for a in col}
                if len(g0s) > 1:
                    raise ValueError("two-link arms of one run must share g0")
                plant = TwoLinkArm(**params, g0=g0s.pop())
            else:
                plant = PointMass(**params)
            n_theta = plant.n_theta
        out.append(_Group(kind, sl, plant, n_theta))
        k = j
    return out


def _check_compatible(scns: Sequence[Scenario]) -> None:
    base = scns[0]
    for n, s in enumerate(scns[1:], 1):
        same = (
            s.ids == base.ids
            and [a.kind for a in s.agents] == [a.kind for a in base.agents]
            and [type(a.plant) for a in s.agents] == [type(a.plant) for a in base.agents]
            and s.edges == base.edges
            and s.algorithm == base.algorithm
            and s.options.sign == base.options.sign
            and s.options.coupling == base.options.coupling
            and s.options.eps == base.options.eps
            and s.run.dt == base.run.dt
            and s.run.n_steps == base.run.n_steps
            and s.run.sample_every == base.run.sample_every
            and s.dim == base.dim
        )
        if not same:
            raise ValueError(
                f"variant {n} differs from variant 0 in ids, kinds, plant models, graph, algorithm, "
                "options, dt, T or sampling; a batch may vary only gains, references, plant parameters "
                "and initial states"
            )


__all__ = ["Result", "simulate", "simulate_batch"]
