"""The engine's step loop, compiled: the laws of :mod:`agents.laws` under numba, one chunk of steps a call.

The laws are not copied here: :func:`agents.laws.bind` clones each law with
``numba.njit`` so that a law calling another law calls its compiled twin, and
the loop below calls those twins. It is compiled without fast-math, so every
operation is the IEEE operation an agent process performs in Python on the same
floats, in the same order: a lockstep networked run equals the engine bit for
bit, and so do a batch and its variants run one by one (variants never share
arithmetic).

What stays in numpy, per chunk, in :mod:`sim.engine.batch`: the references and
Algorithm 2's filter gain (numpy's ``sin`` may differ from libm's in the last
bit, and an agent evaluates its reference with numpy too), and the link
schedules (:mod:`sim.engine.linkfeed`). The loop runs variant by variant, each
over the chunk's steps: per step the neighbour terms of every agent (from the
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

import hashlib
import math
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

import agents.laws

# Kinds as the loop knows them.
SINGLE, DOUBLE, POINT_MASS, ARM = 0, 1, 2, 3
N_THETA = (0, 0, 2, 5)


def cache_dir() -> Path:
    """The folder of this engine's compiled code: user-wide, one sub-folder per version of its sources."""
    digest = hashlib.sha256()
    for path in (Path(agents.laws.__file__), Path(__file__)):
        digest.update(path.read_bytes())
    digest.update(f"{numba.__version__} {sys.version_info[:2]}".encode())
    if os.environ.get("NUMBA_CACHE_DIR"):
        base = Path(os.environ["NUMBA_CACHE_DIR"]) / "hetdat"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "hetdat" / "numba"
    return base / digest.hexdigest()[:16]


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


_LAW = agents.laws.bind(_jit)
switch = _LAW["switch"]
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
dot = _LAW["dot"]
point_mass_y_theta = _LAW["point_mass_y_theta"]
point_mass_acceleration = _LAW["point_mass_acceleration"]
arm_y_theta = _LAW["arm_y_theta"]
arm_yt_s = _LAW["arm_yt_s"]
arm_acceleration = _LAW["arm_acceleration"]


# --------------------------------------------------------------------------- samples
@numba.njit(cache=True)
def record(k, s, b, dt, lim, alg, kinds, x, v, th, pf, qf, rec_x, rec_v, rec_th, rec_p, rec_q):  # noqa: ANN001, ANN201
    """Check variant ``b`` for divergence at step ``k`` (NaN-ing it if so), write its sample ``s``; True if diverged.

    Divergence is a non-finite state or one above ``lim`` in magnitude: x, v, an
    Euler-Lagrange agent's theta_hat, and Algorithm 2's filter.
    """
    N, P = x.shape[0], x.shape[2]
    bad = False
    for n in range(N):
        for c in range(P):
            for a in (x[n, b, c], v[n, b, c]):
                if not math.isfinite(a) or abs(a) > lim:
                    bad = True
            if alg == 2:
                for a in (pf[n, b, c], qf[n, b, c]):
                    if not math.isfinite(a) or abs(a) > lim:
                        bad = True
        for j in range(N_THETA[kinds[n]]):
            a = th[n, b, j]
            if not math.isfinite(a) or abs(a) > lim:
                bad = True
    if bad:
        x[:, b, :] = np.nan
        v[:, b, :] = np.nan
        th[:, b, :] = np.nan
        if alg == 2:
            pf[:, b, :] = np.nan
            qf[:, b, :] = np.nan
    rec_x[s, :, b, :] = x[:, b, :]
    rec_v[s, :, b, :] = v[:, b, :]
    for n in range(N):
        for j in range(N_THETA[kinds[n]]):
            rec_th[s, n, b, j] = th[n, b, j]
    if alg == 2:
        rec_p[s, :, b, :] = pf[:, b, :]
        rec_q[s, :, b, :] = qf[:, b, :]
    return bad


@numba.njit(cache=True)
def record_all(k, s, dt, lim, alg, kinds, x, v, th, pf, qf, rec, diverged, diverged_at):  # noqa: ANN001, ANN201
    """:func:`record` of every variant still running, at step ``k`` into sample ``s``."""
    rec_x, rec_v, rec_th, rec_p, rec_q = rec
    for b in range(x.shape[1]):
        if not diverged[b]:
            if record(k, s, b, dt, lim, alg, kinds, x, v, th, pf, qf, rec_x, rec_v, rec_th, rec_p, rec_q):
                diverged[b] = True
                diverged_at[b] = k * dt


# --------------------------------------------------------------------------- the plants
@numba.njit(cache=True)
def regressor(kind, n, b, x, v, th, plant, chi, psi, s, y_theta, yt_s):  # noqa: ANN001, ANN201
    """``Y(x, v, chi, psi) theta_hat`` into ``y_theta`` and ``Y^T s`` into ``yt_s``, for agent n of variant b."""
    if kind == POINT_MASS:
        t0, t1 = th[n, b, 0], th[n, b, 1]
        for c in range(len(chi)):
            y_theta[c] = point_mass_y_theta(chi[c], psi[c], t0, t1)
        yt_s[0] = dot(chi, s)
        yt_s[1] = dot(psi, s)
    else:
        x1, x2, v1, v2, g0 = x[n, b, 0], x[n, b, 1], v[n, b, 0], v[n, b, 1], plant[n, b, 0]
        a1, a2, b1, b2 = chi[0], chi[1], psi[0], psi[1]
        t = th[n, b]
        f1, f2 = arm_y_theta(x1, x2, v1, v2, a1, a2, b1, b2, g0, t[0], t[1], t[2], t[3], t[4])
        y_theta[0] = f1
        y_theta[1] = f2
        w1, w2, w3, w4, w5 = arm_yt_s(x1, x2, v1, v2, a1, a2, b1, b2, g0, s[0], s[1])
        yt_s[0] = w1
        yt_s[1] = w2
        yt_s[2] = w3
        yt_s[3] = w4
        yt_s[4] = w5


@numba.njit(cache=True)
def acceleration(kind, n, b, x, v, u, plant, out):  # noqa: ANN001, ANN201
    """The plant's acceleration under input ``u`` (a row of p floats) into ``out``, for agent n of variant b."""
    if kind == POINT_MASS:
        m, c = plant[n, b, 0], plant[n, b, 1]
        for j in range(len(out)):
            out[j] = point_mass_acceleration(v[n, b, j], u[j], m, c)
    else:
        g0, t = plant[n, b, 0], plant[n, b]
        x1, x2, v1, v2 = x[n, b, 0], x[n, b, 1], v[n, b, 0], v[n, b, 1]
        a1, a2 = arm_acceleration(x1, x2, v1, v2, u[0], u[1], g0, t[1], t[2], t[3], t[4], t[5])
        out[0] = a1
        out[1] = a2


@numba.njit(cache=True)
def adapt(kind, n, b, th, h, yt_s):  # noqa: ANN001, ANN201
    """``theta_hat + h theta_hat'`` with ``theta_hat' = -Y^T s``: one controller step of the estimate."""
    for j in range(N_THETA[kind]):
        th[n, b, j] = th[n, b, j] + h * -yt_s[j]


# --------------------------------------------------------------------------- neighbours
@numba.njit(cache=True)
def publish_and_hold(k, c, b, vals, beta, alg, ring, L, held, vbounds, ch_rows, ch_src, ch_noise, noise_on):  # noqa: ANN001, ANN201
    """Step k of variant b on its links: the senders' values into the ring, then each message that becomes held.

    ``vals`` are the senders' published values (N, p): x under Algorithm 1, z = p + q
    under Algorithm 2, with the sender's filter gain ``beta[n]`` beside it; a held
    value gets its sensing noise added (``noise_on``).
    """
    N, B, P = vals.shape[0], ring.shape[0] // (L * vals.shape[0]), vals.shape[1]
    base = (k % L) * N * B
    for n in range(N):
        row = base + n * B + b
        for j in range(P):
            ring[row, j] = vals[n, j]
        if alg == 2:
            ring[row, P] = beta[n]
    W = ring.shape[1]
    for i in range(vbounds[b, c], vbounds[b, c + 1]):
        r, src = ch_rows[i], ch_src[i]
        for j in range(W):
            held[r, j] = ring[src, j] + ch_noise[i, j] if noise_on else ring[src, j]


@numba.njit(cache=True)
def neighbour_terms(c, b, B, alg, edge, impaired, w, vals, beta, first, nbr, held, active, all_active, out):  # noqa: ANN001, ANN201
    """Algorithm 1's ``e_i`` or Algorithm 2's filter coupling of every agent of variant b into ``out`` (N, p).

    Each sum runs over agent i's neighbours in ascending id order, term after term,
    as an agent process sums its neighbours' messages. Ideal links read the
    neighbours' values of this step (``vals``); impaired ones the value each link
    holds, an inactive link's term being 0. ``beta`` is every agent's filter gain.
    """
    N, P = vals.shape[0], vals.shape[1]
    for n in range(N):
        lo, hi = first[n], first[n + 1]
        bi = beta[n]
        for j in range(P):
            zi = vals[n, j]
            acc = 0.0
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
                acc = d if e == lo else acc + d
            if alg == 2 and not edge:
                acc = node_coupling(acc, bi, w)
            out[n, j] = acc


# --------------------------------------------------------------------------- one agent's step
@numba.njit(cache=True)
def agent_step(k, n, b, alg, dt, w, kinds, gains, plant, period, offset, x, v, th, pf, qf, uh, r, vr, ar, e, tmp):  # noqa: ANN001, ANN201
    """Agent n of variant b from step k to k + 1: its law if it updates now, its plant, its controller states.

    ``e`` is its row of neighbour terms (Algorithm 1's ``e_i``, Algorithm 2's
    coupling); ``r, vr, ar`` its reference rows at step k. The input is held in
    ``uh`` between updates (a single integrator's velocity is its input); the
    controller states move by ``period dt`` times their rates at each update.
    """
    kind, per, off = kinds[n], period[n, b], offset[n, b]
    upd = k >= off and (k - off) % per == 0
    h = float(per) * dt
    P = x.shape[2]
    g = gains[n, b]
    beta, alpha, eta, kappa, mu = g[0], g[1], g[2], g[3], g[5]
    sig0, sig1, sig2, y_theta, acc, qd, yt_s = tmp[0], tmp[1], tmp[2], tmp[3], tmp[4], tmp[5], tmp[6]
    if upd:
        if alg == 1:
            for j in range(P):
                xj, vj, ej = x[n, b, j], v[n, b, j], e[j]
                if kind == SINGLE:
                    v[n, b, j] = alg1_single(xj, ej, r[j], vr[j], beta, w)
                elif kind == DOUBLE:
                    uh[n, b, j] = alg1_double(xj, vj, ej, r[j], vr[j], ar[j], beta, w)
                else:
                    ups, nu, s = alg1_el_signals(xj, vj, ej, r[j], vr[j], ar[j], beta, w)
                    sig0[j], sig1[j], sig2[j] = ups, nu, s
            if kind >= POINT_MASS:
                regressor(kind, n, b, x, v, th, plant, sig0, sig1, sig2, y_theta, yt_s)
                for j in range(P):
                    uh[n, b, j] = alg1_el_input(y_theta[j], sig2[j], e[j], alpha)
                adapt(kind, n, b, th, h, yt_s)
        else:
            for j in range(P):
                _, qdj = filter_derivative(pf[n, b, j], qf[n, b, j], e[j], r[j], vr[j], ar[j], kappa)
                qd[j] = qdj
                xj, vj, pj, qj = x[n, b, j], v[n, b, j], pf[n, b, j], qf[n, b, j]
                if kind == SINGLE:
                    v[n, b, j] = alg2_single(xj, pj, qj, eta, w)
                elif kind == DOUBLE:
                    uh[n, b, j] = alg2_double(xj, vj, pj, qj, qdj, eta, w)
                else:
                    s, chi, psi = alg2_el_signals(xj, vj, pj, qj, qdj, mu)
                    sig0[j], sig1[j], sig2[j] = chi, psi, s
            if kind >= POINT_MASS:
                regressor(kind, n, b, x, v, th, plant, sig0, sig1, sig2, y_theta, yt_s)
                for j in range(P):
                    uh[n, b, j] = alg2_el_input(y_theta[j], sig2[j], alpha)
                adapt(kind, n, b, th, h, yt_s)
    if kind == SINGLE:
        for j in range(P):
            x[n, b, j] = x[n, b, j] + dt * v[n, b, j]
    else:
        if kind == DOUBLE:
            for j in range(P):
                acc[j] = uh[n, b, j]
        else:
            acceleration(kind, n, b, x, v, uh[n, b], plant, acc)
        for j in range(P):
            x[n, b, j] = x[n, b, j] + dt * v[n, b, j]
            v[n, b, j] = v[n, b, j] + dt * acc[j]
    if alg == 2 and upd:
        for j in range(P):
            pf[n, b, j] = pf[n, b, j] + h * qf[n, b, j]
            qf[n, b, j] = qf[n, b, j] + h * qd[j]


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
    references, ring length); ``fl`` = (dt, switch width, divergence limit).
    ``state`` = (x, v, theta_hat, p, q, held input), each (N, B, ·);
    ``refs`` = (r, vr, ar), each (kk, N, B or 1, p); ``bt`` the filter gains (kk, N, B);
    ``feed`` = (ring, held, per-variant change bounds, change rows, their ring rows,
    their noise, active, all active); ``rec`` the samples (S, N, B, ·). A variant
    found diverged at a sample is frozen at NaN, its step written to ``stop_k``.
    """
    alg, edge, impaired, noise_on, every, k0, kk, shared, L = (
        ints[0], ints[1], ints[2], ints[3], ints[4], ints[5], ints[6], ints[7], ints[8],
    )  # fmt: skip
    dt, w, lim = fl[0], fl[1], fl[2]
    x, v, th, pf, qf, uh = state
    R, VR, AR = refs
    ring, held, vbounds, ch_rows, ch_src, ch_noise, active, all_active = feed
    rec_x, rec_v, rec_th, rec_p, rec_q = rec
    N, B, P = x.shape[0], x.shape[1], x.shape[2]
    vals = np.empty((N, P))
    beta = np.zeros(N)
    terms = np.empty((N, P))
    tmp = np.empty((6, P))
    scratch = (tmp[0], tmp[1], tmp[2], tmp[3], tmp[4], tmp[5], np.empty(5))
    for b in range(B):
        if diverged[b]:
            continue
        br = 0 if shared else b
        for c in range(kk):
            k = k0 + c
            if k % every == 0:
                if record(k, k // every, b, dt, lim, alg, kinds, x, v, th, pf, qf, rec_x, rec_v, rec_th, rec_p, rec_q):
                    diverged[b] = True
                    diverged_at[b] = k * dt
                    stop_k[b] = k
                    break
            for n in range(N):
                for j in range(P):
                    vals[n, j] = x[n, b, j] if alg == 1 else pf[n, b, j] + qf[n, b, j]
                if alg == 2:
                    beta[n] = bt[c, n, b]
            if impaired:
                publish_and_hold(k, c, b, vals, beta, alg, ring, L, held, vbounds, ch_rows, ch_src, ch_noise, noise_on)
            neighbour_terms(c, b, B, alg, edge, impaired, w, vals, beta, first, nbr, held, active, all_active, terms)
            for n in range(N):
                agent_step(
                    k, n, b, alg, dt, w, kinds, gains, plant, period, offset, x, v, th, pf, qf, uh,
                    R[c, n, br], VR[c, n, br], AR[c, n, br], terms[n], scratch,
                )  # fmt: skip
