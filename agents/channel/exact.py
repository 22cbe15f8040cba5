"""The elementary functions the channel's draws need, from operations IEEE 754 rounds exactly.

``log``, ``exp`` and the standard normal quantile written out with ``+ - * /``,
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
on [-50, 50], :func:`normal_quantile_scalar` is Wichura's AS 241 (PPND16, about
1e-16 relative) on top of that ``log``.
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
    """``exp(x)`` for finite ``x``: ``x = k ln 2 + r``, ``2^k exp(r)`` (inf above about 709.8, 0 far below)."""
    k = math.floor(x * INV_LN2 + 0.5)
    r = (x - k * LN2_HI) - k * LN2_LO
    return math.ldexp(exp_series(r), max(min(k, 2000), -2000))


def exp_array(x: NDArray) -> NDArray:
    """:func:`exp_scalar` on an array, elementwise, the same operations."""
    k = np.floor(np.asarray(x, dtype=np.float64) * INV_LN2 + 0.5)
    r = (x - k * LN2_HI) - k * LN2_LO
    return np.ldexp(exp_series(r), np.clip(k, -2000, 2000).astype(np.int64))


# Wichura (1988), Algorithm AS 241, PPND16: the central region |p - 1/2| <= 0.425, then two tail regions.
def normal_central(q: NDArray) -> NDArray:
    """AS 241's standard normal quantile at ``p = 1/2 + q`` for ``|q| <= 0.425``."""
    r = 0.180625 - q * q
    num = (
        ((((((2.5090809287301226727e3 * r + 3.3430575583588128105e4) * r + 6.7265770927008700853e4) * r
             + 4.5921953931549871457e4) * r + 1.3731693765509461125e4) * r + 1.9715909503065514427e3) * r
         + 1.3314166789178437745e2) * r + 3.3871328727963666080e0
    ) * q  # fmt: skip
    den = (
        ((((((5.2264952788528545610e3 * r + 2.8729085735721942674e4) * r + 3.9307895800092710610e4) * r
             + 2.1213794301586595867e4) * r + 5.3941960214247511077e3) * r + 6.8718700749205790830e2) * r
         + 4.2313330701600911252e1) * r + 1.0
    )  # fmt: skip
    return num / den


def normal_tail_near(r: NDArray) -> NDArray:
    """AS 241's upper-tail quantile from ``r = sqrt(-log(min(p, 1 - p)))`` for ``1.6 <= r <= 5``."""
    a = r - 1.6
    num = (
        ((((((7.74545014278341407640e-4 * a + 2.27238449892691845833e-2) * a + 2.41780725177450611770e-1) * a
             + 1.27045825245236838258e0) * a + 3.64784832476320460504e0) * a + 5.76949722146069140550e0) * a
         + 4.63033784615654529590e0) * a + 1.42343711074968357734e0
    )  # fmt: skip
    den = (
        ((((((1.05075007164441684324e-9 * a + 5.47593808499534494600e-4) * a + 1.51986665636164571966e-2) * a
             + 1.48103976427480074590e-1) * a + 6.89767334985100004550e-1) * a + 1.67638483018380384940e0) * a
         + 2.05319162663775882187e0) * a + 1.0
    )  # fmt: skip
    return num / den


def normal_tail_far(r: NDArray) -> NDArray:
    """AS 241's upper-tail quantile for ``r > 5`` (p below about 1.4e-11)."""
    b = r - 5.0
    num = (
        ((((((2.01033439929228813265e-7 * b + 2.71155556874348757815e-5) * b + 1.24266094738807843860e-3) * b
             + 2.65321895265761230930e-2) * b + 2.96560571828504891230e-1) * b + 1.78482653991729133580e0) * b
         + 5.46378491116411436990e0) * b + 6.65790464350110377720e0
    )  # fmt: skip
    den = (
        ((((((2.04426310338993978564e-15 * b + 1.42151175831644588870e-7) * b + 1.84631831751005468180e-5) * b
             + 7.86869131145613259100e-4) * b + 1.48753612908506148525e-2) * b + 1.36929880922735805310e-1) * b
         + 5.99832206555887937690e-1) * b + 1.0
    )  # fmt: skip
    return num / den


def normal_quantile_scalar(p: float) -> float:
    """The standard normal quantile of ``p`` in (0, 1) (AS 241), from exact operations and :func:`log_scalar`."""
    q = p - 0.5
    if abs(q) <= 0.425:
        return normal_central(q)
    r = math.sqrt(-log_scalar(p if q < 0.0 else 1.0 - p))
    z = normal_tail_near(r) if r <= 5.0 else normal_tail_far(r)
    return -z if q < 0.0 else z


def normal_quantile_array(p: NDArray) -> NDArray:
    """:func:`normal_quantile_scalar` on an array, elementwise, the same operations."""
    p = np.asarray(p, dtype=np.float64)
    q = p - 0.5
    out = np.empty(p.shape)
    mid = np.abs(q) <= 0.425
    out[mid] = normal_central(q[mid])
    tail = ~mid
    if tail.any():
        pt, qt = p[tail], q[tail]
        r = np.sqrt(-log_array(np.where(qt < 0.0, pt, 1.0 - pt)))
        z = np.where(r <= 5.0, normal_tail_near(r), normal_tail_far(r))
        out[tail] = np.where(qt < 0.0, -z, z)
    return out
