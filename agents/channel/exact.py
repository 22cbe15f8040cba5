"""The elementary functions the channel's draws need, from operations IEEE 754 rounds exactly.

``log`` and ``exp`` written out with ``+ - * /``,
``sqrt``, ``floor`` and the exact scalings ``frexp``/``ldexp`` only, in a fixed
order. numpy's vectorised ``log``/``exp``/``sin`` take CPU-specific SIMD paths
whose last bit differs from the C library's (what numba compiles), so a draw made
with them is not the same number in an agent (numpy) and in the engine (numba),
nor on two CPUs. These are: each function has a scalar form (plain Python, and
what the engine compiles) and an array form (numpy), the same operations in the
same order, and the engine is compiled without fast-math, so no multiply-add is
contracted.

Accuracy, measured against the C library on 2e5 arguments each: :func:`log_scalar`
within 4.5e-16 relative on (0, 1e3], :func:`exp_scalar` within 2.3e-16 relative
on [-50, 50] (tests/test_exact_draws.py checks both).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

# fdlibm's split of ln 2: LN2_HI has trailing zero bits, so k * LN2_HI is exact for |k| < 2^20.
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10
INV_LN2 = 1.44269504088896338700e00
SQRT_HALF = 0.70710678118654752440
# exp's range: above EXP_MAX the result overflows (log of the largest double), below EXP_MIN it is below the
# smallest subnormal; every form returns inf and 0 there, without computing.
EXP_MAX = 709.782712893384
EXP_MIN = -745.1332191019412

# log(m) = 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.1716: 2 s (1 + z/3 + z^2/5 + ...), z = s^2 <= 0.0295;
# twelve terms leave under 1e-19 relative.
_L0, _L1, _L2, _L3, _L4, _L5 = (1.0 / (2 * k + 1) for k in range(6))
_L6, _L7, _L8, _L9, _L10, _L11 = (1.0 / (2 * k + 1) for k in range(6, 12))
# exp(r) = sum r^k / k!, |r| <= ln(2) / 2: fourteen terms leave under 5e-18 relative.
_E0, _E1, _E2, _E3, _E4, _E5, _E6 = (1.0 / math.factorial(k) for k in range(7))
_E7, _E8, _E9, _E10, _E11, _E12, _E13 = (1.0 / math.factorial(k) for k in range(7, 14))


def log_series(s: NDArray) -> NDArray:
    """``2 atanh(s)`` for ``|s| <= 0.1716``, Horner's rule in a fixed order (scalars or arrays)."""
    z = s * s
    p = ((((((_L11 * z + _L10) * z + _L9) * z + _L8) * z + _L7) * z + _L6) * z + _L5) * z + _L4
    return 2.0 * s * ((((p * z + _L3) * z + _L2) * z + _L1) * z + _L0)


def exp_series(r: NDArray) -> NDArray:
    """``exp(r)`` for ``|r| <= ln(2) / 2``, Horner's rule in a fixed order (scalars or arrays)."""
    p = (((((((_E13 * r + _E12) * r + _E11) * r + _E10) * r + _E9) * r + _E8) * r + _E7) * r + _E6) * r + _E5
    return ((((p * r + _E4) * r + _E3) * r + _E2) * r + _E1) * r + _E0


def log_scalar(x: float) -> float:
    """Natural log of a finite ``x > 0``: ``x = m 2^e`` with m in [sqrt(1/2), sqrt(2)), ``e ln 2 + log m``."""
    m, e = math.frexp(x)
    if m < SQRT_HALF:
        m = m + m
        e = e - 1
    f = m - 1.0
    return e * LN2_HI + (log_series(f / (2.0 + f)) + e * LN2_LO)


def log_array(x: NDArray) -> NDArray:
    """:func:`log_scalar` on an array, elementwise, the same operations."""
    m, e = np.frexp(np.asarray(x, dtype=np.float64))
    low = m < SQRT_HALF
    m = np.where(low, m + m, m)
    ef = (e - low).astype(np.float64)
    f = m - 1.0
    return ef * LN2_HI + (log_series(f / (2.0 + f)) + ef * LN2_LO)


def exp_scalar(x: float) -> float:
    """``exp(x)``: ``x = k ln 2 + r``, ``2^k exp(r)``; inf above :data:`EXP_MAX`, 0 below :data:`EXP_MIN`."""
    if x > EXP_MAX:
        return math.inf
    if x < EXP_MIN:
        return 0.0
    k = math.floor(x * INV_LN2 + 0.5)
    r = (x - k * LN2_HI) - k * LN2_LO
    return math.ldexp(exp_series(r), k)


def exp_array(x: NDArray) -> NDArray:
    """:func:`exp_scalar` on an array, elementwise, the same operations."""
    x = np.asarray(x, dtype=np.float64)
    xc = np.clip(x, EXP_MIN, EXP_MAX)  # the out-of-range arguments are replaced below; no overflow on the way
    k = np.floor(xc * INV_LN2 + 0.5)
    r = (xc - k * LN2_HI) - k * LN2_LO
    out = np.ldexp(exp_series(r), k.astype(np.int64))
    return np.where(x > EXP_MAX, np.inf, np.where(x < EXP_MIN, 0.0, out))
