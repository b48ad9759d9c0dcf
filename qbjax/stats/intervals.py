"""Intervals and tests of binomial proportions: a success rate (Wilson, Clopper-Pearson) and the
difference of two paired ones (Newcombe's hybrid score interval, the exact McNemar test)."""

from __future__ import annotations

import math
from fractions import Fraction
from statistics import NormalDist
from typing import Any

import numpy as np


def normal_quantile(confidence: float) -> float:
    return NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes, n, confidence: float = 0.95):
    """Wilson score interval of a binomial proportion (no continuity correction).

    Args:
        successes: number of successes k (an int or an array).
        n: number of trials (same shape, or broadcast).
        confidence: two-sided level.

    Returns:
        ``(low, high)`` (floats, or arrays for array input); NaN where n is 0. At k = 0 the
        lower bound is exactly 0 and at k = n the upper bound exactly 1 (coverage there is
        100 %, not 95 %).

    References:
        E. B. Wilson, "Probable inference, the law of succession, and statistical
        inference", JASA 22 (1927) 209-212; L. D. Brown, T. T. Cai, A. DasGupta, "Interval
        estimation for a binomial proportion", Statist. Sci. 16 (2001) 101-133.

    Example:
        >>> lo, hi = wilson_interval(9, 10)
        >>> round(lo, 4), round(hi, 4)
        (0.5958, 0.9821)
    """
    k = np.asarray(successes, dtype=np.float64)
    m = np.asarray(n, dtype=np.float64)
    z = normal_quantile(confidence)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / m
        denom = 1.0 + z * z / m
        centre = (p + z * z / (2 * m)) / denom
        half = z * np.sqrt(np.maximum(p * (1 - p), 0.0) / m + z * z / (4 * m * m)) / denom
        lo = np.where(m > 0, np.maximum(0.0, centre - half), np.nan)
        hi = np.where(m > 0, np.minimum(1.0, centre + half), np.nan)
    lo = np.where(k <= 0, np.where(m > 0, 0.0, np.nan), lo)
    hi = np.where((k >= m) & (m > 0), 1.0, hi)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def clopper_pearson(successes, n, confidence: float = 0.95):
    """Exact (Clopper-Pearson) interval of a binomial proportion: never under its level.

    Returns:
        ``(low, high)`` (floats, or arrays); NaN where n is 0.

    References:
        C. J. Clopper and E. S. Pearson, Biometrika 26 (1934) 404-413.
    """
    from scipy.special import betaincinv

    k = np.asarray(successes, dtype=np.float64)
    m = np.asarray(n, dtype=np.float64)
    a = (1.0 - confidence) / 2
    with np.errstate(invalid="ignore"):
        lo = np.where(k > 0, betaincinv(np.maximum(k, 1e-300), m - k + 1, a), 0.0)
        hi = np.where(k < m, betaincinv(k + 1, np.maximum(m - k, 1e-300), 1 - a), 1.0)
    lo, hi = np.where(m > 0, lo, np.nan), np.where(m > 0, hi, np.nan)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def newcombe_paired(n11, n10, n01, n00, confidence: float = 0.95):
    """Newcombe's hybrid score interval of a difference of paired proportions.

    The two proportions are ``p_a = (n11 + n10) / n`` and ``p_b = (n11 + n01) / n`` of the
    same n units (``n10``: units only a succeeded on, ``n01``: only b). The interval
    combines the Wilson intervals ``[l_a, u_a]``, ``[l_b, u_b]`` of the two margins with
    their estimated correlation ``phi``::

        lo = d - sqrt((p_a - l_a)^2 - 2 phi (p_a - l_a)(u_b - p_b) + (u_b - p_b)^2)
        hi = d + sqrt((p_b - l_b)^2 - 2 phi (p_b - l_b)(u_a - p_a) + (u_a - p_a)^2)

    with ``phi = C / sqrt(r s t u)`` over the margins r, s, t, u and the continuity-corrected
    cross difference ``C = A - n/2`` if ``A = n11 n00 - n10 n01 > n/2``, 0 if
    ``0 <= A <= n/2``, A if A < 0; phi = 0 when a margin is empty. Unlike a bootstrap, it
    does not collapse to a point when both controllers succeed (or fail) everywhere.

    Args:
        n11, n10, n01, n00: the paired 2x2 counts (a succeeded / failed x b likewise);
            ints or arrays of the same shape (many tables at once).
        confidence: two-sided level.

    Returns:
        ``(p_a - p_b, lo, hi)`` (floats, or arrays); NaN when n = 0.

    References:
        R. G. Newcombe, "Improved confidence intervals for the difference between binomial
        proportions based on paired data", Stat. Med. 17 (1998) 2635-2650, method 10;
        M. W. Fagerland, S. Lydersen, P. Laake, "Recommended tests and confidence intervals
        for paired binomial proportions", Stat. Med. 33 (2014) 2850-2875.

    Example:
        >>> d, lo, hi = newcombe_paired(24, 0, 0, 0)   # both succeed on all 24
        >>> d, round(lo, 4), round(hi, 4)
        (0.0, -0.1379, 0.1379)
    """
    c11, c10, c01, c00 = (np.asarray(v, dtype=np.float64) for v in (n11, n10, n01, n00))
    n = c11 + c10 + c01 + c00
    with np.errstate(invalid="ignore", divide="ignore"):
        pa, pb = (c11 + c10) / n, (c11 + c01) / n
        la, ua = wilson_interval(c11 + c10, n, confidence)
        lb, ub = wilson_interval(c11 + c01, n, confidence)
        margins = (c11 + c10) * (c01 + c00) * (c11 + c01) * (c10 + c00)
        a = c11 * c00 - c10 * c01
        c = np.where(a > n / 2, a - n / 2, np.where(a >= 0, 0.0, a))
        phi = np.where(margins > 0, c / np.sqrt(np.where(margins > 0, margins, 1.0)), 0.0)
        d = pa - pb
        lo = d - np.sqrt(np.maximum((pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb)
                                    + (ub - pb) ** 2, 0.0))
        hi = d + np.sqrt(np.maximum((pb - lb) ** 2 - 2 * phi * (pb - lb) * (ua - pa)
                                    + (ua - pa) ** 2, 0.0))
    lo, hi = np.maximum(lo, -1.0), np.minimum(hi, 1.0)
    if d.ndim == 0:
        return float(d), float(lo), float(hi)
    return d, lo, hi


def mcnemar_exact(n10: int, n01: int) -> float:
    """Exact (binomial) McNemar test of equal paired proportions, two-sided.

    Under the null the discordant units split as Binomial(n10 + n01, 1/2); the p-value is
    ``min(1, 2 P(X <= min(n10, n01)))``, and 1 without discordant units.

    Example:
        >>> mcnemar_exact(1, 7)   # 2 (1 + 8) / 2^8
        0.0703125
    """
    m = n10 + n01
    if m == 0:
        return 1.0
    k = min(n10, n01)
    # Exact integer arithmetic: the binomial tail of a few thousand units has no rounding.
    tail = sum(math.comb(m, j) for j in range(k + 1))
    return min(1.0, float(Fraction(2 * tail, 2**m)))


def paired_success(a: np.ndarray, b: np.ndarray, confidence: float = 0.95) -> dict[str, Any]:
    """Paired success of a against b on the same units: the 2x2 counts, Newcombe's interval
    of ``rate_a - rate_b`` and the exact McNemar p-value."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    n11, n10 = int((a & b).sum()), int((a & ~b).sum())
    n01, n00 = int((~a & b).sum()), int((~a & ~b).sum())
    d, lo, hi = newcombe_paired(n11, n10, n01, n00, confidence)
    return {"diff": d, "lo": lo, "hi": hi, "p": mcnemar_exact(n10, n01), "a_only": n10,
            "b_only": n01, "n": a.size}
