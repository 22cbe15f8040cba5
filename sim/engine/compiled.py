"""The engine's step loop, compiled: the laws of :mod:`agents.model.laws` under numba, one chunk of steps a call.

The laws are not copied here: :func:`agents.model.laws.bind` clones each law with
``numba.njit`` so that a law calling another law calls its compiled twin, and
the loop below calls those twins. It is compiled without fast-math, so every
operation is the IEEE operation an agent process performs in Python on the same
floats, in the same order: a lockstep networked run equals the engine bit for
bit, and so do a batch and its variants run one by one (variants never share
arithmetic).

What stays in numpy, per chunk, in :mod:`sim.engine.batch`: the references and
Algorithm 2's filter gain (numpy's ``sin`` may differ from libm's in the last
bit, and an agent evaluates its reference with numpy too), and the layout of
the link schedules (:mod:`sim.engine.linkfeed`). The schedules themselves (the
draws, the held messages and counts, the sensing noise) are the loops of
:mod:`agents.channel.loops`, compiled here (:data:`CHANNEL_LOOPS`), the same schedules
an agent computes in numpy. The loop runs variant by variant, each over
the chunk's steps: per step the neighbour terms of every agent (from the
neighbours' states, or from the values each receiver holds of its links),
then each agent's law, plant and controller states, all from the values of
that step.

Compiled code is cached on disk (``cache=True``) in a user cache folder, so a
read-only install works: ``$NUMBA_CACHE_DIR/hetdat`` when that is set, else
``$XDG_CACHE_HOME/hetdat/numba`` (``~/.cache/hetdat/numba``), in a sub-folder
named after a hash of the sources it compiles (numba does not notice a change in
a callee's file). The first run after an install compiles and says so on stderr.
"""

from __future__ import annotations

import ast
import hashlib
import math
import os
import sys
import time
import types
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numba
import numpy as np

import agents.channel.loops
import agents.model.laws

# Kinds as the loop knows them.
SINGLE, DOUBLE, POINT_MASS, ARM = 0, 1, 2, 3
N_THETA = (0, 0, 2, 5)


def _assigned_names(path: Path) -> set[str]:
    """The names a module's own top-level assignments bind (not the names it imports)."""
    names = set()
    for node in ast.parse(path.read_bytes()).body:
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, ast.AnnAssign):
            targets = [node.target]
        else:
            continue
        names.update(n.id for target in targets for n in ast.walk(target) if isinstance(n, ast.Name))
    return names


def _names_read(code: types.CodeType) -> set[str]:
    """The global (and attribute) names a code object and the code objects nested in it read."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _names_read(const)
    return names


def sources_of(functions: Sequence[Callable[..., Any]]) -> list[Path]:
    """The source files ``functions`` are compiled from: their own, and those of the project's names they read.

    Numba compiles a global in as it is when the function is compiled, so each
    one read counts: a project module (read as ``module.name``) or function with its
    file, a constant with the file of the project module that assigns it at top
    level (not of one that imports it). The project is the top-level packages of
    ``functions`` (``agents``).
    """
    packages = {fn.__module__.partition(".")[0] for fn in functions}
    project = [
        m
        for name, m in list(sys.modules.items())
        if name.partition(".")[0] in packages and getattr(m, "__file__", None)
    ]
    assigned: dict[str, set[str]] = {}
    paths = set()
    for fn in functions:
        paths.add(Path(fn.__code__.co_filename).resolve())
        env = fn.__globals__
        for name in sorted(_names_read(fn.__code__) & env.keys()):
            value = env[name]
            if isinstance(value, types.ModuleType) or hasattr(value, "__code__"):
                file = value.__code__.co_filename if hasattr(value, "__code__") else getattr(value, "__file__", None)
                owner = value.__name__ if isinstance(value, types.ModuleType) else value.__module__
                if file and owner and owner.partition(".")[0] in packages:
                    paths.add(Path(file).resolve())
                continue
            for m in project:
                if name in vars(m) and vars(m)[name] is value:
                    if m.__file__ not in assigned:
                        assigned[m.__file__] = _assigned_names(Path(m.__file__))
                    if name in assigned[m.__file__]:
                        paths.add(Path(m.__file__).resolve())
    return sorted(paths)


def compiled_sources() -> list[Path]:
    """Every source the engine's compiled code is built from: the laws and loops it binds, what they read, this file."""
    bound = [*agents.model.laws.bind().values(), *agents.channel.loops.bind().values()]
    # numba keys a NamedTuple argument by its field types, not their names: records.py is a source too.
    records = Path(__file__).resolve().with_name("records.py")
    return sorted({*sources_of(bound), Path(__file__).resolve(), records})


def cache_key(paths: Sequence[Path]) -> str:
    """A hash of the bytes of ``paths`` (in that order), numba's version and Python's: the name of a cache folder."""
    digest = hashlib.sha256()
    for path in paths:
        data = path.read_bytes()
        # Each file's length too: bytes moved from one file to the next change the key.
        digest.update(f"{len(data)}:".encode())
        digest.update(data)
    digest.update(f"{numba.__version__} {sys.version_info[:2]}".encode())
    return digest.hexdigest()[:16]


def cache_dir() -> Path:
    """The folder of this engine's compiled code: user-wide, one sub-folder per version of its sources."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        base = Path(os.environ["NUMBA_CACHE_DIR"]) / "hetdat"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "hetdat" / "numba"
    return base / cache_key(compiled_sources())


_CACHE = cache_dir()
# Read by numba when each function below is decorated: where its cache index and objects go.
numba.config.CACHE_DIR = str(_CACHE)


_READY = _CACHE / "compiled"  # written once the loop has run from this folder: its code is cached
_announced = False


def announce() -> None:
    """Say on stderr, once per process, that the engine compiles now (no compiled code in its cache yet)."""
    global _announced
    if not _announced and not _READY.exists():
        print(f"hetdat: compiling the engine (first run only, cached in {_CACHE}) ...", file=sys.stderr, flush=True)
    _announced = True


def ready() -> None:
    """Note that the loop ran (so it is compiled, and cached if the folder is writable)."""
    if not _READY.exists():
        try:
            _READY.write_text(f"{time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        except OSError:
            pass  # a read-only cache compiles in every process; nothing to note


def _jit(fn):
    if fn.__name__ in agents.channel.loops.INLINE:
        return numba.njit(cache=True, inline="always")(fn)
    return numba.njit(cache=True)(fn)


_LAW = agents.model.laws.bind(_jit)
alg1_single = _LAW["alg1_single"]
alg1_double = _LAW["alg1_double"]
alg1_el_signals = _LAW["alg1_el_signals"]
alg1_el_input = _LAW["alg1_el_input"]
edge_gain = _LAW["edge_gain"]
node_coupling = _LAW["node_coupling"]
edge_coupling_term = _LAW["edge_coupling_term"]
filter_derivative = _LAW["filter_derivative"]
alg2_single = _LAW["alg2_single"]
alg2_double = _LAW["alg2_double"]
alg2_el_signals = _LAW["alg2_el_signals"]
alg2_el_input = _LAW["alg2_el_input"]
adapt = _LAW["adapt"]
dot = _LAW["dot"]
point_mass_y_theta = _LAW["point_mass_y_theta"]
point_mass_acceleration = _LAW["point_mass_acceleration"]
arm_y_theta = _LAW["arm_y_theta"]
arm_yt_s = _LAW["arm_yt_s"]
arm_acceleration = _LAW["arm_acceleration"]
# The channel's draws as loops (agents/channel/loops.py), compiled the same way: the agent's draws, bit for bit.
CHANNEL_LOOPS = agents.channel.loops.bind(_jit)
fates_loop = CHANNEL_LOOPS["fates_loop"]
noise_loop = CHANNEL_LOOPS["noise_loop"]
noise_streams = CHANNEL_LOOPS["noise_streams"]


# --------------------------------------------------------------------------- a chunk's link schedule
@numba.njit(cache=True)
def lay_out_chunk(held, prev, active, skip, ring, out):
    """The changes of the held messages of a chunk, variant by variant, step by step, row by row; their count.

    ``held, active`` (R, K) are the schedule's, ``prev`` (R,) the held messages
    before the chunk; row ``r = e * B + b``. A variant with ``skip[b]`` (diverged:
    the loop never steps it again) gets no changes. ``ring`` is the
    :class:`sim.engine.records.RingLayout` the changes' ring rows follow; writes
    ``out``, a :class:`sim.engine.records.HeldChanges` (its ``active`` the
    transposed ``active``).
    """
    n_variants, per_step, ring_len, row_sender = ring.n_variants, ring.per_step, ring.length, ring.row_sender
    bounds, rows, ring_rows, messages = out.bounds, out.rows, out.ring_rows, out.messages
    n_rows, n_steps = held.shape[0], held.shape[1]
    n_edges = n_rows // n_variants
    n = 0
    for b in range(n_variants):
        for c in range(n_steps):
            bounds[b, c] = n
            if skip[b]:
                continue
            for e in range(n_edges):
                r = e * n_variants + b
                h = held[r, c]
                if h != (prev[r] if c == 0 else held[r, c - 1]):
                    rows[n], messages[n], ring_rows[n] = r, h, (h % ring_len) * per_step + row_sender[r]
                    n += 1
        bounds[b, n_steps] = n
    active_t, all_active = out.active, out.all_active
    all_active[:] = True
    for r in range(n_rows):
        for c in range(n_steps):
            a = active[r, c]
            active_t[c, r] = a
            if not a:
                all_active[c] = False
    return n


# --------------------------------------------------------------------------- samples
@numba.njit(cache=True)
def record(sample, k, b, run, kinds, x, v, theta, p, q, samples, fate):
    """Check variant ``b`` for divergence (NaN-ing its state if so) and write it as ``sample``; True if diverged.

    ``x, v, theta, p, q`` are the variant's state at step ``k``, (N, ·); ``run`` the
    :class:`sim.engine.records.RunSettings`, ``samples`` the
    :class:`sim.engine.records.Samples` written, ``fate`` the
    :class:`sim.engine.records.Divergence` (where the first value beyond the bound
    is, if the steps have not already found one). Divergence is a non-finite state
    or one above ``run.limit`` in magnitude: x, v, an Euler-Lagrange agent's
    theta_hat, and Algorithm 2's filter.
    """
    limit, alg = run.limit, run.algorithm
    N, P = x.shape[0], x.shape[1]
    bad = False
    for n in range(N):
        for c in range(P):
            for qty, a in ((0, x[n, c]), (1, v[n, c]), (3, p[n, c]), (4, q[n, c])):
                if (alg == 2 or qty < 3) and (not math.isfinite(a) or abs(a) > limit):
                    if not bad and fate.first_step[b] < 0:
                        fate.first_step[b], fate.agent[b], fate.quantity[b], fate.component[b] = k, n, qty, c
                    bad = True
        for j in range(N_THETA[kinds[n]]):
            a = theta[n, j]
            if not math.isfinite(a) or abs(a) > limit:
                if not bad and fate.first_step[b] < 0:
                    fate.first_step[b], fate.agent[b], fate.quantity[b], fate.component[b] = k, n, 2, j
                bad = True
    if bad:
        x[:] = np.nan
        v[:] = np.nan
        theta[:] = np.nan
        p[:] = np.nan
        q[:] = np.nan
    rec_x, rec_v, rec_theta, rec_p, rec_q = samples.x, samples.v, samples.theta_hat, samples.p, samples.q
    for n in range(N):
        for c in range(P):
            rec_x[sample, n, b, c] = x[n, c]
            rec_v[sample, n, b, c] = v[n, c]
            if alg == 2:
                rec_p[sample, n, b, c] = p[n, c]
                rec_q[sample, n, b, c] = q[n, c]
        for j in range(N_THETA[kinds[n]]):
            rec_theta[sample, n, b, j] = theta[n, j]
    return bad


@numba.njit(cache=True)
def record_all(k, sample, run, kinds, state, samples, fate):
    """:func:`record` of every variant still running (see ``fate``, a ``Divergence``), at step ``k`` into ``sample``."""
    x, v, theta, p, q = state.x, state.v, state.theta_hat, state.p, state.q
    diverged, diverged_at = fate.diverged, fate.at
    for b in range(x.shape[1]):
        if not diverged[b]:
            x_b, v_b, theta_b = x[:, b, :].copy(), v[:, b, :].copy(), theta[:, b, :].copy()
            p_b, q_b = p[:, b, :].copy(), q[:, b, :].copy()
            if record(sample, k, b, run, kinds, x_b, v_b, theta_b, p_b, q_b, samples, fate):
                diverged[b] = True
                diverged_at[b] = k * run.dt
                x[:, b, :], v[:, b, :], theta[:, b, :], p[:, b, :], q[:, b, :] = x_b, v_b, theta_b, p_b, q_b


# --------------------------------------------------------------------------- a chunk of steps
@numba.njit(cache=True)
def run_chunk(run, span, agents, graph, state, refs, links, samples, fate):
    """Steps ``span.first .. span.first + span.n_steps - 1`` of every variant still running, variant after variant.

    The arguments are the records of :mod:`sim.engine.records`: ``run``
    (RunSettings), ``span`` (ChunkSpan), ``agents`` (AgentTables), ``graph``
    (Neighbours), ``state`` (State, stepped in place), ``refs`` (ChunkReferences,
    one row per step of the chunk), ``links`` (LinkArrays), ``samples`` (Samples,
    written) and ``fate`` (Divergence): a variant found diverged at a sample is
    frozen at NaN, its step written to ``fate.stop_step``. Every step checks each
    agent's new state against ``run.limit`` until a value is beyond it (``fate.first_step``
    and where: the cause, before the coupling spreads it to the others by the next
    sample), and keeps the largest ``|theta_hat|`` of the steps before that
    (``state.theta_hat_max``, what a run sampling every step records);
    neither touches the arithmetic of the state.
    """
    alg, edge_wise, impaired, noise_on = run.algorithm, run.edge_wise, run.impaired, run.noise_on
    every, dt, w, leak = run.sample_every, run.dt, run.switch_width, run.leak
    k0, kk = span.first, span.n_steps
    kinds, gains, plant, theta0 = agents.kinds, agents.gains, agents.plant, agents.theta_hat0
    period, offset, shared_refs = agents.period, agents.offset, run.shared_refs
    diverged, diverged_at, stop_k = fate.diverged, fate.at, fate.stop_step
    first_k, bad_agent, bad_qty, bad_comp, limit = fate.first_step, fate.agent, fate.quantity, fate.component, run.limit
    first_edge, nbr = graph.first, graph.ids
    x, v, theta, p, q, u = state.x, state.v, state.theta_hat, state.p, state.q, state.u_held
    theta_max = state.theta_hat_max
    R, VR, AR, beta_table = refs.r, refs.vr, refs.ar, refs.beta
    ring, ring_len, held, ch = links.ring, links.ring_len, links.held, links.changes
    bounds, ch_rows, ch_src, ch_noise, active, all_active = (
        ch.bounds, ch.rows, ch.ring_rows, links.noise, ch.active, ch.all_active,
    )  # fmt: skip
    N, B, P = x.shape[0], x.shape[1], x.shape[2]
    n_theta, width = theta.shape[2], ring.shape[1]
    published = np.empty((N, P))  # what each agent publishes at this step: x, or z = p + q
    beta = np.zeros(N)  # each agent's filter gain at this step (Algorithm 2)
    coupling = np.empty((N, P))  # each agent's e_i (Algorithm 1) or filter coupling (Algorithm 2)
    sig = np.empty((3, P))  # an Euler-Lagrange agent's (ups, nu, s) or (chi, psi, s)
    chi, psi, s_row = sig[0], sig[1], sig[2]
    y_theta = np.empty(P)
    yt_s = np.empty(5)
    acc = np.empty(P)
    qdot = np.empty(P)
    # Variant b's state and tables, contiguous for the chunk (in the batch they lie B rows apart).
    x_b, v_b, p_b, q_b, u_b = np.empty((N, P)), np.empty((N, P)), np.empty((N, P)), np.empty((N, P)), np.empty((N, P))
    theta_b, gains_b, plant_b = np.empty((N, n_theta)), np.empty((N, 6)), np.empty((N, 6))
    theta_max_b = np.empty((N, n_theta))
    next_update, h_ctrl = np.empty(N, dtype=np.int64), np.empty(N)  # each agent's next update step, controller step
    # One body, no helper taking arrays: a helper's array arguments cost a reference count
    # each per call, more than the arithmetic of a step.
    for b in range(B):
        if diverged[b]:
            continue
        ref_col = 0 if shared_refs else b
        watching = first_k[b] < 0  # no value beyond the bound found yet
        for n in range(N):
            for j in range(P):
                x_b[n, j], v_b[n, j], p_b[n, j], q_b[n, j], u_b[n, j] = (
                    x[n, b, j], v[n, b, j], p[n, b, j], q[n, b, j], u[n, b, j],
                )  # fmt: skip
            for j in range(n_theta):
                theta_b[n, j], theta_max_b[n, j] = theta[n, b, j], theta_max[n, b, j]
            for j in range(6):
                gains_b[n, j], plant_b[n, j] = gains[n, b, j], plant[n, b, j]
            per, off = period[n, b], offset[n, b]
            # Updates at k >= off with (k - off) % per == 0: the first at or after k0 (a counter, not a modulo a step).
            next_update[n] = off if k0 <= off else off + (k0 - off + per - 1) // per * per
            h_ctrl[n] = float(per) * dt
        next_sample = -(-k0 // every) * every
        for c in range(kk):
            k = k0 + c
            if k == next_sample:
                next_sample += every
                if record(k // every, k, b, run, kinds, x_b, v_b, theta_b, p_b, q_b, samples, fate):
                    diverged[b] = True
                    diverged_at[b] = k * dt
                    stop_k[b] = k
                    break
            for n in range(N):
                for j in range(P):
                    published[n, j] = x_b[n, j] if alg == 1 else p_b[n, j] + q_b[n, j]
                if alg == 2:
                    beta[n] = beta_table[c, n, b]

            # ---- links: the senders' values of step k into the ring, then each message held from now
            if impaired:
                base = (k % ring_len) * N * B
                for n in range(N):
                    row = base + n * B + b
                    for j in range(P):
                        ring[row, j] = published[n, j]
                    if alg == 2:
                        ring[row, P] = beta[n]
                for i in range(bounds[b, c], bounds[b, c + 1]):
                    row, src = ch_rows[i], ch_src[i]
                    for j in range(width):
                        held[row, j] = ring[src, j] + ch_noise[i, j] if noise_on else ring[src, j]

            # ---- neighbour terms: summed over each agent's neighbours in ascending id order, term after
            # term, as an agent process sums its messages; an inactive link's term is 0
            for n in range(N):
                lo, hi = first_edge[n], first_edge[n + 1]
                beta_n = beta[n]
                for j in range(P):
                    own = published[n, j]
                    total = 0.0
                    for e in range(lo, hi):
                        if impaired:
                            row = e * B + b
                            term = own - held[row, j]
                            if alg == 2 and edge_wise:
                                term = edge_coupling_term(term, edge_gain(beta_n, held[row, P]), w)
                            if not all_active[c] and not active[c, row]:
                                term = 0.0
                        else:
                            term = own - published[nbr[e], j]
                            if alg == 2 and edge_wise:
                                term = edge_coupling_term(term, edge_gain(beta_n, beta[nbr[e]]), w)
                        total = term if e == lo else total + term
                    if alg == 2 and not edge_wise:
                        total = node_coupling(total, beta_n, w)
                    coupling[n, j] = total

            # ---- each agent: its law if it updates now (the input held in u_b between updates, a single
            # integrator's velocity being its input), its plant, its controller states by period dt
            for n in range(N):
                kind, h = kinds[n], h_ctrl[n]
                updates = k == next_update[n]
                if updates:
                    next_update[n] += period[n, b]
                bet, alpha, eta, kappa, mu = gains_b[n, 0], gains_b[n, 1], gains_b[n, 2], gains_b[n, 3], gains_b[n, 5]
                if updates:
                    for j in range(P):
                        xj, vj, ej = x_b[n, j], v_b[n, j], coupling[n, j]
                        r, vr, ar = R[c, n, ref_col, j], VR[c, n, ref_col, j], AR[c, n, ref_col, j]
                        if alg == 1:
                            if kind == SINGLE:
                                v_b[n, j] = alg1_single(xj, ej, r, vr, bet, w)
                            elif kind == DOUBLE:
                                u_b[n, j] = alg1_double(xj, vj, ej, r, vr, ar, bet, w)
                            else:
                                chi[j], psi[j], s_row[j] = alg1_el_signals(xj, vj, ej, r, vr, ar, bet, w)
                        else:
                            pj, qj = p_b[n, j], q_b[n, j]
                            _, qdj = filter_derivative(pj, qj, ej, r, vr, ar, kappa)
                            qdot[j] = qdj
                            if kind == SINGLE:
                                v_b[n, j] = alg2_single(xj, pj, qj, eta, w)
                            elif kind == DOUBLE:
                                u_b[n, j] = alg2_double(xj, vj, pj, qj, qdj, eta, w)
                            else:
                                s_row[j], chi[j], psi[j] = alg2_el_signals(xj, vj, pj, qj, qdj, mu)
                    if kind >= POINT_MASS:  # Y theta_hat and Y^T s of its plant
                        if kind == POINT_MASS:
                            t0, t1 = theta_b[n, 0], theta_b[n, 1]
                            for j in range(P):
                                y_theta[j] = point_mass_y_theta(chi[j], psi[j], t0, t1)
                            yt_s[0] = dot(chi, s_row)
                            yt_s[1] = dot(psi, s_row)
                        else:
                            x1, x2, v1, v2, g0 = x_b[n, 0], x_b[n, 1], v_b[n, 0], v_b[n, 1], plant_b[n, 0]
                            a1, a2, b1, b2 = chi[0], chi[1], psi[0], psi[1]
                            t1, t2, t3 = theta_b[n, 0], theta_b[n, 1], theta_b[n, 2]
                            t4, t5 = theta_b[n, 3], theta_b[n, 4]
                            y_theta[0], y_theta[1] = arm_y_theta(x1, x2, v1, v2, a1, a2, b1, b2, g0, t1, t2, t3, t4, t5)
                            yt_s[0], yt_s[1], yt_s[2], yt_s[3], yt_s[4] = arm_yt_s(
                                x1, x2, v1, v2, a1, a2, b1, b2, g0, s_row[0], s_row[1]
                            )
                        for j in range(P):
                            if alg == 1:
                                u_b[n, j] = alg1_el_input(y_theta[j], s_row[j], coupling[n, j], alpha)
                            else:
                                u_b[n, j] = alg2_el_input(y_theta[j], s_row[j], alpha)
                        for j in range(N_THETA[kind]):  # theta_hat' = -Y^T s (- sigma (theta_hat - theta_hat0))
                            theta_b[n, j] = adapt(theta_b[n, j], yt_s[j], theta0[n, b, j], h, leak)
                # the plant, every step, from the state of step k and the input applied
                if kind == SINGLE:
                    for j in range(P):
                        x_b[n, j] = x_b[n, j] + dt * v_b[n, j]
                else:
                    if kind == DOUBLE:
                        for j in range(P):
                            acc[j] = u_b[n, j]
                    elif kind == POINT_MASS:
                        m, cc = plant_b[n, 0], plant_b[n, 1]
                        for j in range(P):
                            acc[j] = point_mass_acceleration(v_b[n, j], u_b[n, j], m, cc)
                    else:
                        g0, t1, t2, t3 = plant_b[n, 0], plant_b[n, 1], plant_b[n, 2], plant_b[n, 3]
                        t4, t5 = plant_b[n, 4], plant_b[n, 5]
                        x1, x2, v1, v2 = x_b[n, 0], x_b[n, 1], v_b[n, 0], v_b[n, 1]
                        acc[0], acc[1] = arm_acceleration(x1, x2, v1, v2, u_b[n, 0], u_b[n, 1], g0, t1, t2, t3, t4, t5)
                    for j in range(P):
                        x_b[n, j] = x_b[n, j] + dt * v_b[n, j]
                        v_b[n, j] = v_b[n, j] + dt * acc[j]
                if alg == 2 and updates:
                    for j in range(P):
                        p_b[n, j] = p_b[n, j] + h * q_b[n, j]
                        q_b[n, j] = q_b[n, j] + h * qdot[j]
                if watching:  # the state of step k + 1 against the bound ("not <=" catches a NaN)
                    bad = -1
                    for j in range(P):
                        if not abs(x_b[n, j]) <= limit:
                            bad = 0
                        elif not abs(v_b[n, j]) <= limit:
                            bad = 1
                        elif alg == 2 and not abs(p_b[n, j]) <= limit:
                            bad = 3
                        elif alg == 2 and not abs(q_b[n, j]) <= limit:
                            bad = 4
                        if bad >= 0:
                            bad_comp[b] = j
                            break
                    if bad < 0:
                        for j in range(N_THETA[kind]):
                            if not abs(theta_b[n, j]) <= limit:
                                bad, bad_comp[b] = 2, j
                                break
                    if bad >= 0:
                        watching = False
                        first_k[b], bad_agent[b], bad_qty[b] = k + 1, n, bad
            if watching:  # every state within the bound: a full-step trace's largest |theta_hat|, exactly
                for n in range(N):
                    for j in range(N_THETA[kinds[n]]):
                        a = abs(theta_b[n, j])
                        if a > theta_max_b[n, j]:
                            theta_max_b[n, j] = a
        for n in range(N):
            for j in range(P):
                x[n, b, j], v[n, b, j], p[n, b, j], q[n, b, j], u[n, b, j] = (
                    x_b[n, j], v_b[n, j], p_b[n, j], q_b[n, j], u_b[n, j],
                )  # fmt: skip
            for j in range(n_theta):
                theta[n, b, j], theta_max[n, b, j] = theta_b[n, j], theta_max_b[n, j]
