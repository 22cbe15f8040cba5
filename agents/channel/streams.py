"""The channel's counter-based randomness: SplitMix64 streams per link and purpose, a uniform per message step.

Every draw for link (channel, j, i), purpose and message is SplitMix64's output
at a counter for a key hashed from ``(seed, channel, j, i, purpose)``, so any
subset of the draws, in any order and chunking, has the same values. The counter
is the message's ordinal on its link (0 for the sender's first message the link
carries, then 1, 2, ...), not its step: a run at dt / 2 whose link carries the
same messages per second draws the same realization.
:func:`mix`, :func:`stream` and :func:`unit` work on numpy ``uint64`` arrays and,
compiled by the engine (:func:`agents.channel.loops.bind`), on scalars.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

STREAM_VERSION = 2
"""What a draw is keyed by and how it is made; recorded in every summary and sweep row (1: by step, Box-Muller)."""
# Draw purposes: each has its own stream per link. A truncated-normal delay tries up to
# MAX_TRIES pairs of candidates (one uniform each) before falling back to 0.
P_LOSS, P_STATE, P_DUP = 0, 1, 2
P_DELAY = 8  # + 2 * try (+1): the original copy's delay draws
P_DUP_DELAY = 48  # the duplicate copy's delay draws
P_NOISE = 96  # + component
MAX_TRIES = 16

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11, _S12 = (np.uint64(s) for s in (30, 27, 31, 11, 12))
_TWO_M53 = 2.0**-53
_ONE = np.uint64(1)
_TWO = np.uint64(2)


def mix(z: NDArray) -> NDArray:
    """SplitMix64's output function on uint64 (arrays or, compiled, scalars; wrapping arithmetic, meant to overflow)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def stream(key: NDArray, purpose1: NDArray) -> NDArray:
    """The stream of draws ``(key, purpose)`` of a link, ``purpose1 = purpose + 1`` as uint64."""
    return mix(key ^ mix(purpose1 * _GAMMA))


def word(stream: NDArray, m: NDArray) -> NDArray:
    """SplitMix64's 64-bit word at counter ``m`` (uint64) of a stream."""
    return mix(stream + (m + _ONE) * _GAMMA)


def unit_of(h: NDArray) -> NDArray:
    """The uniform in [0, 1) of a word: its top 53 bits, exact in float64."""
    return (h >> _S11) * _TWO_M53


def open_unit_of(h: NDArray) -> NDArray:
    """The uniform in (0, 1) of a word: ``(2 k + 1) 2^-53`` for its top 52 bits k, exact in float64.

    Never 0 or 1, so its log and its complement's are finite; ``1 - u`` is exact too.
    """
    return ((h >> _S12) * _TWO + _ONE) * _TWO_M53


def unit(stream: NDArray, m: NDArray) -> NDArray:
    """The uniform in [0, 1) at counter ``m`` (uint64) of a stream (:func:`unit_of` of its word)."""
    return unit_of(word(stream, m))


def unit_open(stream: NDArray, m: NDArray) -> NDArray:
    """The uniform in (0, 1) at counter ``m`` of a stream (:func:`open_unit_of` of its word)."""
    return open_unit_of(word(stream, m))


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
            h = mix(h ^ mix(_zigzag(part) + _GAMMA))
    return h


def purpose_stream(key: NDArray, purpose: int) -> NDArray:
    """The streams ``(key, purpose)`` of links ``key`` (uint64 arrays): what every draw of that purpose reads."""
    with np.errstate(over="ignore"):
        return stream(np.asarray(key, dtype=np.uint64), np.asarray(purpose + 1, dtype=np.uint64))


def uniforms(key: NDArray, purpose: int, m: NDArray) -> NDArray:
    """Uniform draws in [0, 1): SplitMix64 at counter ``m`` of stream ``(key, purpose)``.

    Parameters
    ----------
    key : ndarray of uint64
        Link keys (:func:`link_keys`), broadcast against ``m``.
    purpose : int
    m : ndarray of int
        Counters (message ordinals), >= 0.
    """
    with np.errstate(over="ignore"):
        return np.asarray(unit(purpose_stream(key, purpose), np.asarray(m, dtype=np.uint64)), dtype=np.float64)


def open_uniforms(key: NDArray, purpose: int, m: NDArray) -> NDArray:
    """Uniform draws in (0, 1) (:func:`unit_open`) at counters ``m`` of stream ``(key, purpose)``."""
    with np.errstate(over="ignore"):
        return np.asarray(unit_open(purpose_stream(key, purpose), np.asarray(m, dtype=np.uint64)), dtype=np.float64)


def ordinals(first: NDArray, spacing: NDArray, m: NDArray) -> NDArray:
    """The ordinal on its link of the message of step ``m``: ``(m - first) // spacing`` (0 before the first).

    ``first`` and ``spacing`` (:class:`~agents.channel.table.LinkTable`) broadcast against ``m``; a step
    at which the link carries no message gets an ordinal no draw of it reads.
    """
    m = np.asarray(m, dtype=np.int64)
    return (np.maximum(m - first, 0) // spacing).astype(np.uint64)
