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
    return sorted({*sources_of(bound), Path(__file__).resolve()})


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


def _jit(fn):  # noqa: ANN001, ANN202 - numba's decorator, typed by numba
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
def lay_out_chunk(held, prev, active, B, NB, L, row_sender, skip, vbounds, rows, src, msg, active_t, all_active):  # noqa: ANN001, ANN201, E501
    """The changes of the held messages of a chunk, variant by variant, step by step, row by row; their count.

    ``held, active`` (R, K) are the schedule's, ``prev`` (R,) the held messages
    before the chunk; row ``r = e * B + b``. A variant with ``skip[b]`` (diverged:
    the loop never steps it again) gets no changes. Writes ``vbounds`` (B, K + 1): the
    changes of variant b at step c are ``vbounds[b, c]:vbounds[b, c + 1]`` of
    ``rows`` (the held row), ``msg`` (its new message) and ``src`` (the ring row of
    that message: ``(msg % L) * NB + row_sender[r]``); ``active_t`` (K, R) the
    transposed ``active`` and ``all_active`` (K,) whether every row is active.
    """
    R, K = held.shape[0], held.shape[1]
    M = R // B
    n = 0
    for b in range(B):
        for c in range(K):
            vbounds[b, c] = n
            if skip[b]:
                continue
            for e in range(M):
                r = e * B + b
                h = held[r, c]
                if h != (prev[r] if c == 0 else held[r, c - 1]):
                    rows[n], msg[n], src[n] = r, h, (h % L) * NB + row_sender[r]
                    n += 1
        vbounds[b, K] = n
    all_active[:] = True
    for r in range(R):
        for c in range(K):
            a = active[r, c]
            active_t[c, r] = a
            if not a:
                all_active[c] = False
    return n


# --------------------------------------------------------------------------- samples
@numba.njit(cache=True)
def record(s, b, lim, alg, kinds, x, v, th, pf, qf, rec_x, rec_v, rec_th, rec_p, rec_q):  # noqa: ANN001, ANN201
    """Check variant ``b`` for divergence (NaN-ing its state if so) and write its sample ``s``; True if diverged.

    ``x, v, th, pf, qf`` are the variant's state, (N, ·). Divergence is a
    non-finite state or one above ``lim`` in magnitude: x, v, an Euler-Lagrange
    agent's theta_hat, and Algorithm 2's filter.
    """
    N, P = x.shape[0], x.shape[1]
    bad = False
    for n in range(N):
        for c in range(P):
            for a in (x[n, c], v[n, c]):
                if not math.isfinite(a) or abs(a) > lim:
                    bad = True
            if alg == 2:
                for a in (pf[n, c], qf[n, c]):
                    if not math.isfinite(a) or abs(a) > lim:
                        bad = True
        for j in range(N_THETA[kinds[n]]):
            a = th[n, j]
            if not math.isfinite(a) or abs(a) > lim:
                bad = True
    if bad:
        x[:] = np.nan
        v[:] = np.nan
        th[:] = np.nan
        pf[:] = np.nan
        qf[:] = np.nan
    for n in range(N):
        for c in range(P):
            rec_x[s, n, b, c] = x[n, c]
            rec_v[s, n, b, c] = v[n, c]
            if alg == 2:
                rec_p[s, n, b, c] = pf[n, c]
                rec_q[s, n, b, c] = qf[n, c]
        for j in range(N_THETA[kinds[n]]):
            rec_th[s, n, b, j] = th[n, j]
    return bad


@numba.njit(cache=True)
def record_all(k, s, dt, lim, alg, kinds, x, v, th, pf, qf, rec, diverged, diverged_at):  # noqa: ANN001, ANN201
    """:func:`record` of every variant still running, at step ``k`` into sample ``s``."""
    rec_x, rec_v, rec_th, rec_p, rec_q = rec
    for b in range(x.shape[1]):
        if not diverged[b]:
            xs, vs, ths = x[:, b, :].copy(), v[:, b, :].copy(), th[:, b, :].copy()
            ps, qs = pf[:, b, :].copy(), qf[:, b, :].copy()
            if record(s, b, lim, alg, kinds, xs, vs, ths, ps, qs, rec_x, rec_v, rec_th, rec_p, rec_q):
                diverged[b] = True
                diverged_at[b] = k * dt
                x[:, b, :], v[:, b, :], th[:, b, :], pf[:, b, :], qf[:, b, :] = xs, vs, ths, ps, qs


# --------------------------------------------------------------------------- a chunk of steps
@numba.njit(cache=True)
def run_chunk(  # noqa: ANN201
    ints,  # noqa: ANN001
    fl,  # noqa: ANN001
    kinds,  # noqa: ANN001
    gains,  # noqa: ANN001
    plant,  # noqa: ANN001
    period,  # noqa: ANN001
    offset,  # noqa: ANN001
    th0,  # noqa: ANN001
    first,  # noqa: ANN001
    nbr,  # noqa: ANN001
    state,  # noqa: ANN001
    refs,  # noqa: ANN001
    bt,  # noqa: ANN001
    feed,  # noqa: ANN001
    rec,  # noqa: ANN001
    diverged,  # noqa: ANN001
    diverged_at,  # noqa: ANN001
    stop_k,  # noqa: ANN001
):
    """Steps ``k0 .. k0 + kk - 1`` of every variant still running, variant after variant.

    ``ints`` = (algorithm, edge-wise, impaired, noise on, every, k0, kk, shared
    references, ring length); ``fl`` = (dt, switch width, divergence limit, adaptation
    leak sigma, 0 for the gradient law); ``th0`` the initial estimates (N, B, n_theta).
    ``state`` = (x, v, theta_hat, p, q, held input), each (N, B, ·);
    ``refs`` = (r, vr, ar), each (kk, N, B or 1, p); ``bt`` the filter gains (kk, N, B);
    ``feed`` = (ring, held, per-variant change bounds, change rows, their ring rows,
    their noise, active, all active); ``rec`` the samples (S, N, B, ·). A variant
    found diverged at a sample is frozen at NaN, its step written to ``stop_k``.
    """
    alg, edge, impaired, noise_on, every, k0, kk, shared, L = (
        ints[0], ints[1], ints[2], ints[3], ints[4], ints[5], ints[6], ints[7], ints[8],
    )  # fmt: skip
    dt, w, lim, leak = fl[0], fl[1], fl[2], fl[3]
    x, v, th, pf, qf, uh = state
    R, VR, AR = refs
    ring, held, vbounds, ch_rows, ch_src, ch_noise, active, all_active = feed
    rec_x, rec_v, rec_th, rec_p, rec_q = rec
    N, B, P = x.shape[0], x.shape[1], x.shape[2]
    W = ring.shape[1]
    vals = np.empty((N, P))  # what each agent publishes at this step: x, or z = p + q
    beta = np.zeros(N)  # each agent's filter gain at this step (Algorithm 2)
    terms = np.empty((N, P))  # each agent's e_i (Algorithm 1) or filter coupling (Algorithm 2)
    sig = np.empty((3, P))  # an Euler-Lagrange agent's (ups, nu, s) or (chi, psi, s)
    chi, psi, s_row = sig[0], sig[1], sig[2]
    y_theta = np.empty(P)
    yt_s = np.empty(5)
    acc = np.empty(P)
    qd = np.empty(P)
    xs, vs, ps, qs, us = np.empty((N, P)), np.empty((N, P)), np.empty((N, P)), np.empty((N, P)), np.empty((N, P))
    ths, gs, pl = np.empty((N, th.shape[2])), np.empty((N, 6)), np.empty((N, 6))
    nxt, hs = np.empty(N, dtype=np.int64), np.empty(N)  # each agent's next update step, its controller step
    # One body, no helper taking arrays: a helper's array arguments cost a reference count
    # each per call, more than the arithmetic of a step.
    for b in range(B):
        if diverged[b]:
            continue
        br = 0 if shared else b
        # Variant b's state and tables, contiguous for the chunk (in the batch they lie B rows apart).
        for n in range(N):
            for j in range(P):
                xs[n, j], vs[n, j], ps[n, j], qs[n, j], us[n, j] = (
                    x[n, b, j],
                    v[n, b, j],
                    pf[n, b, j],
                    qf[n, b, j],
                    uh[n, b, j],
                )
            for j in range(th.shape[2]):
                ths[n, j] = th[n, b, j]
            for j in range(6):
                gs[n, j], pl[n, j] = gains[n, b, j], plant[n, b, j]
            per, off = period[n, b], offset[n, b]
            # Updates at k >= off with (k - off) % per == 0: the first at or after k0 (a counter, not a modulo a step).
            nxt[n] = off if k0 <= off else off + (k0 - off + per - 1) // per * per
            hs[n] = float(per) * dt
        next_sample = -(-k0 // every) * every
        for c in range(kk):
            k = k0 + c
            if k == next_sample:
                next_sample += every
                if record(k // every, b, lim, alg, kinds, xs, vs, ths, ps, qs, rec_x, rec_v, rec_th, rec_p, rec_q):
                    diverged[b] = True
                    diverged_at[b] = k * dt
                    stop_k[b] = k
                    break
            for n in range(N):
                for j in range(P):
                    vals[n, j] = xs[n, j] if alg == 1 else ps[n, j] + qs[n, j]
                if alg == 2:
                    beta[n] = bt[c, n, b]

            # ---- links: the senders' values of step k into the ring, then each message held from now
            if impaired:
                base = (k % L) * N * B
                for n in range(N):
                    row = base + n * B + b
                    for j in range(P):
                        ring[row, j] = vals[n, j]
                    if alg == 2:
                        ring[row, P] = beta[n]
                for i in range(vbounds[b, c], vbounds[b, c + 1]):
                    r, src = ch_rows[i], ch_src[i]
                    for j in range(W):
                        held[r, j] = ring[src, j] + ch_noise[i, j] if noise_on else ring[src, j]

            # ---- neighbour terms: summed over each agent's neighbours in ascending id order, term after
            # term, as an agent process sums its messages; an inactive link's term is 0
            for n in range(N):
                lo, hi = first[n], first[n + 1]
                bi = beta[n]
                for j in range(P):
                    zi = vals[n, j]
                    tot = 0.0
                    for e in range(lo, hi):
                        if impaired:
                            row = e * B + b
                            d = zi - held[row, j]
                            if alg == 2 and edge:
                                d = edge_coupling_term(d, edge_gain(bi, held[row, P]), w)
                            if not all_active[c] and not active[c, row]:
                                d = 0.0
                        else:
                            d = zi - vals[nbr[e], j]
                            if alg == 2 and edge:
                                d = edge_coupling_term(d, edge_gain(bi, beta[nbr[e]]), w)
                        tot = d if e == lo else tot + d
                    if alg == 2 and not edge:
                        tot = node_coupling(tot, bi, w)
                    terms[n, j] = tot

            # ---- each agent: its law if it updates now (the input held in uh between updates, a single
            # integrator's velocity being its input), its plant, its controller states by period dt
            for n in range(N):
                kind, h = kinds[n], hs[n]
                upd = k == nxt[n]
                if upd:
                    nxt[n] += period[n, b]
                bet, alpha, eta, kappa, mu = (
                    gs[n, 0],
                    gs[n, 1],
                    gs[n, 2],
                    gs[n, 3],
                    gs[n, 5],
                )
                if upd:
                    for j in range(P):
                        xj, vj, ej = xs[n, j], vs[n, j], terms[n, j]
                        r, vr, ar = R[c, n, br, j], VR[c, n, br, j], AR[c, n, br, j]
                        if alg == 1:
                            if kind == SINGLE:
                                vs[n, j] = alg1_single(xj, ej, r, vr, bet, w)
                            elif kind == DOUBLE:
                                us[n, j] = alg1_double(xj, vj, ej, r, vr, ar, bet, w)
                            else:
                                chi[j], psi[j], s_row[j] = alg1_el_signals(xj, vj, ej, r, vr, ar, bet, w)
                        else:
                            pj, qj = ps[n, j], qs[n, j]
                            _, qdj = filter_derivative(pj, qj, ej, r, vr, ar, kappa)
                            qd[j] = qdj
                            if kind == SINGLE:
                                vs[n, j] = alg2_single(xj, pj, qj, eta, w)
                            elif kind == DOUBLE:
                                us[n, j] = alg2_double(xj, vj, pj, qj, qdj, eta, w)
                            else:
                                s_row[j], chi[j], psi[j] = alg2_el_signals(xj, vj, pj, qj, qdj, mu)
                    if kind >= POINT_MASS:  # Y theta_hat and Y^T s of its plant
                        if kind == POINT_MASS:
                            t0, t1 = ths[n, 0], ths[n, 1]
                            for j in range(P):
                                y_theta[j] = point_mass_y_theta(chi[j], psi[j], t0, t1)
                            yt_s[0] = dot(chi, s_row)
                            yt_s[1] = dot(psi, s_row)
                        else:
                            x1, x2, v1, v2, g0 = xs[n, 0], xs[n, 1], vs[n, 0], vs[n, 1], pl[n, 0]
                            a1, a2, b1, b2 = chi[0], chi[1], psi[0], psi[1]
                            t1, t2, t3, t4, t5 = ths[n, 0], ths[n, 1], ths[n, 2], ths[n, 3], ths[n, 4]
                            y_theta[0], y_theta[1] = arm_y_theta(x1, x2, v1, v2, a1, a2, b1, b2, g0, t1, t2, t3, t4, t5)
                            yt_s[0], yt_s[1], yt_s[2], yt_s[3], yt_s[4] = arm_yt_s(
                                x1, x2, v1, v2, a1, a2, b1, b2, g0, s_row[0], s_row[1]
                            )
                        for j in range(P):
                            if alg == 1:
                                us[n, j] = alg1_el_input(y_theta[j], s_row[j], terms[n, j], alpha)
                            else:
                                us[n, j] = alg2_el_input(y_theta[j], s_row[j], alpha)
                        for j in range(N_THETA[kind]):  # theta_hat' = -Y^T s (- sigma (theta_hat - theta_hat0))
                            ths[n, j] = adapt(ths[n, j], yt_s[j], th0[n, b, j], h, leak)
                # the plant, every step, from the state of step k and the input applied
                if kind == SINGLE:
                    for j in range(P):
                        xs[n, j] = xs[n, j] + dt * vs[n, j]
                else:
                    if kind == DOUBLE:
                        for j in range(P):
                            acc[j] = us[n, j]
                    elif kind == POINT_MASS:
                        m, cc = pl[n, 0], pl[n, 1]
                        for j in range(P):
                            acc[j] = point_mass_acceleration(vs[n, j], us[n, j], m, cc)
                    else:
                        g0, t1, t2, t3, t4, t5 = (pl[n, 0], pl[n, 1], pl[n, 2], pl[n, 3],
                                                  pl[n, 4], pl[n, 5])  # fmt: skip
                        x1, x2, v1, v2 = xs[n, 0], xs[n, 1], vs[n, 0], vs[n, 1]
                        acc[0], acc[1] = arm_acceleration(x1, x2, v1, v2, us[n, 0], us[n, 1], g0, t1, t2, t3, t4, t5)
                    for j in range(P):
                        xs[n, j] = xs[n, j] + dt * vs[n, j]
                        vs[n, j] = vs[n, j] + dt * acc[j]
                if alg == 2 and upd:
                    for j in range(P):
                        ps[n, j] = ps[n, j] + h * qs[n, j]
                        qs[n, j] = qs[n, j] + h * qd[j]
        for n in range(N):
            for j in range(P):
                x[n, b, j], v[n, b, j], pf[n, b, j], qf[n, b, j], uh[n, b, j] = (
                    xs[n, j],
                    vs[n, j],
                    ps[n, j],
                    qs[n, j],
                    us[n, j],
                )
            for j in range(th.shape[2]):
                th[n, b, j] = ths[n, j]
