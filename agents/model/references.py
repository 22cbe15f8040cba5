"""Private reference signals r_i(t) with exact velocity and acceleration.

Every reference the project offers is one closed form,

    r(t) = offset + slope * t + sum_k amplitude_k * sin(omega_k * t + phase_k),

so a constant, a sinusoid per component, a sum of sinusoids and a ramp are all
the same arrays with some entries zero. That lets one vectorised function
evaluate a whole bank of references (agents x batch variants x time samples)
and lets one agent evaluate its own, with the same arithmetic.

The module does no I/O and imports nothing of the project.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

KINDS = ("constant", "sinusoid", "sum-of-sinusoids", "ramp")


@dataclass(frozen=True)
class Reference:
    """One agent's reference, in the closed form of the module docstring.

    Parameters
    ----------
    kind : str
        One of ``KINDS``; descriptive only, the arrays define the signal.
    offset : tuple of float, length p
    slope : tuple of float, length p
        Non-zero only for a ramp, which breaks the paper's Assumption 2 on purpose.
    amplitude, omega, phase : tuple of tuple of float, shape (K, p)
        One row per sinusoidal term; K may be 0.
    """

    kind: str
    offset: tuple[float, ...]
    slope: tuple[float, ...]
    amplitude: tuple[tuple[float, ...], ...] = ()
    omega: tuple[tuple[float, ...], ...] = ()
    phase: tuple[tuple[float, ...], ...] = ()

    @property
    def dim(self) -> int:
        """Dimension p of the signal."""
        return len(self.offset)

    @property
    def n_terms(self) -> int:
        """Number K of sinusoidal terms."""
        return len(self.amplitude)

    @property
    def bounded(self) -> bool:
        """Whether r and its velocity are bounded (Assumption 2): no ramp."""
        return not any(self.slope)

    def evaluate(self, t: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Return ``(r, vr, ar)`` at time(s) ``t``.

        Parameters
        ----------
        t : float or array_like, shape (T,)

        Returns
        -------
        r, vr, ar : ndarray, shape (p,) or (T, p)
        """
        return evaluate_bank(bank_of([self]), t, squeeze=True)


def constant(value: ArrayLike) -> Reference:
    """Return the constant reference ``r(t) = value``."""
    v = _vec(value)
    return Reference("constant", v, tuple(0.0 for _ in v))


def sinusoid(
    amplitude: ArrayLike,
    omega: ArrayLike,
    phase: ArrayLike | None = None,
    offset: ArrayLike | None = None,
) -> Reference:
    """Return ``offset + amplitude * sin(omega t + phase)``, componentwise."""
    a = _vec(amplitude)
    p = len(a)
    w = _vec(omega, p)
    ph = _vec(phase if phase is not None else np.zeros(p), p)
    off = _vec(offset if offset is not None else np.zeros(p), p)
    return Reference("sinusoid", off, tuple(0.0 for _ in a), (a,), (w,), (ph,))


def sum_of_sinusoids(terms: list[dict], offset: ArrayLike | None = None) -> Reference:
    """Return ``offset + sum_k a_k sin(w_k t + phi_k)``.

    Parameters
    ----------
    terms : list of dict
        Each with ``amplitude``, ``omega`` and optionally ``phase`` (length-p lists).
    offset : array_like, shape (p,), optional
    """
    if not terms:
        raise ValueError("sum-of-sinusoids needs at least one term")
    amps, oms, phs = [], [], []
    p = len(_vec(terms[0]["amplitude"]))
    for term in terms:
        amps.append(_vec(term["amplitude"], p))
        oms.append(_vec(term["omega"], p))
        phs.append(_vec(term.get("phase", np.zeros(p)), p))
    off = _vec(offset if offset is not None else np.zeros(p), p)
    return Reference("sum-of-sinusoids", off, tuple(0.0 for _ in off), tuple(amps), tuple(oms), tuple(phs))


def ramp(slope: ArrayLike, offset: ArrayLike | None = None) -> Reference:
    """Return ``offset + slope * t``; unbounded, so it violates Assumption 2."""
    s = _vec(slope)
    off = _vec(offset if offset is not None else np.zeros(len(s)), len(s))
    return Reference("ramp", off, s)


@dataclass(frozen=True)
class ReferenceBank:
    """Many references stacked for vectorised evaluation.

    Attributes
    ----------
    offset, slope : ndarray, shape (*S, p)
    amplitude, omega, phase : ndarray, shape (K, *S, p)
        Terms beyond an agent's own count are zero-amplitude padding.
    """

    offset: NDArray
    slope: NDArray
    amplitude: NDArray
    omega: NDArray
    phase: NDArray

    def __post_init__(self) -> None:
        """Cache ``a w`` and ``a w w`` (the velocity and acceleration amplitudes) and which parts are zero."""
        aw = self.amplitude * self.omega
        object.__setattr__(self, "_aw", aw)
        object.__setattr__(self, "_aww", aw * self.omega)
        object.__setattr__(self, "_has_offset", bool(self.offset.any()))
        object.__setattr__(self, "_has_slope", bool(self.slope.any()))
        object.__setattr__(
            self, "_distinct", [_distinct_pairs(w, ph) for w, ph in zip(self.omega, self.phase, strict=True)]
        )


def bank_of(refs: list[Reference] | list[list[Reference]]) -> ReferenceBank:
    """Stack references, a list (shape (N,)) or a list of lists (shape (B, N)), into a bank."""
    flat: list[Reference]
    if isinstance(refs[0], Reference):
        shape: tuple[int, ...] = (len(refs),)
        flat = list(refs)  # type: ignore[arg-type]
    else:
        shape = (len(refs), len(refs[0]))  # type: ignore[arg-type]
        flat = [r for row in refs for r in row]  # type: ignore[union-attr]
    p = flat[0].dim
    k = max(r.n_terms for r in flat)
    off = np.zeros((len(flat), p))
    slope = np.zeros((len(flat), p))
    amp = np.zeros((k, len(flat), p))
    om = np.zeros((k, len(flat), p))
    ph = np.zeros((k, len(flat), p))
    for n, r in enumerate(flat):
        off[n] = r.offset
        slope[n] = r.slope
        for j in range(r.n_terms):
            amp[j, n] = r.amplitude[j]
            om[j, n] = r.omega[j]
            ph[j, n] = r.phase[j]
    return ReferenceBank(
        off.reshape(*shape, p),
        slope.reshape(*shape, p),
        amp.reshape(k, *shape, p),
        om.reshape(k, *shape, p),
        ph.reshape(k, *shape, p),
    )


def evaluate_bank(bank: ReferenceBank, t: ArrayLike, squeeze: bool = False) -> tuple[NDArray, NDArray, NDArray]:
    """Evaluate every reference of a bank at time(s) ``t``.

    Each sinusoidal term's ``sin`` and ``cos`` are computed once per distinct
    ``(omega, phase)`` pair of the bank and spread to the references that share
    it: in the paper's example, and in most sweeps, many references share their
    frequencies, and the transcendental functions dominate the cost. The values
    are bit for bit those of the direct formula.

    Parameters
    ----------
    bank : ReferenceBank
        Arrays of shape (*S, p) and (K, *S, p).
    t : float or array_like, shape (T,)
    squeeze : bool
        Drop a leading bank axis of length 1 (used for a single reference).

    Returns
    -------
    r, vr, ar : ndarray, shape (*S, p) for scalar t, else (T, *S, p)
    """
    t_arr = np.asarray(t, dtype=float)
    tt = t_arr.reshape(t_arr.shape + (1,) * bank.offset.ndim)
    shape = t_arr.shape + bank.offset.shape
    r = vr = ar = None
    if bank._has_offset or bank._has_slope or len(bank.amplitude) == 0:  # type: ignore[attr-defined]
        r = bank.offset + bank.slope * tt
        vr = np.broadcast_to(bank.slope, shape).copy()
        ar = np.zeros(shape)
    # The zero parts are skipped rather than added: 0 + y == y exactly, so the values do not change.
    terms = zip(bank.amplitude, bank.omega, bank.phase, bank._aw, bank._aww, bank._distinct, strict=True)  # type: ignore[attr-defined]
    for a, w, ph, aw, aww, distinct in terms:
        s, c = _sin_cos(w, ph, t_arr, distinct)
        if r is None:
            r, vr, ar = a * s, aw * c, -(aww * s)
        else:
            r += a * s
            vr += aw * c
            ar -= aww * s
    if squeeze:
        axis = t_arr.ndim
        r, vr, ar = (np.squeeze(z, axis=axis) for z in (r, vr, ar))
    return r, vr, ar


def _distinct_pairs(w: NDArray, ph: NDArray) -> tuple[NDArray, NDArray, NDArray] | None:
    """Distinct ``(omega, phase)`` pairs of one term and where each element takes its pair from.

    None when fewer than half the elements share a pair, where spreading costs more than it saves.
    """
    pairs = np.stack([w.ravel(), ph.ravel()], -1)
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
    if 2 * len(uniq) > len(pairs):
        return None
    return uniq[:, 0].copy(), uniq[:, 1].copy(), inverse.ravel()


def _sin_cos(
    w: NDArray, ph: NDArray, t: NDArray, distinct: tuple[NDArray, NDArray, NDArray] | None
) -> tuple[NDArray, NDArray]:
    """``sin`` and ``cos`` of ``w t + ph``, shape t.shape + w.shape, once per distinct (w, ph) when given."""
    if distinct is None:
        arg = w * t.reshape(t.shape + (1,) * w.ndim) + ph
        return np.sin(arg), np.cos(arg)
    uw, uph, flat = distinct
    arg = uw * t.reshape(t.shape + (1,)) + uph
    out_shape = t.shape + w.shape
    return np.sin(arg).take(flat, axis=-1).reshape(out_shape), np.cos(arg).take(flat, axis=-1).reshape(out_shape)


def _vec(value: ArrayLike, p: int | None = None) -> tuple[float, ...]:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f"expected a list of numbers, got shape {arr.shape}")
    if p is not None and len(arr) != p:
        raise ValueError(f"expected {p} components, got {len(arr)}")
    return tuple(float(v) for v in arr)
