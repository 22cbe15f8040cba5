"""The channel's draws and schedule as plain loops, the forms the engine compiles (:func:`bind`).

Loops over rows and steps that call the shared maths of :mod:`agents.channel.streams`
and :mod:`agents.channel.draws` (:func:`~agents.channel.streams.unit`,
:func:`~agents.channel.normal.normal_scalar`, ...) on scalars, and give what
:func:`~agents.channel.fates.message_fates`, :func:`~agents.channel.draws.draw_noise`
and :meth:`~agents.channel.schedule.Schedule.advance` give, bit for bit
(tests/test_channel.py). This package never imports numba: :func:`bind` clones the
loops for a wrapper (``numba.njit``) that the engine passes.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.channel.counts import HIST_BINS
from agents.channel.draws import delay_steps, pareto_delay_scalar, uniform_delay
from agents.channel.exact import exp_scalar, exp_series, log_scalar, log_series
from agents.channel.fates import Fates
from agents.channel.normal import normal_scalar, signed_unit_of, tail_scalar
from agents.channel.streams import (
    MAX_TRIES,
    P_DELAY,
    P_DUP,
    P_DUP_DELAY,
    P_LOSS,
    P_NOISE,
    P_STATE,
    mix,
    open_unit_of,
    stream,
    unit,
    unit_of,
    unit_open,
    word,
)
from agents.channel.table import LinkTable

_DELAY_CODE = {"constant": 0, "uniform": 1, "normal": 2, "pareto": 3, "empirical": 4}


def delay_rows(tab: LinkTable) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Per row: delay kind code (-1: no delay), parameters (R, 8), empirical samples (R, W) and their number."""
    R = tab.n
    code = np.full(R, -1, dtype=np.int64)
    par = np.zeros((R, 8))
    width = max((g[2]["table"].shape[1] for g in tab.delay_groups if g[0] == "empirical"), default=1)
    table = np.zeros((R, width))
    n_samples = np.ones(R, dtype=np.int64)
    for kind, rows, col in tab.delay_groups:
        code[rows] = _DELAY_CODE[kind]
        for j, name in enumerate(("value", "low", "high", "mean", "std", "scale", "shape", "cap")):
            par[rows, j] = col[name][:, 0]
        if kind == "empirical":
            table[rows, : col["table"].shape[1]] = col["table"]
            n_samples[rows] = col["n_samples"][:, 0]
    return code, par, table, n_samples


def _delay_loop(code, a, b, c, key, base, s1, s2, m):
    """The delay of message ``m`` (its ordinal, uint64) of one row as :func:`draw_delays` draws it, from scalars.

    ``code`` 1: uniform on [a, b]; 2: normal of mean a and deviation b, truncated at 0; 3: Pareto
    of scale a and shape b, at most c (a constant and an empirical delay are drawn by the caller).
    ``base`` is its first purpose; ``s1, s2`` the row's streams of purposes ``base`` and
    ``base + 1`` (the first two candidates'), made once per row. Scalars only: an array passed
    to a compiled callee costs two atomic reference counts a call.
    """
    if code == 1:
        return uniform_delay(a, b, unit(s1, m))
    if code == 3:
        return pareto_delay_scalar(a, b, c, unit_open(s1, m))
    if code != 2:  # a row without delay in a table with some
        return 0.0
    mean, std = a, b
    for t in range(2 * MAX_TRIES):
        st = s1 if t == 0 else (s2 if t == 1 else stream(key, np.uint64(base + t + 1)))
        cand = mean + std * normal_scalar(st, m)
        if cand >= 0:
            return cand
    return 0.0


def _copy_delay(code, d_const, steps_const, a, b, c, table, n, key, base, s1, s2, m, dt):
    """``(delay, steps)`` of one copy of message ``m`` of a row: :func:`_delay_loop`, or its constant or sample.

    Inlined by the engine (:data:`INLINE`), so the row's ``table`` costs no call.
    """
    if code == 0:
        return d_const, steps_const
    if code == 4:
        d = table[min(np.int64(unit(s1, m) * n), n - 1)]
    else:
        d = _delay_loop(code, a, b, c, key, base, s1, s2, m)
    return d, np.int64(delay_steps(d, dt))


def fates_loop(
    key,
    per,
    off,
    ev,
    first,
    spacing,
    loss,
    flags,
    code,
    par,
    table,
    n_samples,
    dup_p,
    m0,
    dt,
    bad,  # fmt: skip
    out_b,
    out_f,
    out_i,
):
    """:func:`message_fates` of messages ``m0 .. m0 + K - 1`` as a loop, into ``out_*`` (R, K) arrays.

    Each draw's counter is the message's ordinal on its row (``first``, ``spacing``:
    :func:`~agents.channel.table.message_steps`). ``loss`` = (is_ge, p, r,
    loss_bad, loss_good) rows (5, R); ``flags`` = (any loss, any Gilbert-Elliott,
    any delay, any duplicate); ``bad`` (R,) the chain states, updated. ``out_b`` =
    (offered, lost, duplicate), ``out_f`` = (delay, dup delay), ``out_i`` = (usable,
    dup usable), each (3 | 2, R, K).
    """
    R, K = out_b.shape[1], out_b.shape[2]
    any_loss, any_delay, any_dup = flags[0], flags[2], flags[3]  # flags[1]: any Gilbert-Elliott row
    s_state, s_loss, s_dup = np.uint64(P_STATE + 1), np.uint64(P_LOSS + 1), np.uint64(P_DUP + 1)
    zero_steps = np.int64(delay_steps(0.0, dt))
    for r in range(R):
        k = key[r]
        st_state, st_loss, st_dup = stream(k, s_state), stream(k, s_loss), stream(k, s_dup)
        # The first try's delay streams, and a constant delay's steps: once per row, not per message.
        sd1, sd2 = stream(k, np.uint64(P_DELAY + 1)), stream(k, np.uint64(P_DELAY + 2))
        su1, su2 = stream(k, np.uint64(P_DUP_DELAY + 1)), stream(k, np.uint64(P_DUP_DELAY + 2))
        cr = code[r]
        par_r, table_r, n_r = par[r], table[r], n_samples[r]  # views made once per row, not per message
        d_const = par_r[0] if cr == 0 else 0.0
        # The kind's parameters: (low, high), (mean, std) or (scale, shape, cap).
        da, db, dc = (
            (par_r[1], par_r[2], 0.0)
            if cr == 1
            else ((par_r[3], par_r[4], 0.0) if cr == 2 else (par_r[5], par_r[6], par_r[7]))
        )
        steps_const = np.int64(delay_steps(d_const, dt))
        is_ge, p, rr, lb, lg = loss[0, r] != 0.0, loss[1, r], loss[2, r], loss[3, r], loss[4, r]
        # Draws only for the impairments this row has (the others' counters are untouched by skipping them).
        row_loss = any_loss and (is_ge or lg > 0.0)
        row_dup = any_dup and dup_p[r] > 0.0
        b = bad[r] and is_ge
        # Offered at m >= off with (m - off) % per == 0 and m % ev == 0: counters, not two modulos a step.
        pr, o, e = per[r], off[r], ev[r]
        next_pub = o if m0 <= o else o + (m0 - o + pr - 1) // pr * pr
        next_ev = (m0 + e - 1) // e * e
        f0, sp = first[r], spacing[r]
        ordinal = 0 if m0 <= f0 else (m0 - f0 + sp - 1) // sp  # of the first message at or after m0
        for c in range(K):
            m = m0 + c
            pub, fresh = m == next_pub, m == next_ev
            if pub:
                next_pub += pr
            if fresh:
                next_ev += e
            offered = pub and fresh
            mu = np.uint64(ordinal)
            if offered:
                ordinal += 1
            lost = False
            if offered and row_loss:
                found = b
                if is_ge:
                    u = unit(st_state, mu)
                    b = u < p if not b else not u < rr
                p_loss = lb if found and is_ge else lg
                lost = unit(st_loss, mu) < p_loss
            sent = offered and not lost
            d, ds = 0.0, zero_steps
            if sent and any_delay:
                d, ds = _copy_delay(cr, d_const, steps_const, da, db, dc, table_r, n_r, k, P_DELAY, sd1, sd2, mu, dt)
            dup = sent and row_dup and unit(st_dup, mu) < dup_p[r]
            dd, dds = 0.0, zero_steps
            if dup and any_delay:
                dd, dds = _copy_delay(
                    cr, d_const, steps_const, da, db, dc, table_r, n_r, k, P_DUP_DELAY, su1, su2, mu, dt
                )
            out_b[0, r, c], out_b[1, r, c], out_b[2, r, c] = offered, lost, dup
            out_f[0, r, c], out_f[1, r, c] = d, dd
            out_i[0, r, c] = m + ds if sent else -1
            out_i[1, r, c] = m + dds if dup else -1
        bad[r] = b


def noise_streams(key, dim):
    """The streams of :func:`draw_noise`'s draws per row, (R, max(dim, 1)) uint64: what :func:`noise_loop` takes."""
    streams = np.zeros((len(key), max(dim, 1)), dtype=np.uint64)
    for r in range(len(key)):
        for c in range(dim):
            streams[r, c] = stream(key[r], np.uint64(P_NOISE + c + 1))
    return streams


def noise_loop(streams, std, first, spacing, rows, m, out):
    """:func:`draw_noise` as a loop: noise of the message of step ``m[i]`` on row ``rows[i]`` into ``out`` (n, dim).

    ``streams`` is :func:`noise_streams` of the rows' keys, made once per table rather than per message;
    ``first`` and ``spacing`` give each message's ordinal, the draws' counter.
    """
    dim = out.shape[1]
    for i in range(len(rows)):
        r = rows[i]
        sd = std[r]
        if sd > 0:
            since = max(m[i] - first[r], 0)
            ordinal = np.uint64(since if spacing[r] == 1 else since // spacing[r])  # a division costs ~40 cycles
            for c in range(dim):
                out[i, c] = sd * normal_scalar(streams[r, c], ordinal)
        else:
            for c in range(dim):
                out[i, c] = 0.0


def ou_noise_loop(streams, std, ou_a, ou_c, first, spacing, rows, m, done, state, out):
    """:func:`noise_loop` with the OU rows of :mod:`agents.channel.ou` (``ou_a`` not ``WHITE``) filtered.

    An OU row's value at ordinal n is ``a e_{n-1} + c w_n`` (``e_0 = w_0``), ``w_n`` the
    white draw of counter n; ``done`` (R,) and ``state`` (R, dim) hold each row's last
    ordinal drawn and its value, carried from chunk to chunk (the ordinals of a row's
    messages must not go back). A white row (``ou_a < 0``) is :func:`noise_loop`'s.
    """
    dim = out.shape[1]
    for i in range(len(rows)):
        r = rows[i]
        sd = std[r]
        since = max(m[i] - first[r], 0)
        n = since if spacing[r] == 1 else since // spacing[r]
        if sd > 0 and ou_a[r] < 0:
            for c in range(dim):
                out[i, c] = sd * normal_scalar(streams[r, c], np.uint64(n))
        elif sd > 0:
            a, cc = ou_a[r], ou_c[r]
            while done[r] < n:  # the ordinals a held message skipped: the state passes through them
                done[r] += 1
                for c in range(dim):
                    w = sd * normal_scalar(streams[r, c], np.uint64(done[r]))
                    state[r, c] = w if done[r] == 0 else a * state[r, c] + cc * w
            for c in range(dim):
                out[i, c] = state[r, c]
        else:
            for c in range(dim):
                out[i, c] = 0.0


def schedule_loop(k0, n_steps, fate_flags, fate_delays, fate_usable, reorder, stale_steps, flags, last_held, was_stale,
                  in_flight, counts, delay_max, held, active, in_flight_after, kept_rows, kept_delays, kept_per_row,
                  stale_events):  # fmt: skip
    """:meth:`Schedule.advance` after the draws, as a loop over rows and steps: held messages, freshness, counts.

    ``fate_flags`` (offered, lost, duplicate), ``fate_delays`` (delay, dup delay) and
    ``fate_usable`` (usable, dup usable) are :func:`fates_loop`'s outputs; ``flags`` =
    (any delay, any duplicate, any stale); ``last_held, was_stale`` (R,) the
    schedule's state before ``k0``, updated; ``in_flight`` (3, n) the copies in flight
    (row, usable-from, message); ``counts`` (8, R) the integer counts of
    :data:`LinkCounts.FIELDS` in that order, ``delay_max`` their maximum delay, both
    updated. Writes ``held, active`` (R, K), the copies still in flight to
    ``in_flight_after``, the kept copies' rows and delays (``kept_rows, kept_delays``:
    any delay) or their number per row (``kept_per_row``), and the stale rises and
    falls ``stale_events`` (3, n: row, step offset, rise). Returns (copies in flight,
    kept delays, stale events, the largest delay in steps of a copy drawn now).
    """
    R, K = fate_flags.shape[1], fate_flags.shape[2]
    any_delay, any_dup, any_stale = flags[0], flags[1], flags[2]
    late = any_delay or any_dup  # a copy may become usable after its own step
    # Per row and step, the newest message that becomes usable then; without delays a copy is usable at its step.
    newest_at = np.full((R, K) if late else (1, 1), -1, dtype=np.int64)
    n_arrived = np.zeros(R, dtype=np.int64)  # copies usable within this chunk, per row
    n_flying, n_kept, n_events, max_delay_steps = 0, 0, 0, 0
    chunk_end = k0 + K
    for i in range(in_flight.shape[1]):  # copies drawn before this chunk
        row, usable, msg = in_flight[0, i], in_flight[1, i], in_flight[2, i]
        if usable < chunk_end:
            newest_at[row, usable - k0] = max(newest_at[row, usable - k0], msg)
            n_arrived[row] += 1
        else:
            in_flight_after[0, n_flying], in_flight_after[1, n_flying], in_flight_after[2, n_flying] = row, usable, msg
            n_flying += 1
    for row in range(R):
        holding, stale_before = last_held[row], was_stale[row]
        n_taken = 0  # copies that became the held message
        delay_sum_ns = 0.0
        row_delay_max = delay_max[row]
        # The row's counts in integers here, added to counts once: the same sums as step by step.
        n_offered, n_lost, n_delivered, n_duplicated, n_rises, n_stale, n_kept_here = 0, 0, 0, 0, 0, 0, 0
        for col in range(K):
            msg = k0 + col
            offered, lost = fate_flags[0, row, col], fate_flags[1, row, col]
            n_offered += offered
            n_lost += lost
            newest = -1
            for copy in range(2):
                arrives = (offered and not lost) if copy == 0 else fate_flags[2, row, col]
                usable = fate_usable[copy, row, col]
                if not arrives or usable >= n_steps:
                    continue
                if copy == 0:  # delivered, duplicated
                    n_delivered += 1
                else:
                    n_duplicated += 1
                if any_delay:
                    delay = fate_delays[copy, row, col]
                    delay_sum_ns += np.rint(delay * 1e9)
                    row_delay_max = max(row_delay_max, delay)
                    kept_rows[n_kept], kept_delays[n_kept] = row, delay
                    n_kept += 1
                else:
                    n_kept_here += 1
                if late:
                    max_delay_steps = max(max_delay_steps, usable - msg)
                    if usable < chunk_end:
                        newest_at[row, usable - k0] = max(newest_at[row, usable - k0], msg)
                        n_arrived[row] += 1
                    else:
                        in_flight_after[0, n_flying], in_flight_after[1, n_flying] = row, usable
                        in_flight_after[2, n_flying] = msg
                        n_flying += 1
                else:  # usable at its own step, the newest there
                    newest = msg
            if late:
                newest = newest_at[row, col]
            if reorder[row]:
                if newest >= 0:
                    holding = newest
                    n_taken += 1
            else:
                if newest > holding:
                    n_taken += 1
                    holding = newest
            held[row, col] = holding
            is_active = holding >= 0
            if any_stale:
                stale = is_active and msg - holding > stale_steps[row]
                is_active = is_active and not stale
                if stale != stale_before:
                    stale_events[0, n_events], stale_events[1, n_events], stale_events[2, n_events] = row, col, stale
                    n_events += 1
                    n_rises += stale  # stale_intervals: the rises
                n_stale += stale
                stale_before = stale
            active[row, col] = is_active
        counts[0, row] += n_offered
        counts[1, row] += n_lost
        counts[2, row] += n_delivered
        counts[3, row] += n_duplicated
        if late:
            counts[4, row] += n_arrived[row] - n_taken
        counts[5, row] += n_rises
        counts[6, row] += n_stale
        counts[7, row] += np.int64(delay_sum_ns)
        delay_max[row] = row_delay_max
        kept_per_row[row] += n_kept_here
        if K:
            last_held[row], was_stale[row] = holding, stale_before
    return n_flying, n_kept, n_events, max_delay_steps


def delay_bins_loop(edges, d, out):
    """:func:`~agents.channel.counts.delay_bins` as a loop into ``out``: how many of ``edges`` each delay reaches.

    ``edges`` is ``EDGES[:-1]`` padded with inf to 512 entries; a binary search of nine fixed
    halvings without a branch (a mispredicted one costs more than the search). The comparisons
    are exact, so the bins are the numpy form's.
    """
    for i in range(len(d)):
        x = d[i]
        base = 0
        half = 256
        while half > 0:
            base += half * (edges[base + half - 1] <= x)
            half >>= 1
        out[i] = 1 + min(base, HIST_BINS - 2) if x > 0.0 else 0  # an infinite delay reaches the pads too


KERNELS = (mix, stream, word, unit_of, open_unit_of, unit, unit_open, log_series, exp_series, log_scalar, exp_scalar,
           signed_unit_of, tail_scalar, normal_scalar, delay_steps, uniform_delay, pareto_delay_scalar,
           _delay_loop, _copy_delay, fates_loop, noise_streams, noise_loop, ou_noise_loop, schedule_loop,
           delay_bins_loop)  # fmt: skip
"""What :func:`bind` clones, callees first (from :mod:`~agents.channel.streams`, :mod:`~agents.channel.exact`,
:mod:`~agents.channel.draws` and here)."""


INLINE = ("mix", "stream", "word", "unit_of", "open_unit_of", "unit", "unit_open", "signed_unit_of", "normal_scalar",
          "uniform_delay", "delay_steps", "_delay_loop", "_copy_delay")  # fmt: skip
"""Kernels the engine inlines into their callers: a compiled call costs about as much as a normal draw."""


def kernel_globals() -> dict[str, Any]:
    """One namespace for the clones: this module's globals and those of every module a kernel of :data:`KERNELS` is in.

    Raises
    ------
    ValueError
        If two of those modules bind a name to different objects (a clone would read the wrong one).
    """
    env = dict(globals())
    for module in dict.fromkeys(sys.modules[fn.__module__] for fn in KERNELS):
        for name, value in vars(module).items():
            if name.startswith("__") and name.endswith("__"):
                continue  # the module's own __name__, __file__, ...: this module's stay
            if name in env and env[name] is not value:
                raise ValueError(f"{module.__name__}.{name} differs from another kernel module's {name}")
            env[name] = value
    return env


def bind(wrap: Callable[[Callable[..., Any]], Any] | None = None) -> dict[str, Any]:
    """Every function of :data:`KERNELS` cloned against one new namespace, each clone calling the others' clones.

    The namespace is :func:`kernel_globals` (the kernels live in several modules,
    and a clone must find every callee, and every constant, there); each clone
    replaces its original in it, callees first. ``wrap`` (``numba.njit`` in the
    engine) is applied to each clone; this package never imports numba, so an
    agent process never loads it.
    """
    env = kernel_globals()
    for fn in KERNELS:
        clone = types.FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, fn.__closure__)
        clone.__doc__, clone.__qualname__ = fn.__doc__, fn.__qualname__
        env[fn.__name__] = wrap(clone) if wrap is not None else clone
    return {fn.__name__: env[fn.__name__] for fn in KERNELS}


def fates_from_loop(fn: Callable[..., None], cols: tuple[NDArray, ...], tab: LinkTable, m0: int, K: int, dt: float,
                    bad: NDArray | None = None) -> Fates:  # fmt: skip
    """:func:`message_fates` computed by ``fn`` (``fates_loop`` or its clone), ``cols`` of :func:`loop_columns`."""
    R = tab.n
    b = np.zeros(R, dtype=bool) if bad is None else np.array(bad, dtype=bool)
    out_b, out_f, out_i = np.empty((3, R, K), dtype=bool), np.empty((2, R, K)), np.empty((2, R, K), dtype=np.int64)
    fn(*cols, int(m0), float(dt), b, out_b, out_f, out_i)
    return Fates(int(m0), out_b[0], out_b[1], out_f[0], out_i[0], out_b[2], out_f[1], out_i[1], b)


def loop_columns(tab: LinkTable) -> tuple[NDArray, ...]:
    """The per-row arrays :func:`fates_loop` takes before ``m0`` (built once per table)."""
    ge, p, r, lb, lg = tab.loss
    flags = np.array([tab.any_loss, bool(ge.any()), bool(tab.delay_groups), bool((tab.duplicate > 0).any())])
    loss = np.array([ge.astype(float), p, r, lb, lg]).reshape(5, tab.n)
    return (tab.key, tab.period, tab.offset, tab.every, tab.first, tab.spacing, loss, flags, *delay_rows(tab),
            tab.duplicate.astype(float))  # fmt: skip
