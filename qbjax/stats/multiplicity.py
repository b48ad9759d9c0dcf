"""Adjusted p-values for many tests at once: Holm (family-wise error) and Benjamini-Hochberg
(false discovery rate)."""

from __future__ import annotations

import numpy as np


def holm(p) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error control; NaN ignored).

    ``p~_(i) = max_{j <= i} min(1, (m - j + 1) p_(j))`` over the m sorted p-values.

    References:
        S. Holm, "A simple sequentially rejective multiple test procedure", Scand. J.
        Statist. 6 (1979) 65-70.
    """
    def adjust(v):
        m = v.size
        return np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * v))

    return _adjust_sorted(p, adjust)


def benjamini_hochberg(p) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (false discovery rate; NaN ignored).

    ``p~_(i) = min_{j >= i} min(1, m p_(j) / j)``.

    References:
        Y. Benjamini and Y. Hochberg, JRSS B 57 (1995) 289-300.
    """
    def adjust(v):
        scaled = v * v.size / np.arange(1, v.size + 1)
        return np.minimum(1.0, np.minimum.accumulate(scaled[::-1])[::-1])

    return _adjust_sorted(p, adjust)


def _adjust_sorted(p, adjust) -> np.ndarray:
    """`adjust` (ascending p-values -> adjusted ones) applied to the non-NaN entries of p."""
    p = np.asarray(p, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    ok = ~np.isnan(p)
    v = p[ok]
    if v.size:
        order = np.argsort(v, kind="stable")
        res = np.empty(v.size)
        res[order] = adjust(v[order])
        out[ok] = res
    return out
