"""Sensitivity of an outcome to one uncertain factor, from the sampled design alone: Spearman's
rank correlation (Fisher-z interval, t-test p-value) and the first-order Sobol index."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from qbjax.stats.intervals import normal_quantile
from qbjax.stats.resampling import (
    percentile_interval,
    resample_batches,
)


def _bin_index(x: np.ndarray, bins: int) -> tuple[np.ndarray, int]:
    """Equal-count bins of x (by rank), or one bin per value when x has few values."""
    u, inv = np.unique(x, return_inverse=True)
    if u.size <= bins:
        return inv.astype(np.int64), int(u.size)
    r = np.argsort(np.argsort(x, kind="stable"), kind="stable")
    return (r * bins // x.size).astype(np.int64), bins


def sobol_first_order(x, y, *, bins: int | None = None, confidence: float = 0.95,
                      n_resamples: int = 500, rng: np.random.Generator | int | None = None
                      ) -> tuple[float, float, float]:
    """First-order Sobol index ``S_i = Var(E[Y | X_i]) / Var(Y)`` from given data.

    No extra model runs: the sampled design is cut into equal-count bins of X_i and the
    variance of the bin means of Y is taken, corrected for the variance the bin means
    would show by chance (``(M - 1)`` within-bin mean squares, the ANOVA epsilon-squared),
    so that a factor Y does not depend on scores about 0 rather than about (M - 1) / n.
    Binning assumes nothing about the shape of E[Y | X_i] (a circular factor needs no
    sin/cos here). The interval: percentile bootstrap over resampled rows with the bins
    held fixed, re-centred on the estimate (resampling biases the index upwards).

    Args:
        x, y: (n,) one factor and the output (finite).
        bins: M (default ``round(sqrt(n))``, 2 to 50).
        confidence: two-sided level.
        n_resamples: bootstrap resamples.
        rng: a numpy Generator or a seed.

    Returns:
        ``(S, lo, hi)``; NaN when Y is constant or n < 8.

    References:
        E. Plischke, E. Borgonovo, C. L. Smith, "Global sensitivity measures from given
        data", Eur. J. Oper. Res. 226 (2013) 536-550; A. Saltelli et al., "Global
        Sensitivity Analysis: The Primer", 2008, ch. 4.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = x.size
    if n < 8 or np.ptp(y) == 0:
        return math.nan, math.nan, math.nan
    m_bins = bins or int(np.clip(round(math.sqrt(n)), 2, 50))
    g, m_bins = _bin_index(x, m_bins)
    if m_bins < 2:
        return math.nan, math.nan, math.nan

    def index(idx):  # idx (b, n) resampled rows -> (b,) indices
        b = idx.shape[0]
        yy, gg = y[idx], g[idx] + m_bins * np.arange(b)[:, None]
        cnt = np.bincount(gg.ravel(), minlength=b * m_bins).reshape(b, m_bins)
        sy = np.bincount(gg.ravel(), weights=yy.ravel(), minlength=b * m_bins).reshape(b, -1)
        mean = yy.mean(axis=1)
        sst = ((yy - mean[:, None]) ** 2).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            bm = np.where(cnt > 0, sy / np.maximum(cnt, 1), 0.0)
            ssb = (cnt * (bm - mean[:, None]) ** 2).sum(axis=1)
            k = (cnt > 0).sum(axis=1)
            msw = (sst - ssb) / np.maximum(n - k, 1)
            return (ssb - (k - 1) * msw) / sst

    s = float(index(np.arange(n)[None])[0])
    rng = np.random.default_rng(rng)
    boot = np.concatenate([index(idx) for idx in resample_batches(n, n_resamples, rng,
                                                                    max_elems=1_000_000)])
    # Resampled rows repeat units, which adds about (M - 1) / n of chance spread to the
    # bin means that the correction above (made for the original sample) does not remove:
    # the bootstrap distribution is shifted by that bias, so its spread is kept and its
    # centre moved back to the estimate.
    boot = boot[np.isfinite(boot)]
    lo, hi = percentile_interval(boot - (boot.mean() - s), confidence)
    return s, lo, hi


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share their mean rank); +inf ranks above every finite value."""
    return pd.Series(x).rank(method="average").to_numpy(float)


def spearman(x: np.ndarray, y: np.ndarray, confidence: float = 0.95
             ) -> tuple[float, float, float]:
    """Spearman's rank correlation with a Fisher-z interval.

    The interval uses the Bonett-Wright standard error ``sqrt((1 + rho^2 / 2) / (n - 3))``
    of ``atanh(rho)``.

    References:
        D. G. Bonett and T. A. Wright, "Sample size requirements for estimating Pearson,
        Kendall and Spearman correlations", Psychometrika 65 (2000) 23-28.

    Returns:
        ``(rho, lo, hi)``; NaN when either sample is constant or n < 4.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    n = x.size
    if n < 4:
        return math.nan, math.nan, math.nan
    rx, ry = average_ranks(x), average_ranks(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return math.nan, math.nan, math.nan
    rho = float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))
    rho = min(max(rho, -1.0), 1.0)
    z = normal_quantile(confidence)
    se = math.sqrt((1 + rho * rho / 2) / (n - 3))
    a = math.atanh(min(max(rho, -0.999999), 0.999999))
    # At |rho| = 1 the clipped atanh can put a bound a rounding step inside rho.
    return rho, min(math.tanh(a - z * se), rho), max(math.tanh(a + z * se), rho)


def spearman_p(rho: float, n: int) -> float:
    """Two-sided p-value of a rank correlation against 0: the t approximation
    ``t = rho sqrt((n - 2) / (1 - rho^2))`` on n - 2 degrees of freedom (as
    `scipy.stats.spearmanr`)."""
    from scipy import stats as sps

    if not math.isfinite(rho) or n < 4:
        return math.nan
    if abs(rho) >= 1.0:
        return 0.0
    t = rho * math.sqrt((n - 2) / (1.0 - rho * rho))
    return float(2.0 * sps.t.sf(abs(t), n - 2))
