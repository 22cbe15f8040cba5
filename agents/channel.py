r"""Impairment models of the two channels: delay, loss, bursts, duplication, reordering, noise, hold.

Pure maths, no I/O. The in-process engine and the agent process call the same
functions, so a lockstep networked run applies exactly the draws the engine
applies. What this module answers, for every directed link j -> i of the
channel an algorithm reads (``sensing`` for Algorithm 1, ``comm`` for
Algorithm 2) and every step k: which of j's past messages does i hold at k,
with which noise, and is it fresh enough to use.

Semantics, at the receiving end of link j -> i:

- j offers a message at each step m at which it updates (every ``period``
  steps from ``offset``) and, on the sensing channel, ``m % every == 0`` (a
  fresh measurement every ``every`` steps, held between);
- each offered message is lost (Bernoulli, or a Gilbert-Elliott chain whose
  state moves once per offered message) or delayed by d seconds, then usable
  from step ``m + ceil(d / dt)``; with probability ``duplicate`` it arrives a
  second time, with a delay of its own;
- at each step i holds, per neighbour, the newest usable message (the largest
  m; with ``reorder`` the one that became usable last, the largest m among
  those that became usable at the same step) and keeps it until another is
  usable; a usable copy that is not taken is counted as ``discarded_old``;
- before its first usable message, and while its held message is older than
  ``stale_after`` seconds, the neighbour is left out of i's sums.

Randomness is counter-based: every draw for link (channel, j, i), purpose and
message step m is SplitMix64's output at counter m for a key hashed from
``(seed, channel, j, i, purpose)``, so any subset of the draws, taken in any
order and any chunking (all links and steps at once in the engine, one
message at a time in an agent), has the same values. SplitMix64 is the
generator that seeds xoshiro and passes BigCrush; here it is evaluated on
numpy ``uint64`` arrays.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

CHANNELS = ("sensing", "comm")
DELAY_KINDS = ("constant", "uniform", "normal", "pareto", "empirical")
LOSS_KINDS = ("bernoulli", "gilbert-elliott")
NOISE_KINDS = ("gaussian",)
# Draw purposes: each has its own stream per link. Truncated-normal delays use
# up to _MAX_TRIES Box-Muller pairs (two candidates each) before falling back to 0.
_P_LOSS, _P_STATE, _P_DUP = 0, 1, 2
_P_DELAY = 8  # + 2 * try (+1): the original copy's delay draws
_P_DUP_DELAY = 48  # the duplicate copy's delay draws
_P_NOISE = 96  # + 2 * component (+1)
_MAX_TRIES = 16
_STEP_TOL = 1e-9  # d / dt within this of an integer counts as that integer (0.02 / 1e-3 = 20.000000000000004)
# Delay histogram for p50 / p99: an exact zero bin, then 50 bins per decade from 1 us to 1000 s (a
# quantile within 4.7 %); int32 counts. One histogram per link: 39,800 links hold 72 MB of them.
_HIST_LO, _HIST_DECADES, _HIST_PER_DECADE = 1e-6, 9, 50
HIST_BINS = 2 + _HIST_DECADES * _HIST_PER_DECADE

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))
_TWO_M53 = 2.0**-53
_ONE = np.uint64(1)
STALE_LOG_MAX = 1000  # stale intervals logged per schedule (all are counted)


# --------------------------------------------------------------------------- models
@dataclass(frozen=True)
class Delay:
    """A delay distribution, in seconds.

    Parameters
    ----------
    kind : {"constant", "uniform", "normal", "pareto", "empirical"}
    value : float
        ``constant``.
    low, high : float
        ``uniform`` on [low, high].
    mean, std : float
        ``normal``, truncated at 0 (drawn again while negative).
    scale, shape : float
        ``pareto`` (type I): ``scale / U ** (1 / shape)``, at least ``scale``; mean
        ``shape scale / (shape - 1)`` for shape > 1.
    cap : float
        Upper bound applied to ``pareto`` (inf: none).
    samples : tuple of float
        ``empirical``: drawn uniformly from these.
    """

    kind: str = "constant"
    value: float = 0.0
    low: float = 0.0
    high: float = 0.0
    mean: float = 0.0
    std: float = 0.0
    scale: float = 0.0
    shape: float = 1.0
    cap: float = math.inf
    samples: tuple[float, ...] = ()

    @property
    def zero(self) -> bool:
        """Whether every draw is 0."""
        k = self.kind
        return (
            (k == "constant" and self.value == 0)
            or (k == "uniform" and self.high == 0)
            or (k == "normal" and self.mean == 0 and self.std == 0)
            or (k == "empirical" and not any(self.samples))
            or (k == "pareto" and (self.scale == 0 or self.cap == 0))
        )


@dataclass(frozen=True)
class Loss:
    """A loss model: ``bernoulli {p}`` or ``gilbert-elliott {p, r, loss_bad, loss_good}``.

    Gilbert-Elliott is netem's ``gemodel p r 1-h 1-k``: ``p`` and ``r`` are the
    per-message transition probabilities good -> bad and bad -> good; each
    message is lost with ``loss_bad`` or ``loss_good`` by the state it finds,
    then the state moves. The chain starts good. Long-run loss rate
    ``(p loss_bad + r loss_good) / (p + r)``.
    """

    kind: str = "bernoulli"
    p: float = 0.0
    r: float = 1.0
    loss_bad: float = 1.0
    loss_good: float = 0.0

    @property
    def zero(self) -> bool:
        """Whether no message is ever lost."""
        if self.kind == "bernoulli":
            return self.p == 0
        return self.loss_good == 0 and (self.p == 0 or self.loss_bad == 0)

    @property
    def rate(self) -> float:
        """Long-run fraction of messages lost."""
        if self.kind == "bernoulli":
            return self.p
        if self.p + self.r == 0:
            return self.loss_good
        return (self.p * self.loss_bad + self.r * self.loss_good) / (self.p + self.r)


@dataclass(frozen=True)
class ChannelModel:
    """Everything that happens to one directed link's messages (see the module docstring).

    Parameters
    ----------
    delay : Delay
    loss : Loss
    noise_std : float
        Standard deviation of the Gaussian noise added to each measured
        component (the sensing channel's).
    every : int
        A fresh measurement every ``every`` steps (the sensing channel's).
    duplicate : float
        Probability that a message arrives a second time.
    reorder : bool
        Whether the copy that became usable last is held, even if older.
    stale_after : float
        Seconds; held data older than this leaves the receiver's sums (inf: never).
    """

    delay: Delay = field(default_factory=Delay)
    loss: Loss = field(default_factory=Loss)
    noise_std: float = 0.0
    every: int = 1
    duplicate: float = 0.0
    reorder: bool = False
    stale_after: float = math.inf

    @property
    def ideal(self) -> bool:
        """Whether the link delivers every message at once, intact (today's network)."""
        return (
            self.delay.zero
            and self.loss.zero
            and self.noise_std == 0
            and self.every == 1
            and self.duplicate == 0
            and math.isinf(self.stale_after)
        )


IDEAL = ChannelModel()


@dataclass(frozen=True)
class Link:
    """One directed link ``src -> dst`` of a channel, as its receiver (``dst``) applies it.

    Parameters
    ----------
    channel : {"sensing", "comm"}
    src, dst : int
        Sender and receiver ids.
    model : ChannelModel
    seed : int
        The run's seed; with (channel, src, dst) it keys every draw of the link.
    src_period, src_offset : int
        When the sender updates, and so publishes: steps ``src_offset + n src_period``.
    """

    channel: str
    src: int
    dst: int
    model: ChannelModel = IDEAL
    seed: int = 0
    src_period: int = 1
    src_offset: int = 0

    @property
    def ideal(self) -> bool:
        """Whether every message of every step arrives at once, intact."""
        return self.model.ideal and self.src_period == 1 and self.src_offset == 0


# --------------------------------------------------------------------------- counter-based draws
def _mix(z: NDArray) -> NDArray:
    """SplitMix64's output function on uint64 (arrays or, compiled, scalars; wrapping arithmetic, meant to overflow)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def _stream(key: NDArray, purpose1: NDArray) -> NDArray:
    """The stream of draws ``(key, purpose)`` of a link, ``purpose1 = purpose + 1`` as uint64."""
    return _mix(key ^ _mix(purpose1 * _GAMMA))


def _unit(stream: NDArray, m: NDArray) -> NDArray:
    """The uniform in [0, 1) at counter ``m`` (uint64) of a stream: 53 bits of SplitMix64, exact in float64."""
    return (_mix(stream + (m + _ONE) * _GAMMA) >> _S11) * _TWO_M53


def _radius(u1: NDArray) -> NDArray:
    """Box-Muller's radius of a uniform: 1 - u1 in (0, 1], so the log is finite."""
    return np.sqrt(-2.0 * np.log1p(-u1))


def _angle(u2: NDArray) -> NDArray:
    """Box-Muller's angle of a uniform."""
    return 2.0 * np.pi * u2


def _delay_steps(d: NDArray, dt: float) -> NDArray:
    """Steps from a message to its first usable step, as floats: ``ceil(d / dt)`` up to :data:`_STEP_TOL`."""
    return np.maximum(np.ceil(d / dt - _STEP_TOL), 0.0)


def _uniform_delay(lo: NDArray, hi: NDArray, u: NDArray) -> NDArray:
    return lo + (hi - lo) * u


def _pareto_delay(scale: NDArray, shape: NDArray, cap: NDArray, u: NDArray) -> NDArray:
    return np.minimum(scale / (1.0 - u) ** (1.0 / shape), cap)


def _zigzag(v: NDArray) -> NDArray:
    """Signed integers to uint64 without collisions (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...)."""
    v = np.asarray(v, dtype=np.int64)
    return np.where(
        v >= 0, v.astype(np.uint64) * np.uint64(2), (-(v + 1)).astype(np.uint64) * np.uint64(2) + np.uint64(1)
    )


def link_keys(seed: NDArray, channel: NDArray, src: NDArray, dst: NDArray) -> NDArray:
    """64-bit key of each link, hashed from (seed, channel index, src, dst); arrays broadcast together."""
    h = np.zeros(np.broadcast_shapes(*(np.shape(a) for a in (seed, channel, src, dst))), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for part in (seed, channel, src, dst):
            h = _mix(h ^ _mix(_zigzag(part) + _GAMMA))
    return h


def uniforms(key: NDArray, purpose: int, m: NDArray) -> NDArray:
    """Uniform draws in [0, 1): SplitMix64 at counter ``m`` of stream ``(key, purpose)``.

    Parameters
    ----------
    key : ndarray of uint64
        Link keys (:func:`link_keys`), broadcast against ``m``.
    purpose : int
    m : ndarray of int
        Message steps, >= 0.
    """
    with np.errstate(over="ignore"):
        stream = _stream(key, np.asarray(purpose + 1, dtype=np.uint64))
        return np.asarray(_unit(stream, np.asarray(m, dtype=np.uint64)), dtype=np.float64)


def _normal_pair(key: NDArray, purpose: int, m: NDArray) -> tuple[NDArray, NDArray]:
    """Two independent standard normals per (key, m) by Box-Muller, from streams ``purpose`` and ``purpose + 1``."""
    rad = _radius(uniforms(key, purpose, m))
    ang = _angle(uniforms(key, purpose + 1, m))
    return rad * np.cos(ang), rad * np.sin(ang)


@dataclass(frozen=True)
class LinkTable:
    """Links as parallel arrays, one row each (a batch repeats the links once per variant).

    Built by :func:`link_table`; every array has one entry per row.
    """

    links: tuple[Link, ...]
    key: NDArray
    src: NDArray
    dst: NDArray
    period: NDArray
    offset: NDArray
    every: NDArray
    reorder: NDArray
    stale_steps: NDArray  # float: inf for never
    duplicate: NDArray
    noise_std: NDArray
    delay_groups: tuple[tuple[str, NDArray, dict[str, NDArray]], ...] = ()
    loss: tuple[NDArray, ...] = ()  # (is_ge, p, r, loss_bad, loss_good) per row
    any_loss: bool = False
    timing: tuple[tuple[tuple[int, int, int], NDArray], ...] = ()  # ((period, offset, every), rows)

    @property
    def n(self) -> int:
        """Number of rows."""
        return len(self.links)


def link_table(links: Sequence[Link], dt: float) -> LinkTable:
    """The arrays of ``links`` for vectorised draws at step size ``dt``."""
    ls = tuple(links)

    def arr(f, dtype=float) -> NDArray:  # noqa: ANN001
        return np.array([f(lk) for lk in ls], dtype=dtype).reshape(len(ls))

    key = link_keys(
        arr(lambda lk: lk.seed, np.int64),
        arr(lambda lk: CHANNELS.index(lk.channel), np.int64),
        arr(lambda lk: lk.src, np.int64),
        arr(lambda lk: lk.dst, np.int64),
    )
    stale = arr(
        lambda lk: (
            math.floor(lk.model.stale_after / dt + _STEP_TOL) if math.isfinite(lk.model.stale_after) else math.inf
        )
    )
    return LinkTable(
        links=ls,
        key=key,
        src=arr(lambda lk: lk.src, np.int64),
        dst=arr(lambda lk: lk.dst, np.int64),
        period=arr(lambda lk: lk.src_period, np.int64),
        offset=arr(lambda lk: lk.src_offset, np.int64),
        every=arr(lambda lk: lk.model.every, np.int64),
        reorder=arr(lambda lk: lk.model.reorder, bool),
        stale_steps=stale,
        duplicate=arr(lambda lk: lk.model.duplicate),
        noise_std=arr(lambda lk: lk.model.noise_std),
        delay_groups=_delay_groups(ls),
        loss=_loss_params(ls),
        any_loss=any(not lk.model.loss.zero for lk in ls),
        timing=_timing(ls),
    )


def draw_delays(tab: LinkTable, m: NDArray, copy: int = 0) -> NDArray:
    """Delay in seconds of each row's message m, shape (R, K) for ``m`` of shape (K,) or (R, K).

    ``copy`` 0 is the message itself, 1 its duplicate (independent draws).
    """
    m2 = np.broadcast_to(np.asarray(m), (tab.n, np.shape(m)[-1]))
    out = np.zeros(m2.shape)
    base = _P_DELAY if copy == 0 else _P_DUP_DELAY
    for kind, rows, col in tab.delay_groups:
        key, mm = tab.key[rows, None], m2[rows]
        if kind == "constant":
            val = np.broadcast_to(col["value"], mm.shape)
        elif kind == "uniform":
            lo, hi = col["low"], col["high"]
            val = _uniform_delay(lo, hi, uniforms(key, base, mm))
        elif kind == "pareto":
            val = _pareto_delay(col["scale"], col["shape"], col["cap"], uniforms(key, base, mm))
        elif kind == "empirical":
            n = col["n_samples"]
            pick = np.minimum((uniforms(key, base, mm) * n).astype(np.int64), n - 1)
            val = np.take_along_axis(col["table"], pick, axis=1)
        else:  # normal, truncated at 0: the first non-negative of up to 2 * _MAX_TRIES candidates
            val = _truncated_normal(key, mm, col["mean"], col["std"], base)
        out[rows] = val
    return out


def _delay_groups(links: Sequence[Link]) -> tuple[tuple[str, NDArray, dict[str, NDArray]], ...]:
    """Rows with a non-zero delay, by kind, with their parameters as (rows, 1) columns (built once per table)."""
    by_kind: dict[str, list[int]] = {}
    for r, lk in enumerate(links):
        if not lk.model.delay.zero:
            by_kind.setdefault(lk.model.delay.kind, []).append(r)
    out = []
    for kind, rows_l in by_kind.items():
        ds = [links[r].model.delay for r in rows_l]
        col = {
            name: np.array([getattr(d, name) for d in ds])[:, None]
            for name in ("value", "low", "high", "mean", "std", "scale", "shape", "cap")
        }
        if kind == "empirical":
            width = max(len(d.samples) for d in ds)
            col["table"] = np.array([list(d.samples) + [0.0] * (width - len(d.samples)) for d in ds])
            col["n_samples"] = np.array([len(d.samples) for d in ds])[:, None]
        out.append((kind, np.array(rows_l, dtype=np.int64), col))
    return tuple(out)


def _truncated_normal(key: NDArray, m: NDArray, mean: NDArray, std: NDArray, base: int) -> NDArray:
    """``mean + std z`` for the first candidate z >= -mean / std of Box-Muller pairs ``(cos, sin)``, try by try.

    ``key``, ``mean`` and ``std`` have shape (R, 1), ``m`` (R, K); 0 where every candidate is negative
    (probability below 2^-32 for a mean >= 0). Only the draws still negative are redrawn, so the cost
    is that of one normal per message unless the mean is near 0.
    """
    shape = m.shape
    key, m = np.broadcast_to(key, shape).ravel(), m.ravel()
    mean, std = np.broadcast_to(mean, shape).ravel(), np.broadcast_to(std, shape).ravel()
    val = np.zeros(m.shape)
    todo = np.arange(m.size)
    for t in range(_MAX_TRIES):
        if not todo.size:
            break
        rad = _radius(uniforms(key[todo], base + 2 * t, m[todo]))
        ang = _angle(uniforms(key[todo], base + 2 * t + 1, m[todo]))
        cand = mean[todo] + std[todo] * (rad * np.cos(ang))
        ok = cand >= 0
        val[todo[ok]] = cand[ok]
        bad = ~ok
        todo, rad, ang = todo[bad], rad[bad], ang[bad]
        cand = mean[todo] + std[todo] * (rad * np.sin(ang))
        ok = cand >= 0
        val[todo[ok]] = cand[ok]
        todo = todo[~ok]
    return val.reshape(shape)


def draw_noise(tab: LinkTable, rows: NDArray, m: NDArray, dim: int) -> NDArray:
    """Sensing noise of message m on each given row, shape (len(rows), dim); zero on noiseless rows."""
    rows = np.asarray(rows, dtype=np.int64)
    m = np.asarray(m, dtype=np.int64)
    out = np.zeros((len(rows), dim))
    std = tab.noise_std[rows]
    live = std > 0
    if not live.any():
        return out
    key, mm = tab.key[rows[live]], m[live]
    for c in range(0, dim, 2):
        z1, z2 = _normal_pair(key, _P_NOISE + 2 * c, mm)
        out[live, c] = std[live] * z1
        if c + 1 < dim:
            out[live, c + 1] = std[live] * z2
    return out


# --------------------------------------------------------------------------- losses
def _loss_params(links: Sequence[Link]) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """(is_ge, p, r, loss_bad, loss_good) per row; Bernoulli rows have loss_good = p and never go bad."""
    ge = np.array([lk.model.loss.kind == "gilbert-elliott" for lk in links], dtype=bool)
    p = np.array([lk.model.loss.p for lk in links])
    r = np.array([lk.model.loss.r for lk in links])
    lb = np.array([lk.model.loss.loss_bad for lk in links])
    lg = np.array([lk.model.loss.loss_good if ge[n] else lk.model.loss.p for n, lk in enumerate(links)])
    return ge, p, r, lb, lg


def _timing(links: Sequence[Link]) -> tuple[tuple[tuple[int, int, int], NDArray], ...]:
    """Rows by (sender period, sender offset, every): rows share a handful, one pattern each."""
    timing: dict[tuple[int, int, int], list[int]] = {}
    for r, lk in enumerate(links):
        timing.setdefault((lk.src_period, lk.src_offset, lk.model.every), []).append(r)
    return tuple((k, np.array(v, dtype=np.int64)) for k, v in timing.items())


def offered_steps(tab: LinkTable, m: NDArray) -> NDArray:
    """Whether each row's sender offers a message at steps ``m``, shape (R, K)."""
    m = np.asarray(m)
    out = np.empty((tab.n, len(m)), dtype=bool)
    for (per, off, ev), rows in tab.timing:
        out[rows] = ((m - off) % per == 0) & (m >= off) & (m % ev == 0)
    return out


def gilbert_elliott_states(
    u_tr: NDArray, offered: NDArray, p: NDArray, r: NDArray, bad0: NDArray
) -> tuple[NDArray, NDArray]:
    """States found by each message and the state after the last, for rows of transition draws.

    Parameters
    ----------
    u_tr : ndarray, shape (R, K)
        Transition draws per message step.
    offered : ndarray of bool, shape (R, K)
        Steps at which a message is offered; the chain moves only at those.
    p, r : ndarray, shape (R,)
        Good -> bad and bad -> good probabilities.
    bad0 : ndarray of bool, shape (R,)
        State before the first step.

    Returns
    -------
    bad : ndarray of bool, shape (R, K)
        The state each step's message finds (before its own transition).
    bad_end : ndarray of bool, shape (R,)
    """
    R, K = u_tr.shape
    to_bad = u_tr < p[:, None]  # a good chain goes bad
    to_good = u_tr < r[:, None]  # a bad chain comes back
    # Each step either sets the state whatever it was (bad: to_bad & ~to_good; good: ~to_bad & to_good),
    # toggles it (both) or keeps it (neither); the chain is a scan of these, vectorised: the state after
    # step k is the last set value up to k, flipped once per toggle since.
    set_bad = offered & to_bad & ~to_good
    set_good = offered & ~to_bad & to_good
    toggle = offered & to_bad & to_good
    is_set = set_bad | set_good
    cols = np.arange(K)
    last_set = np.maximum.accumulate(np.where(is_set, cols, -1), axis=1)
    rows = np.arange(R)[:, None]
    base = np.where(last_set >= 0, set_bad[rows, np.maximum(last_set, 0)], bad0[:, None])
    tog = np.cumsum(toggle, axis=1)
    tog_at_set = np.where(last_set >= 0, tog[rows, np.maximum(last_set, 0)], 0)
    after = base ^ ((tog - tog_at_set) % 2 == 1)  # state after each step's transition
    before = np.concatenate([bad0[:, None], after[:, :-1]], axis=1)
    return before, after[:, -1] if K else bad0


@dataclass(frozen=True)
class Fates:
    """What the channel does to messages ``m0 .. m0 + K - 1`` of every row, drawn as :meth:`Schedule.advance` draws.

    Attributes
    ----------
    m0 : int
    offered, lost : ndarray of bool, shape (R, K)
        Whether the sender offers message m (it updates then and, on the sensing
        channel, ``m % every == 0``), and whether the channel loses it.
    delay, dup_delay : ndarray of float, shape (R, K)
        Delay in seconds of the message and of its duplicate (0 where there is none).
    usable, dup_usable : ndarray of int64, shape (R, K)
        Step from which that copy is usable, ``m + ceil(delay / dt)`` (-1 where there is none).
    duplicate : ndarray of bool, shape (R, K)
        Whether a second copy arrives.
    bad : ndarray of bool, shape (R,)
        Gilbert-Elliott state after message ``m0 + K - 1`` (pass it to the next call).
    """

    m0: int
    offered: NDArray
    lost: NDArray
    delay: NDArray
    usable: NDArray
    duplicate: NDArray
    dup_delay: NDArray
    dup_usable: NDArray
    bad: NDArray


def message_fates(tab: LinkTable, m0: int, K: int, dt: float, bad: NDArray | None = None) -> Fates:
    """Loss, delay and duplication of messages ``m0 .. m0 + K - 1`` on every row of ``tab``.

    The one place the channel's per-message draws are made: :meth:`Schedule.advance`
    turns them into what is held at each step, and an agent's realtime receiver
    applies them in wall-clock time (a Gilbert-Elliott chain must be drawn in
    order from message 0, passing ``bad`` on from one call to the next).

    Parameters
    ----------
    tab : LinkTable
    m0, K : int
        First message step and number of steps.
    dt : float
        Step size (for the usable-from steps).
    bad : ndarray of bool, shape (R,), optional
        Gilbert-Elliott state before ``m0`` (default: every chain good, as at step 0).
    """
    R = tab.n
    m = np.arange(m0, m0 + K, dtype=np.int64)
    mm = m[None, :]
    bad0 = np.zeros(R, dtype=bool) if bad is None else np.asarray(bad, dtype=bool)
    offered = offered_steps(tab, m)
    none = np.zeros((R, K), dtype=bool)
    bad_end = bad0
    if tab.any_loss:
        ge, p, r, lb, lg = tab.loss
        if ge.any():
            state, bad_end = gilbert_elliott_states(uniforms(tab.key[:, None], _P_STATE, mm), offered, p, r, bad0)
        else:
            state = none.copy()
        state &= ge[:, None]
        p_loss = np.where(state, lb[:, None], lg[:, None])
        lost = offered & (uniforms(tab.key[:, None], _P_LOSS, mm) < p_loss)
    else:
        lost = none
    sent = offered & ~lost
    any_delay = bool(tab.delay_groups)
    zero = np.zeros((R, K))

    def usable_from(d: NDArray, has: NDArray) -> NDArray:
        steps = _delay_steps(d, dt).astype(np.int64)
        return np.where(has, mm + steps, -1)

    delay = np.where(sent, draw_delays(tab, m), 0.0) if any_delay else zero
    if bool((tab.duplicate > 0).any()):
        dup = sent & (uniforms(tab.key[:, None], _P_DUP, mm) < tab.duplicate[:, None])
    else:
        dup = none
    dup_delay = np.where(dup, draw_delays(tab, m, copy=1), 0.0) if any_delay and dup.any() else zero
    return Fates(
        m0, offered, lost, delay, usable_from(delay, sent), dup, dup_delay, usable_from(dup_delay, dup), bad_end
    )


# --------------------------------------------------------------------------- the same draws as loops
# The engine compiles these (see :func:`bind`): plain loops over rows and steps that call the shared
# maths above (:func:`_mix`, :func:`_unit`, :func:`_radius`, ...) on scalars, and give what
# :func:`message_fates` and :func:`draw_noise` give, bit for bit (tests/test_channel.py).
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


def _delay_loop(code, par, table, n_samples, key, base, s1, s2, m):  # noqa: ANN001, ANN202 - compiled, numba-typed
    """The delay of message ``m`` (uint64) of one row as :func:`draw_delays` draws it, ``base`` its first purpose.

    ``s1, s2`` are the row's streams of purposes ``base`` and ``base + 1`` (the first try's), drawn once per row.
    """
    if code == 0:
        return par[0]
    if code == 1:
        return _uniform_delay(par[1], par[2], _unit(s1, m))
    if code == 3:
        return _pareto_delay(par[5], par[6], par[7], _unit(s1, m))
    if code == 4:
        n = n_samples
        pick = min(np.int64(_unit(s1, m) * n), n - 1)
        return table[pick]
    if code != 2:  # a row without delay in a table with some
        return 0.0
    mean, std = par[3], par[4]
    for t in range(_MAX_TRIES):
        st1 = s1 if t == 0 else _stream(key, np.uint64(base + 2 * t + 1))
        st2 = s2 if t == 0 else _stream(key, np.uint64(base + 2 * t + 2))
        rad = _radius(_unit(st1, m))
        ang = _angle(_unit(st2, m))
        cand = mean + std * (rad * np.cos(ang))
        if cand >= 0:
            return cand
        cand = mean + std * (rad * np.sin(ang))
        if cand >= 0:
            return cand
    return 0.0


def fates_loop(key, per, off, ev, loss, flags, code, par, table, n_samples, dup_p, m0, dt, bad, out_b, out_f, out_i):  # noqa: ANN001, ANN201, E501  # fmt: skip
    """:func:`message_fates` of messages ``m0 .. m0 + K - 1`` as a loop, into ``out_*`` (R, K) arrays.

    ``loss`` = (is_ge, p, r, loss_bad, loss_good) rows (5, R); ``flags`` = (any
    loss, any Gilbert-Elliott, any delay, any duplicate); ``bad`` (R,) the chain
    states, updated. ``out_b`` = (offered, lost, duplicate), ``out_f`` = (delay,
    dup delay), ``out_i`` = (usable, dup usable), each (3 | 2, R, K).
    """
    R, K = out_b.shape[1], out_b.shape[2]
    any_loss, any_ge, any_delay, any_dup = flags[0], flags[1], flags[2], flags[3]
    s_state, s_loss, s_dup = np.uint64(_P_STATE + 1), np.uint64(_P_LOSS + 1), np.uint64(_P_DUP + 1)
    zero_steps = np.int64(_delay_steps(0.0, dt))
    for r in range(R):
        k = key[r]
        st_state, st_loss, st_dup = _stream(k, s_state), _stream(k, s_loss), _stream(k, s_dup)
        # The first try's delay streams, and a constant delay's steps: once per row, not per message.
        sd1, sd2 = _stream(k, np.uint64(_P_DELAY + 1)), _stream(k, np.uint64(_P_DELAY + 2))
        su1, su2 = _stream(k, np.uint64(_P_DUP_DELAY + 1)), _stream(k, np.uint64(_P_DUP_DELAY + 2))
        cr = code[r]
        d_const = par[r][0] if cr == 0 else 0.0
        steps_const = np.int64(_delay_steps(d_const, dt))
        is_ge, p, rr, lb, lg = loss[0, r] != 0.0, loss[1, r], loss[2, r], loss[3, r], loss[4, r]
        b = bad[r]
        # Offered at m >= off with (m - off) % per == 0 and m % ev == 0: counters, not two modulos a step.
        pr, o, e = per[r], off[r], ev[r]
        next_pub = o if m0 <= o else o + (m0 - o + pr - 1) // pr * pr
        next_ev = (m0 + e - 1) // e * e
        for c in range(K):
            m = m0 + c
            mu = np.uint64(m)
            pub, fresh = m == next_pub, m == next_ev
            if pub:
                next_pub += pr
            if fresh:
                next_ev += e
            offered = pub and fresh
            lost = False
            if offered and any_loss:
                found = b
                if any_ge:  # every row's chain moves, as gilbert_elliott_states moves them
                    u = _unit(st_state, mu)
                    b = u < p if not b else not u < rr
                p_loss = lb if found and is_ge else lg
                lost = _unit(st_loss, mu) < p_loss
            sent = offered and not lost
            d, ds = 0.0, zero_steps
            if sent and any_delay:
                if cr == 0:
                    d, ds = d_const, steps_const
                else:
                    d = _delay_loop(cr, par[r], table[r], n_samples[r], k, _P_DELAY, sd1, sd2, mu)
                    ds = np.int64(_delay_steps(d, dt))
            dup = sent and any_dup and _unit(st_dup, mu) < dup_p[r]
            dd, dds = 0.0, zero_steps
            if dup and any_delay:
                if cr == 0:
                    dd, dds = d_const, steps_const
                else:
                    dd = _delay_loop(cr, par[r], table[r], n_samples[r], k, _P_DUP_DELAY, su1, su2, mu)
                    dds = np.int64(_delay_steps(dd, dt))
            out_b[0, r, c], out_b[1, r, c], out_b[2, r, c] = offered, lost, dup
            out_f[0, r, c], out_f[1, r, c] = d, dd
            out_i[0, r, c] = m + ds if sent else -1
            out_i[1, r, c] = m + dds if dup else -1
        bad[r] = b


def noise_streams(key, dim):  # noqa: ANN001, ANN201 - compiled, numba-typed
    """The streams of :func:`draw_noise`'s draws per row, (R, dim + 1) uint64: what :func:`noise_loop` takes."""
    streams = np.zeros((len(key), dim + 1), dtype=np.uint64)
    for r in range(len(key)):
        for c in range(0, dim, 2):
            streams[r, c] = _stream(key[r], np.uint64(_P_NOISE + 2 * c + 1))
            streams[r, c + 1] = _stream(key[r], np.uint64(_P_NOISE + 2 * c + 2))
    return streams


def noise_loop(streams, std, rows, m, out):  # noqa: ANN001, ANN201 - compiled, numba-typed
    """:func:`draw_noise` as a loop: noise of message ``m[i]`` on row ``rows[i]`` into ``out`` (n, dim).

    ``streams`` is :func:`noise_streams` of the rows' keys, made once per table rather than per message.
    """
    dim = out.shape[1]
    for i in range(len(rows)):
        r = rows[i]
        sd = std[r]
        if sd > 0:
            mu = np.uint64(m[i])
            for c in range(0, dim, 2):
                rad = _radius(_unit(streams[r, c], mu))
                ang = _angle(_unit(streams[r, c + 1], mu))
                out[i, c] = sd * (rad * np.cos(ang))
                if c + 1 < dim:
                    out[i, c + 1] = sd * (rad * np.sin(ang))
        else:
            for c in range(dim):
                out[i, c] = 0.0


def schedule_loop(k0, n_steps, fb, ff, fi, reorder, stale_steps, flags, held0, was_stale, pend, cnt, dmax,  # noqa: ANN001, ANN201, E501
                  held, active, new_pend, kept_r, kept_d, kept_n, ev):  # fmt: skip
    """:meth:`Schedule.advance` after the draws, as a loop over rows and steps: held messages, freshness, counts.

    ``fb, ff, fi`` are :func:`fates_loop`'s outputs; ``flags`` = (any delay, any
    duplicate, any stale); ``held0, was_stale`` (R,) the schedule's state, updated;
    ``pend`` (3, n) the copies in flight (row, usable-from, message); ``cnt`` (8, R)
    the integer counts of :data:`LinkCounts.FIELDS` in that order, ``dmax`` their
    maximum delay, both updated. Writes ``held, active`` (R, K), the copies still in
    flight to ``new_pend``, the kept copies' rows and delays (any delay) or their
    number per row (``kept_n``), and the stale rises and falls ``ev`` (3, n: row,
    step offset, rise). Returns (copies in flight, kept delays, stale events, the
    largest delay in steps of a copy drawn now).
    """
    R, K = fb.shape[1], fb.shape[2]
    any_delay, any_dup, any_stale = flags[0], flags[1], flags[2]
    slow = any_delay or any_dup
    best = np.full((R, K) if slow else (1, 1), -1, dtype=np.int64)  # without delays a copy is usable at its step
    arrived = np.zeros(R, dtype=np.int64)
    n_pend, n_kept, n_ev, max_steps = 0, 0, 0, 0
    end = k0 + K
    for i in range(pend.shape[1]):  # copies drawn before this chunk
        r, a, m = pend[0, i], pend[1, i], pend[2, i]
        if a < end:
            best[r, a - k0] = max(best[r, a - k0], m)
            arrived[r] += 1
        else:
            new_pend[0, n_pend], new_pend[1, n_pend], new_pend[2, n_pend] = r, a, m
            n_pend += 1
    for r in range(R):
        h, st = held0[r], was_stale[r]
        used = 0
        dsum = 0.0
        dm = dmax[r]
        # The row's counts in integers here, added to cnt once: the same sums as step by step.
        n_off, n_lost, n_copies0, n_copies1, n_rise, n_stale, n_kept_r = 0, 0, 0, 0, 0, 0, 0
        for c in range(K):
            m = k0 + c
            offered, lost = fb[0, r, c], fb[1, r, c]
            n_off += offered
            n_lost += lost
            b = -1
            for copy in range(2):
                has = (offered and not lost) if copy == 0 else fb[2, r, c]
                a = fi[copy, r, c]
                if not has or a >= n_steps:
                    continue
                if copy == 0:  # delivered, duplicated
                    n_copies0 += 1
                else:
                    n_copies1 += 1
                if any_delay:
                    d = ff[copy, r, c]
                    dsum += np.rint(d * 1e9)
                    dm = max(dm, d)
                    kept_r[n_kept], kept_d[n_kept] = r, d
                    n_kept += 1
                else:
                    n_kept_r += 1
                if slow:
                    max_steps = max(max_steps, a - m)
                    if a < end:
                        best[r, a - k0] = max(best[r, a - k0], m)
                        arrived[r] += 1
                    else:
                        new_pend[0, n_pend], new_pend[1, n_pend], new_pend[2, n_pend] = r, a, m
                        n_pend += 1
                else:  # usable at its own step, the newest there
                    b = m
            if slow:
                b = best[r, c]
            if reorder[r]:
                if b >= 0:
                    h = b
                    used += 1
            else:
                if b > h:
                    used += 1
                    h = b
            held[r, c] = h
            act = h >= 0
            if any_stale:
                stale = act and m - h > stale_steps[r]
                act = act and not stale
                if stale != st:
                    ev[0, n_ev], ev[1, n_ev], ev[2, n_ev] = r, c, stale
                    n_ev += 1
                    n_rise += stale  # stale_intervals: the rises
                n_stale += stale
                st = stale
            active[r, c] = act
        cnt[0, r] += n_off
        cnt[1, r] += n_lost
        cnt[2, r] += n_copies0
        cnt[3, r] += n_copies1
        if slow:
            cnt[4, r] += arrived[r] - used
        cnt[5, r] += n_rise
        cnt[6, r] += n_stale
        cnt[7, r] += np.int64(dsum)
        dmax[r] = dm
        kept_n[r] += n_kept_r
        if K:
            held0[r], was_stale[r] = h, st
    return n_pend, n_kept, n_ev, max_steps


KERNELS = (_mix, _stream, _unit, _radius, _angle, _delay_steps, _uniform_delay, _pareto_delay, _delay_loop,
           fates_loop, noise_streams, noise_loop, schedule_loop)  # fmt: skip
"""What :func:`bind` clones, callees first."""


def bind(wrap: Callable[[Callable[..., Any]], Any] | None = None) -> dict[str, Any]:
    """Every function of :data:`KERNELS` cloned against new globals, each clone calling the others' clones.

    ``wrap`` (``numba.njit`` in the engine) is applied to each clone; this module
    never imports numba, so an agent process never loads it.
    """
    env = dict(globals())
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
    return (tab.key, tab.period, tab.offset, tab.every, loss, flags, *delay_rows(tab), tab.duplicate.astype(float))


# --------------------------------------------------------------------------- the schedule
def delay_bins(d: NDArray) -> NDArray:
    """Bin of each delay (seconds) of :func:`delay_histogram`: 0 for exactly 0, then log bins from 1 us."""
    d = np.asarray(d, dtype=float).ravel()
    idx = np.zeros(d.shape, dtype=np.int64)
    pos = d > 0
    lg = np.floor((np.log10(np.maximum(d[pos], _HIST_LO)) - math.log10(_HIST_LO)) * _HIST_PER_DECADE).astype(np.int64)
    idx[pos] = 1 + np.clip(lg, 0, HIST_BINS - 2)
    return idx


def delay_histogram(d: NDArray) -> NDArray:
    """Counts of delays (seconds) in :data:`HIST_BINS` bins: an exact 0 bin, then log bins from 1 us."""
    return np.bincount(delay_bins(d), minlength=HIST_BINS)


def histogram_quantile(hist: NDArray, q: float) -> float | None:
    """Quantile ``q`` of a :func:`delay_histogram` (the upper edge of the bin that holds it); None if empty."""
    total = int(hist.sum())
    if total == 0:
        return None
    b = int(np.searchsorted(np.cumsum(hist), q * total, side="left"))
    if b == 0:
        return 0.0
    return _HIST_LO * 10 ** (b / _HIST_PER_DECADE)


def _add_bins(hist: NDArray, rows: NDArray, bins: NDArray) -> None:
    """``hist[rows[i], bins[i]] += 1`` for every i (``np.add.at`` on two indices is an order of magnitude slower)."""
    flat = rows * hist.shape[1] + bins
    h = hist.reshape(-1)  # a view: the counts are C-contiguous
    if h.size <= 4 * flat.size:  # few rows (the paper's links): one dense count
        h += np.bincount(flat, minlength=h.size).astype(h.dtype)
    else:  # many rows: only the bins hit, a dense (R, bins) count would cost R x bins per chunk
        hit, n = np.unique(flat, return_counts=True)
        h[hit] += n.astype(h.dtype)


@dataclass
class LinkCounts:
    """What happened on each row so far (arrays of shape (R,), delay histogram (R, bins)).

    ``delay_sum_ns`` is an integer sum of the delays rounded to nanoseconds, so it does
    not depend on the order of the additions (the engine and an agent add in different
    chunks); ``delay_max`` is in seconds.
    """

    offered: NDArray
    lost: NDArray
    delivered: NDArray
    duplicated: NDArray
    discarded_old: NDArray
    stale_intervals: NDArray
    stale_steps: NDArray
    delay_sum_ns: NDArray
    delay_max: NDArray
    delay_hist: NDArray

    @classmethod
    def zeros(cls, n: int) -> LinkCounts:
        """All zero, for ``n`` rows."""
        z = np.zeros(n, dtype=np.int64)
        return cls(
            z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy(),
            np.zeros(n), np.zeros((n, HIST_BINS), dtype=np.int32),
        )  # fmt: skip

    FIELDS = (
        "offered",
        "lost",
        "delivered",
        "duplicated",
        "discarded_old",
        "stale_intervals",
        "stale_steps",
        "delay_sum_ns",
        "delay_max",
        "delay_hist",
    )

    def as_arrays(self, prefix: str = "link_") -> dict[str, NDArray]:
        """The counts as named arrays (for an agent's ``.npz`` file)."""
        return {prefix + f: getattr(self, f) for f in self.FIELDS}

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray], prefix: str = "link_") -> LinkCounts:
        """Counts read back from :meth:`as_arrays`."""
        return cls(**{f: np.asarray(arrays[prefix + f]) for f in cls.FIELDS})

    def rows(self, sel: NDArray) -> LinkCounts:
        """The counts of the rows ``sel`` (an index or mask array)."""
        return LinkCounts(**{f: getattr(self, f)[sel] for f in self.FIELDS})


@dataclass
class ScheduleChunk:
    """The schedule of steps ``k0 .. k0 + K - 1`` on every row.

    Attributes
    ----------
    k0 : int
    held : ndarray of int64, shape (R, K)
        Message step held at each step (-1: nothing held yet).
    active : ndarray of bool, shape (R, K)
        Whether the held message enters the receiver's sums (held and not stale).
    """

    k0: int
    held: NDArray
    active: NDArray

    def changes(self, prev_held: NDArray) -> tuple[NDArray, NDArray]:
        """(step offset, row) of every change of the held message, sorted by step, then row.

        ``prev_held`` is the held message before ``k0``.
        """
        h = self.held
        chg = np.empty(h.shape, dtype=bool)
        chg[:, 0] = h[:, 0] != prev_held
        chg[:, 1:] = h[:, 1:] != h[:, :-1]
        c, r = np.nonzero(chg.T)
        return c, r


class Schedule:
    """What every receiver holds at each step, chunk by chunk; counts what happened.

    The engine advances one over all links of a batch, an agent one over its own
    incoming links; both get the same held messages and the same counts for a
    link, whatever their chunk lengths (every draw is indexed by message step).

    Parameters
    ----------
    tab : LinkTable
    dt : float
    n_steps : int
        Steps of the run: arrivals at or after it are never delivered.
    fates : callable, optional
        What draws the messages' fates, as :func:`message_fates` (the default) is
        called; the engine passes its compiled :func:`fates_loop`, the same draws.
    log_groups : ndarray of int, shape (R,), optional
        Each row's group (the engine's: its variant): the stale log keeps the first
        :data:`STALE_LOG_MAX` intervals of each group, as each group's schedule alone
        would. None: one group.
    """

    def __init__(
        self,
        tab: LinkTable,
        dt: float,
        n_steps: int,
        fates: Callable[..., Fates] | None = None,
        log_groups: NDArray | None = None,
    ) -> None:
        self.tab = tab
        self._fates = fates or message_fates
        self.dt = float(dt)
        self.n_steps = int(n_steps)
        self.k = 0
        R = tab.n
        self.held = np.full(R, -1, dtype=np.int64)
        self.was_stale = np.zeros(R, dtype=bool)
        # Stale intervals as (row, first stale step, first fresh step or -1 while open), the first STALE_LOG_MAX.
        self.stale_log: list[list[int]] = []
        self._open: dict[int, int] = {}
        self._log_groups = None if log_groups is None else np.asarray(log_groups, dtype=np.int64).tolist()
        self._logged: dict[int, int] = {}  # intervals logged per group (with groups)
        self.bad = np.zeros(R, dtype=bool)
        self.counts = LinkCounts.zeros(R)
        # Copies in flight: row, usable-from step, message step.
        self._pend_r = np.zeros(0, dtype=np.int64)
        self._pend_a = np.zeros(0, dtype=np.int64)
        self._pend_m = np.zeros(0, dtype=np.int64)
        self._any_dup = bool((tab.duplicate > 0).any())
        self._any_delay = bool(tab.delay_groups)
        self._any_stale = bool(np.isfinite(tab.stale_steps).any())
        self._arrived = np.zeros(R, dtype=np.int64)
        self.last_max_delay_steps = 0

    def advance(self, K: int) -> ScheduleChunk:
        """The schedule of the next ``K`` steps (from ``self.k``), and the counts updated by it."""
        t, cnt = self.tab, self.counts
        R, k0 = t.n, self.k
        K = max(0, min(K, self.n_steps - k0))
        m = np.arange(k0, k0 + K, dtype=np.int64)
        fates = self._fates(t, k0, K, self.dt, self.bad)
        self.bad = fates.bad
        offered, lost = fates.offered, fates.lost
        sent = offered & ~lost
        cnt.offered += offered.sum(axis=1)
        cnt.lost += lost.sum(axis=1)
        if self._any_delay or self._any_dup:
            best = self._arrivals(fates, m, k0, K)
        else:
            # Every copy is usable at its own step and is the newest there: nothing pends or is discarded.
            n_sent = sent.sum(axis=1)
            cnt.delivered += n_sent
            cnt.delay_hist[:, 0] += n_sent
            self.last_max_delay_steps = 0
            best = np.where(sent, m[None, :], -1)
        slot_has = best >= 0
        held = np.empty((R, K), dtype=np.int64)
        used = np.zeros(R, dtype=np.int64)
        ro = t.reorder
        if (~ro).any():
            nr = ~ro if ro.any() else slice(None)
            h = np.maximum.accumulate(np.concatenate([self.held[nr, None], best[nr]], axis=1), axis=1)
            held[nr] = h[:, 1:]
            used[nr] = (best[nr] > h[:, :-1]).sum(axis=1)
        if ro.any():
            cols = np.maximum.accumulate(np.where(slot_has[ro], np.arange(K), -1), axis=1)
            fill = np.take_along_axis(best[ro], np.maximum(cols, 0), axis=1)
            held[ro] = np.where(cols >= 0, fill, self.held[ro, None])
            used[ro] = slot_has[ro].sum(axis=1)
        cnt.discarded_old += self._arrived - used if self._any_delay or self._any_dup else 0
        # Freshness.
        has = held >= 0
        if self._any_stale:
            active = has & ((m[None, :] - held) <= t.stale_steps[:, None])
            stale = has & ~active
            prev = np.concatenate([self.was_stale[:, None], stale], axis=1)
            rise = prev[:, 1:] & ~prev[:, :-1]
            cnt.stale_intervals += rise.sum(axis=1)
            fall = ~prev[:, 1:] & prev[:, :-1]
            if rise.any() or fall.any():
                self._log_intervals(rise, fall, k0)
            cnt.stale_steps += stale.sum(axis=1)
            if K:
                self.was_stale = stale[:, -1].copy()
        else:
            active = has
        if K:
            self.held = held[:, -1].copy()
        self.k = k0 + K
        return ScheduleChunk(k0, held, active)

    def _arrivals(self, fates: Fates, m: NDArray, k0: int, K: int) -> NDArray:
        """The newest copy usable at each step of this chunk, from the messages' fates.

        Counts the copies delivered within the run and their delays; copies usable after
        this chunk pend. Returns ``best`` (R, K): the largest message step of the copies
        that become usable at each step (-1: none); ``self._arrived`` their number per row.
        """
        cnt, R = self.counts, self.tab.n
        sent = fates.offered & ~fates.lost
        # Per copy (original, duplicate): what counts, as (R, K) matrices; the counts are sums along
        # the steps, which do not depend on how the run is chunked.
        copies = [(sent, fates.delay, fates.usable), (fates.duplicate, fates.dup_delay, fates.dup_usable)]
        ev_r, ev_a, ev_m, ev_s = [], [], [], []
        for n, (mask, d, a) in enumerate(copies):
            keep_m = mask & (a < self.n_steps)
            n_kept = keep_m.sum(axis=1)
            if n == 0:
                cnt.delivered += n_kept
            else:
                cnt.duplicated += n_kept
            rr, cc = np.nonzero(keep_m)
            if self._any_delay:
                # Whole nanoseconds add exactly in float64 (below 2^53 ns per row and chunk), in any order.
                cnt.delay_sum_ns += np.where(keep_m, np.rint(d * 1e9), 0.0).sum(axis=1).astype(np.int64)
                np.maximum(cnt.delay_max, np.where(keep_m, d, 0.0).max(axis=1, initial=0.0), out=cnt.delay_max)
                _add_bins(cnt.delay_hist, rr, delay_bins(d[rr, cc]))
            else:
                cnt.delay_hist[:, 0] += n_kept
            ev_r.append(rr)
            ev_a.append(a[rr, cc])
            ev_m.append(m[cc])
            ev_s.append(a[rr, cc] - m[cc])
        er_in, ea_in, em_in, steps_in = (np.concatenate(v) for v in (ev_r, ev_a, ev_m, ev_s))
        # The sender's state of step m must be kept this long for a copy drawn now to be read on arrival.
        self.last_max_delay_steps = int(steps_in.max()) if len(steps_in) else 0
        ar = np.concatenate([self._pend_r, er_in])
        aa = np.concatenate([self._pend_a, ea_in])
        am = np.concatenate([self._pend_m, em_in])
        now = aa < k0 + K
        self._pend_r, self._pend_a, self._pend_m = ar[~now], aa[~now], am[~now]
        ar, aa, am = ar[now], aa[now], am[now]
        best = np.full(R * K, -1, dtype=np.int64)
        np.maximum.at(best, ar * K + (aa - k0), am)
        self._arrived = np.bincount(ar, minlength=R)
        return best.reshape(R, K)

    def _log_intervals(self, rise: NDArray, fall: NDArray, k0: int) -> None:
        """Record where stale intervals open and close (rises and falls of shape (R, K)), in step order."""
        rr, cc = np.nonzero(rise | fall)
        order = np.lexsort((rr, cc))
        groups, logged = self._log_groups, self._logged
        for r, c in zip(rr[order].tolist(), cc[order].tolist(), strict=True):
            if rise[r, c]:
                g = 0 if groups is None else groups[r]
                if (len(self.stale_log) if groups is None else logged.get(g, 0)) < STALE_LOG_MAX:
                    logged[g] = logged.get(g, 0) + 1
                    self._open[r] = len(self.stale_log)
                    self.stale_log.append([r, k0 + c, -1])
            elif r in self._open:
                self.stale_log[self._open.pop(r)][2] = k0 + c

    def stale_log_array(self) -> NDArray:
        """The logged stale intervals, shape (n, 3): row, first stale step, first fresh step (-1: still stale)."""
        return np.array(self.stale_log, dtype=np.int64).reshape(-1, 3)

    def max_delay_steps(self) -> int:
        """Largest ``usable-from - message step`` of any copy still in flight (0 if none)."""
        if not len(self._pend_a):
            return 0
        return int((self._pend_a - self._pend_m).max())

    def in_flight(self) -> NDArray:
        """Copies in flight per row (originals and duplicates not yet usable)."""
        return np.bincount(self._pend_r, minlength=self.tab.n)


class LoopSchedule(Schedule):
    """A :class:`Schedule` advanced by the loops of :func:`bind` (compiled by the engine): the same schedule and counts.

    Parameters
    ----------
    tab : LinkTable
    dt : float
    n_steps : int
    loops : dict
        :func:`bind`'s result (``numba.njit``-wrapped in the engine).
    log_groups : ndarray of int, shape (R,), optional
        As :class:`Schedule`'s.
    """

    def __init__(
        self, tab: LinkTable, dt: float, n_steps: int, loops: dict[str, Any], log_groups: NDArray | None = None
    ) -> None:
        super().__init__(tab, dt, n_steps, log_groups=log_groups)
        self._loops = loops
        self._cols = loop_columns(tab)
        self._flags = np.array([self._any_delay, self._any_dup, self._any_stale])
        self._pend = np.zeros((3, 0), dtype=np.int64)
        self._dmax = self.counts.delay_max
        self._ints = np.zeros((8, tab.n), dtype=np.int64)
        code, par = self._cols[6], self._cols[7]
        # Constant delays (or none) only: a row's every copy falls in one histogram bin, judged once here.
        self._const_bins = delay_bins(np.where(code == 0, par[:, 0], 0.0)) if bool((code <= 0).all()) else None

    def advance(self, K: int) -> ScheduleChunk:
        """The schedule of the next ``K`` steps, as :meth:`Schedule.advance` gives it."""
        t, cnt = self.tab, self.counts
        R, k0 = t.n, self.k
        K = max(0, min(K, self.n_steps - k0))
        fb, ff, fi = np.empty((3, R, K), dtype=bool), np.empty((2, R, K)), np.empty((2, R, K), dtype=np.int64)
        self._loops["fates_loop"](*self._cols, k0, self.dt, self.bad, fb, ff, fi)
        n_new = 2 * R * K if self._any_delay or self._any_dup else 0
        held, active = np.empty((R, K), dtype=np.int64), np.empty((R, K), dtype=bool)
        new_pend = np.empty((3, self._pend.shape[1] + n_new), dtype=np.int64)
        n_kept_max = n_new if self._any_delay else 0
        kept_r, kept_d = np.empty(n_kept_max, dtype=np.int64), np.empty(n_kept_max)
        kept_n = np.zeros(R, dtype=np.int64)
        ev = np.empty((3, R * K if self._any_stale else 0), dtype=np.int64)
        ints = self._ints
        ints[:] = 0
        n_pend, n_kept, n_ev, max_steps = self._loops["schedule_loop"](
            k0, self.n_steps, fb, ff, fi, t.reorder, t.stale_steps, self._flags, self.held, self.was_stale,
            self._pend, ints, cnt.delay_max, held, active, new_pend, kept_r, kept_d, kept_n, ev,
        )  # fmt: skip
        for n, name in enumerate(LinkCounts.FIELDS[:8]):
            getattr(cnt, name)[:] += ints[n]
        if self._any_delay and self._const_bins is not None:
            cnt.delay_hist[np.arange(R), self._const_bins] += np.bincount(kept_r[:n_kept], minlength=R).astype(
                cnt.delay_hist.dtype
            )
        elif self._any_delay:
            _add_bins(cnt.delay_hist, kept_r[:n_kept], delay_bins(kept_d[:n_kept]))
        else:
            cnt.delay_hist[:, 0] += kept_n.astype(cnt.delay_hist.dtype)
        self._pend = new_pend[:, :n_pend]
        self._pend_r, self._pend_a, self._pend_m = self._pend
        self.last_max_delay_steps = int(max_steps)
        if n_ev:
            rise, fall = np.zeros((R, K), dtype=bool), np.zeros((R, K), dtype=bool)
            r_, c_, up = ev[0, :n_ev], ev[1, :n_ev], ev[2, :n_ev].astype(bool)
            rise[r_[up], c_[up]] = True
            fall[r_[~up], c_[~up]] = True
            self._log_intervals(rise, fall, k0)
        self.k = k0 + K
        return ScheduleChunk(k0, held, active)


__all__ = [
    "CHANNELS",
    "DELAY_KINDS",
    "IDEAL",
    "LOSS_KINDS",
    "ChannelModel",
    "Delay",
    "Fates",
    "Link",
    "LinkCounts",
    "LinkTable",
    "LoopSchedule",
    "Loss",
    "Schedule",
    "ScheduleChunk",
    "draw_delays",
    "bind",
    "delay_rows",
    "draw_noise",
    "fates_from_loop",
    "fates_loop",
    "gilbert_elliott_states",
    "link_keys",
    "link_table",
    "loop_columns",
    "message_fates",
    "noise_loop",
    "noise_streams",
    "schedule_loop",
    "offered_steps",
    "uniforms",
]
