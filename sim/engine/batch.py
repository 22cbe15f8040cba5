"""The in-process simulator: forward Euler of the whole closed loop, stepped by compiled code.

One call integrates a batch of B variants of a scenario that share the agents'
ids, kinds, plant models, graph, algorithm, options, dt and T (gains,
references, plant parameters and initial states may differ). This module lays
out the run in numpy (state arrays ``(N, B, p)``, agents sorted by kind, the
directed edges sorted by receiver then neighbour id), evaluates each chunk's
references, filter gains and link schedules in numpy, and hands the chunk to
the compiled loop of :mod:`sim.engine.compiled`, which calls the laws of
:mod:`agents.model.laws` as an agent process does. Every neighbour sum runs in the
same order (ascending neighbour id) as an agent process computes it.

Conventions (those of the independent reference in ``tests/data``): every state
(x, v, theta_hat, p, q) is updated at once from the previous step's values; the
sample at t is taken before the step from t; t_k = k dt; filter p(0) = x(0),
q(0) = 0. A single integrator's recorded velocity is the input it last applied.

Divergence (a non-finite state, or one above ``DIVERGED_ABS``) is checked at
every sample; a diverged variant is frozen at NaN and reported, and the run
stops early once every variant has diverged. A variant that diverged at step k
reports what it would alone: ``steps_done = k`` and the link counts and stale
intervals of its first k steps (as the run of k steps), whatever the batch. A stop request (Ctrl-C) is seen
between two chunks; what ran is returned, ``complete=False``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.counts import LinkCounts
from agents.channel.models import Link
from agents.model import controllers as law
from agents.model.plants import TwoLinkArm
from agents.model.references import bank_of, evaluate_bank
from agents.model.spec import AgentSpec
from agents.model.stepper import DIVERGED_ABS
from sim.engine import compiled
from sim.engine.linkfeed import LinkFeed
from sim.engine.records import (
    QUANTITIES,
    AgentTables,
    ChunkReferences,
    ChunkSpan,
    Divergence,
    Neighbours,
    RunSettings,
    Samples,
    State,
    engine_order,
)
from sim.scenario.budget import chunk_steps
from sim.scenario.model import Scenario


@dataclass(frozen=True)
class FirstBad:
    """The first value of a run found non-finite or above the divergence bound, step by step.

    Attributes
    ----------
    agent : int
        The agent's id.
    quantity : str
        ``x``, ``v``, ``theta_hat``, or Algorithm 2's filter ``p`` or ``q``.
    component : int
        Its component (a joint, an axis, a parameter), from 0.
    t : float
        The time of the state holding it, s.
    """

    agent: int
    quantity: str
    component: int
    t: float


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
        Euler steps run (in a batch: by the variants that ran longest). A diverged run
        stopped at the step whose sample it failed; its link counts and stale intervals
        are those of its steps, nothing after.
    wall_time_s : float
    variant_steps : ndarray of int, shape (B,), or None
        Each variant's ``steps_done`` (batch results only).
    theta_hat_max : ndarray, shape ([B,] N, n_theta_max), or None
        The largest ``|theta_hat|`` over every step run, up to the first state beyond the divergence
        bound (what a run sampling every step records); NaN for agents that are not Euler-Lagrange
        and for padding; None when not known (then the samples are all there is).
    first_bad : FirstBad or None, or tuple of them (one per variant)
        Where a diverged run's first value beyond the bound was, found step by step.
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
    variant_steps: NDArray | None = None
    theta_hat_max: NDArray | None = None
    first_bad: FirstBad | tuple[FirstBad | None, ...] | None = None

    @classmethod
    def of_run(cls, scn: Scenario, r: NDArray, **attrs: Any) -> Result:
        """The one way a run's result is built, by the engine and by the launcher alike.

        What follows from the scenario and the references is derived here: ``r_avg``
        (the mean over the agent axis of ``r``, shape ``([B,] S, N, p)``), ``ids`` and
        ``kinds`` in scenario order. ``attrs`` are the other attributes, by name.
        """
        return cls(r=r, r_avg=r.mean(axis=-2), ids=scn.ids, kinds=tuple(a.kind for a in scn.agents), **attrs)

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
            self.steps_done if self.variant_steps is None else int(self.variant_steps[b]),
            self.wall_time_s,
            self.ids,
            self.kinds,
            self.links[b * self._n_links : (b + 1) * self._n_links] if self.links else (),
            self._variant_counts(b),
            self._variant_stale_log(b),
            theta_hat_max=pick(self.theta_hat_max),
            first_bad=self.first_bad[b] if isinstance(self.first_bad, tuple) else self.first_bad,
        )

    def _variant_counts(self, b: int) -> LinkCounts | None:
        if self.link_counts is None:
            return None
        if np.ndim(self.diverged) == 0 or len(self.diverged) == 1:  # type: ignore[arg-type]
            return self.link_counts  # one variant: its rows are all of them, in order (no 100 MB copy)
        return self.link_counts.rows(self._variant_rows(b))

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

    Internally the state is laid out ``(N, B, p)``; the compiled loop steps each
    variant through a chunk in turn, so a variant's arithmetic never depends on
    the others: a batch equals its variants run one by one, bit for bit.

    Raises
    ------
    ValueError
        If the variants differ in anything but gains, references, plant
        parameters and initial states.
    """
    start = time.perf_counter()
    _check_compatible(scns)
    lay = _lay_out(scns)
    batch = _Batch.of(scns, lay)
    compiled.announce()
    k, complete = batch.run(progress, stop)
    compiled.ready()
    return batch.result(scns[0], lay, k, complete, start)


@dataclass
class _Layout:
    """A batch in the compiled loop's order: agents sorted by kind (then scenario order), edges by receiver."""

    perm: NDArray  # perm[k]: the scenario index of internal agent k
    inv: NDArray  # inv[i]: the internal index of scenario agent i
    cols: list[list[AgentSpec]]  # cols[k][b]: internal agent k of variant b
    src: NDArray  # each directed edge's agent, sorted, then by neighbour id: the order of every neighbour sum
    dst: NDArray  # its neighbour
    # Row e * B + b: internal edge e (its n-th neighbour of agent k, in neighbour order) of variant b.
    row_links: list[Link]


def _lay_out(scns: Sequence[Scenario]) -> _Layout:
    """The internal order of the agents and edges of compatible variants, and every link row."""
    base = scns[0]
    B, N = len(scns), len(base.agents)

    perm = np.array(engine_order(base.agents))
    inv = np.empty(N, dtype=int)
    inv[perm] = np.arange(N)
    cols = [[s.agents[i] for s in scns] for i in perm]
    id_to_int = {base.agents[i].id: int(inv[i]) for i in range(N)}
    src_l: list[int] = []
    dst_l: list[int] = []
    for k in range(N):
        for j in cols[k][0].neighbours:
            src_l.append(k)
            dst_l.append(id_to_int[j])
    src, dst = np.array(src_l, dtype=np.intp), np.array(dst_l, dtype=np.intp)
    slot = [n for k in range(N) for n in range(len(cols[k][0].neighbours))]
    agent_links = [[a.links() for a in col] for col in cols]  # once per agent: links() builds them all
    row_links = [agent_links[k][b][n] for k, n in zip(src_l, slot, strict=True) for b in range(B)]
    return _Layout(perm, inv, cols, src, dst, row_links)


@dataclass
class _Batch:
    """A batch laid out for the compiled loop: its records, its reference bank, its link feed."""

    settings: RunSettings
    tables: AgentTables
    graph: Neighbours
    state: State
    samples: Samples
    fate: Divergence
    bank: Any  # the references of every agent (of every variant unless shared), as bank_of builds them
    filter_tables: tuple[NDArray, NDArray]  # eta and gamma (N, B, 1): Algorithm 2's filter gain
    feed: LinkFeed | None  # None when every link is ideal
    n_steps: int
    chunk: int

    @classmethod
    def of(cls, scns: Sequence[Scenario], lay: _Layout) -> _Batch:
        """The records of the variants ``scns`` laid out as ``lay``, before their first step."""
        base = scns[0]
        B, N, P = len(scns), len(base.agents), base.dim
        dt, n_steps, every, alg = base.run.dt, base.run.n_steps, base.run.sample_every, base.algorithm
        tables = _agent_tables(lay.cols, P)
        state = _initial_state(lay.cols, tables, alg)
        # Variants sharing their references share one bank, broadcast over B.
        shared_refs = all(len({a.reference for a in col}) == 1 for col in lay.cols)
        bank = bank_of([[col[0].reference] if shared_refs else [a.reference for a in col] for col in lay.cols])
        n_samples = n_steps // every + 1 + (1 if n_steps % every else 0)
        # Where each variant stopped (a diverged one: its failed sample).
        none = np.full(B, -1, dtype=np.int64)
        fate = Divergence(
            np.zeros(B, dtype=bool), np.full(B, np.nan), np.full(B, n_steps, dtype=np.int64),
            none.copy(), none.copy(), none.copy(), none.copy(),
        )  # fmt: skip
        # Impairments: links that are not ideal (delay, loss, noise, hold, a sender that updates
        # less often) make every receiver read a per-link held value instead of its neighbour's state.
        feed = None
        if not _all_ideal(lay.row_links):
            width, noise_dim = P + (1 if alg == 2 else 0), P if alg == 1 else 0
            feed = LinkFeed(lay.row_links, lay.src, lay.dst, N, B, width, noise_dim, dt, n_steps)
        # Chunk arrays scale with agents (references, gains) and, under impairments, with links (schedule);
        # a chunk is also short enough that progress and Ctrl-C are seen a few times a second.
        chunk = chunk_steps(n_steps, B, N, P, len(lay.src) if feed is not None else 0)
        settings = RunSettings(
            algorithm=int(alg),
            edge_wise=base.options.coupling == "edge",
            impaired=feed is not None,
            noise_on=feed is not None and feed.noise_dim > 0,
            shared_refs=bool(shared_refs),
            sample_every=int(every),
            dt=float(dt),
            switch_width=float(base.options.switch.width),
            limit=float(DIVERGED_ABS),
            leak=float(base.options.leak),
        )
        first = np.r_[0, np.cumsum(np.bincount(lay.src, minlength=N))].astype(np.int64)
        graph = Neighbours(first, lay.dst.astype(np.int64))
        filter_tables = tables.gains[:, :, 2:3], tables.gains[:, :, 4:5]
        samples = _sample_arrays(n_samples, state, alg)
        return cls(settings, tables, graph, state, samples, fate, bank, filter_tables, feed, n_steps, chunk)

    @property
    def n_samples(self) -> int:
        """Samples of the whole run."""
        return len(self.samples.x)

    def run(self, progress: Callable[[float], None] | None, stop: threading.Event | None) -> tuple[int, bool]:
        """Step chunk by chunk to the end, or until every variant diverged or ``stop``: steps run, whether whole."""
        n_steps, fate = self.n_steps, self.fate
        k = 0
        last_progress: float | None = None
        no_feed = LinkFeed.idle(self.state.x.shape[2] + (1 if self.settings.algorithm == 2 else 0))
        try:
            with np.errstate(all="ignore"):  # divergence is detected explicitly at samples
                while k < n_steps:
                    if stop is not None and stop.is_set():
                        raise KeyboardInterrupt  # between two chunks, so the state is whole
                    kk = min(self.chunk, n_steps - k)
                    refs = self.references(k, kk)
                    if self.feed is not None:
                        self.feed.start_chunk(kk, fate.diverged)
                    links = (self.feed or no_feed).arrays()
                    compiled.run_chunk(self.settings, ChunkSpan(k, kk), self.tables, self.graph, self.state, refs,
                                       links, self.samples, fate)  # fmt: skip
                    if fate.diverged.all():
                        k = int(fate.stop_step.max())
                        raise _AllDiverged
                    k += kk
                    now = time.perf_counter()
                    if progress is not None and (last_progress is None or now - last_progress > 0.25):
                        progress(k / n_steps)
                        last_progress = now
                self.record(n_steps, self.n_samples - 1)
        except _AllDiverged:
            pass
        except KeyboardInterrupt:
            return k, False
        return k, True

    def references(self, k: int, kk: int) -> ChunkReferences:
        """The references of steps ``k .. k + kk - 1`` (kk, N, B or 1, P) and, under Algorithm 2, the filter gains."""
        tc = (k + np.arange(kk)) * self.settings.dt
        refs = tuple(np.ascontiguousarray(a) for a in evaluate_bank(self.bank, tc))
        beta = _NO_GAIN
        if self.settings.algorithm == 2:
            beta = np.ascontiguousarray(law.filter_gain(*refs, *self.filter_tables)[..., 0])  # (kk, N, B)
        return ChunkReferences(*refs, beta)

    def record(self, k: int, sample: int) -> None:
        """Write the state of step ``k`` as ``sample`` of every variant still running."""
        compiled.record_all(k, sample, self.settings, self.tables.kinds, self.state, self.samples, self.fate)

    def result(self, base: Scenario, lay: _Layout, k: int, complete: bool, start: float) -> Result:
        """The batch's result after ``k`` steps (an interrupted run: its state at ``k`` as one more sample)."""
        every, dt, n_steps, n_samples = self.settings.sample_every, self.settings.dt, self.n_steps, self.n_samples
        # Samples never reached (early stop) stay NaN; their times are still laid out.
        rec_t = np.minimum(np.arange(n_samples) * every, n_steps) * dt
        if not complete:
            s_idx = -(-k // every)  # the samples before step k
            if s_idx < n_samples and not np.isclose(rec_t[max(0, s_idx - 1)], k * dt):
                self.record(k, s_idx)  # what ran is written: the state of the interruption as one more sample
                rec_t[s_idx] = k * dt
        r_s, _, _ = evaluate_bank(self.bank, rec_t)  # (S, N, B, P)

        def out(a: NDArray) -> NDArray:
            """(S, N_internal, B, ...) -> (B, S, N_scenario, ...)."""
            return np.ascontiguousarray(np.moveaxis(a[:, lay.inv], 2, 0))

        B, P = self.state.x.shape[1], self.state.x.shape[2]
        alg2 = self.settings.algorithm == 2
        steps = np.minimum(self.fate.stop_step, k)  # a variant's steps end where it diverged, or with the run's
        links, counts, stale_log = _links_by_variant(base, lay.src, lay.dst, lay.perm, lay.row_links, self.feed, steps)
        return Result.of_run(
            base,
            out(np.broadcast_to(r_s, r_s.shape[:2] + (B, P))),
            t=rec_t,
            x=out(self.samples.x),
            v=out(self.samples.v),
            theta_hat=out(self.samples.theta_hat),
            p=out(self.samples.p) if alg2 else None,
            q=out(self.samples.q) if alg2 else None,
            diverged=self.fate.diverged,
            diverged_at=self.fate.at,
            complete=complete,
            steps_done=k,
            wall_time_s=time.perf_counter() - start,
            links=links,
            link_counts=counts,
            stale_log=stale_log,
            variant_steps=steps,
            theta_hat_max=out(self.theta_hat_max()[None])[:, 0],
            first_bad=self.first_bad(base, lay),
        )

    def theta_hat_max(self) -> NDArray:
        """The running max of ``|theta_hat|``, (N, B, n_theta), NaN where an agent has no such estimate."""
        tmax = self.state.theta_hat_max.copy()
        n_theta = np.array(compiled.N_THETA)[self.tables.kinds]
        padding = np.arange(tmax.shape[2])[None, :] >= n_theta[:, None]  # (N, n_theta)
        return np.where(padding[:, None, :], np.nan, tmax)

    def first_bad(self, base: Scenario, lay: _Layout) -> tuple[FirstBad | None, ...]:
        """Each variant's first value beyond the bound (None where none was), in scenario ids."""
        fate, dt = self.fate, self.settings.dt
        return tuple(
            None
            if fate.first_step[b] < 0
            else FirstBad(
                agent=int(base.agents[int(lay.perm[fate.agent[b]])].id),
                quantity=QUANTITIES[int(fate.quantity[b])],
                component=int(fate.component[b]),
                t=float(fate.first_step[b]) * dt,
            )
            for b in range(len(fate.diverged))
        )


def _initial_state(cols: list[list[AgentSpec]], tables: AgentTables, alg: int) -> State:
    """The state before the first step: x0, v0, theta_hat0, the filter p(0) = x(0), q(0) = 0, no input held."""
    N, B, P = len(cols), len(cols[0]), cols[0][0].dim
    x = np.array([[a.x0 for a in col] for col in cols], dtype=float)
    v = np.array([[a.v0 for a in col] for col in cols], dtype=float)
    th = tables.theta_hat0.copy()  # the state; the table stays the initial estimates the adaptation may leak to
    pf = x.copy() if alg == 2 else np.zeros((N, B, P))
    qf = np.zeros_like(x)
    return State(x, v, th, pf, qf, np.zeros_like(x), np.abs(th))


def _sample_arrays(n_samples: int, state: State, alg: int) -> Samples:
    """NaN-filled samples, internal layout (S, N, B, ·), reordered once at the end; p, q only under Algorithm 2."""
    N, B, P = state.x.shape
    rec_x = np.full((n_samples, N, B, P), np.nan)
    return Samples(
        rec_x,
        np.full_like(rec_x, np.nan),
        np.full((n_samples, N, B, state.theta_hat.shape[-1]), np.nan),
        np.full_like(rec_x, np.nan) if alg == 2 else np.zeros((1, 1, 1, 1)),
        np.full_like(rec_x, np.nan) if alg == 2 else np.zeros((1, 1, 1, 1)),
    )


class _AllDiverged(Exception):
    pass


def _all_ideal(links: list[Link]) -> bool:
    """Whether every link is ideal, each distinct channel model judged once (60,000 links share a few)."""
    judged: dict[int, bool] = {}
    for lk in links:
        if lk.src_period != 1 or lk.src_offset != 0:
            return False
        ok = judged.get(id(lk.model))
        if ok is None:
            ok = judged[id(lk.model)] = lk.model.ideal
        if not ok:
            return False
    return True


# Algorithm 1 has no filter gains: a placeholder of the shape the compiled loop takes.
_NO_GAIN = np.zeros((1, 1, 1))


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


def _links_by_variant(
    base: Scenario,
    recv: NDArray,
    send: NDArray,
    perm: NDArray,
    row_links: list[Link],
    feed: LinkFeed | None,
    steps: NDArray,
) -> tuple[tuple[Link, ...], LinkCounts, NDArray]:
    """Every variant's links in scenario order (receivers in file order, senders ascending), counts, stale log.

    Each variant is counted over its own ``steps`` (B,). Ideal links have the counts of
    a perfect network: every message of every step offered and delivered at once. The
    stale log's rows are renumbered to that order.
    """
    B = len(steps)
    N = len(base.agents)
    index = {agent_id: n for n, agent_id in enumerate(base.ids)}
    # Internal edge of each scenario-order edge, matched by its ends' scenario indices (vectorised: 60,000 edges).
    internal_key = perm[recv].astype(np.int64) * N + perm[send]
    by_key = np.argsort(internal_key, kind="stable")
    wanted = np.array([i * N + index[j] for i, a in enumerate(base.agents) for j in a.neighbours], dtype=np.int64)
    order = by_key[np.searchsorted(internal_key, wanted, sorter=by_key)]
    rows = (order[None, :] * B + np.arange(B, dtype=np.int64)[:, None]).ravel()  # variant by variant
    links = tuple(row_links[r] for r in rows.tolist())
    if feed is not None:
        feed.end_variants(steps)
        log = feed.stale_log()
        where = np.empty(len(rows), dtype=np.int64)
        where[rows] = np.arange(len(rows))
        log[:, 0] = where[log[:, 0]]
        return links, feed.counts.rows(rows), log
    counts = LinkCounts.zeros(len(rows))
    per_row = np.repeat(steps, len(order))  # rows variant by variant
    counts.offered[:] = per_row
    counts.delivered[:] = per_row
    counts.delay_hist[:, 0] = per_row
    return links, counts, np.zeros((0, 3), dtype=np.int64)


def _agent_tables(cols: list[list[AgentSpec]], P: int) -> AgentTables:
    """The tables of :class:`AgentTables` from ``cols[k][b]``, internal agent k of variant b."""
    N, B = len(cols), len(cols[0])
    kinds = np.zeros(N, dtype=np.int64)
    plant = np.zeros((N, B, 6))
    for k, col in enumerate(cols):
        a0 = col[0]
        if a0.kind == "double":
            kinds[k] = compiled.DOUBLE
        elif a0.kind == "euler-lagrange" and isinstance(a0.plant, TwoLinkArm):
            kinds[k] = compiled.ARM
            for b, a in enumerate(col):
                plant[k, b] = (a.plant.g0, *a.plant.theta.tolist())  # type: ignore[union-attr]
        elif a0.kind == "euler-lagrange":
            kinds[k] = compiled.POINT_MASS
            plant[k, :, :2] = [(a.plant.m, a.plant.c) for a in col]  # type: ignore[union-attr]
    n_theta_max = max(len(a.theta_hat0) for col in cols for a in col) if kinds.max(initial=0) >= 2 else 1
    th = np.zeros((N, B, n_theta_max))
    for k, col in enumerate(cols):
        for b, a in enumerate(col):
            th[k, b, : len(a.theta_hat0)] = a.theta_hat0
    gains = np.array(
        [
            [(a.gains.beta, a.gains.alpha, a.gains.eta, a.gains.kappa, a.gains.gamma, a.gains.mu) for a in col]
            for col in cols
        ],
        dtype=float,
    )
    period = np.array([[a.period for a in col] for col in cols], dtype=np.int64)
    offset = np.array([[a.offset for a in col] for col in cols], dtype=np.int64)
    return AgentTables(kinds, gains, plant, period, offset, th)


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
            and s.options.leak == base.options.leak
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


__all__ = ["FirstBad", "Result", "simulate", "simulate_batch"]
