"""Robustness statistics of a sweep (host side): intervals, tail risk, censored times,
paired comparisons, multiplicity and variance-based sensitivity.

Primitives: `wilson_interval` / `clopper_pearson` (a success rate), `newcombe_paired` and
`mcnemar_exact` (paired success rates), `bca_mean_diff` (paired metric differences, BCa
bootstrap), `bootstrap_ci` and `paired_bootstrap` (percentile bootstrap), `cvar` (the mean
of the worst tail), `kaplan_meier`, `km_median` and `km_at` (times to an event that may
never happen in the flight), `holm` and `benjamini_hochberg` (adjusted p-values) and
`sobol_first_order` (Var(E[Y|X])/Var(Y) from the sampled design).

`summarize` and `paired_table` turn a rollouts table into the summary and the
paired-differences tables of a results folder.

Conventions (how crashes and censoring enter):

- Tracking statistics (RMSE, maximum error, post-fault figures, effort) are *conditional on
  no crash*: taken over the crash-free rollouts, and their columns end in ``_nocrash``. A
  crashed flight has no meaningful error after the crash.
- Beside them the *unconditional* view over every rollout: the success and crash rates, and
  the RMSE risk ``rmse_{mean,p95,cvar95}_all`` of a loss that is the RMSE of a flight that
  stayed up and ``crash_loss`` for a crash (the sweep passes the study's fly-away distance
  ``sim.flyaway``: an error no flight that stays up reaches, so a crash ranks worse than any
  flight, and a controller cannot look better by crashing its worst flights).
- Recovery time is a time to an event that may not happen before the flight ends: a
  faulty crash-free flight whose error is still above the tolerance at the end is *not
  recovered* (censored at the end of the flight), never given the flight's remaining time
  as its recovery time. Kaplan-Meier estimates give the median with its Brookmeyer-Crowley
  interval ("inf": not reached) and the fraction recovered by stated times.
- Paired differences: success by Newcombe's hybrid score interval with the exact McNemar
  test over all scenarios; metrics by the BCa bootstrap of the mean difference, over the
  scenarios both flew crash-free (``_nocrash``) or over all (``_all``, crash = crash_loss).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from fractions import Fraction
from statistics import NormalDist
from typing import Any, NamedTuple

import numpy as np
import pandas as pd


def _z(confidence: float) -> float:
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
    z = _z(confidence)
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


def cvar(x, alpha: float = 0.95) -> float:
    """Conditional value at risk: the mean of the worst (largest) 1 - alpha of `x`.

    Uses the Rockafellar-Uryasev form ``VaR + E[(X - VaR)+] / (1 - alpha)`` with VaR the
    lower alpha-quantile of the sample, so that when ``(1 - alpha) n`` is a whole number it
    is exactly the mean of the ``(1 - alpha) n`` largest values.

    Args:
        x: sample (NaN ignored).
        alpha: level (0.95: the worst 5 %).

    Example:
        >>> cvar(list(range(1, 101)), 0.95)
        98.0
    """
    x = np.asarray(x, dtype=np.float64)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return math.nan
    var = float(np.quantile(x, alpha, method="inverted_cdf"))
    return var + float(np.sum(np.maximum(x - var, 0.0))) / ((1.0 - alpha) * x.size)


def _resample_batches(n: int, n_resamples: int, rng: np.random.Generator,
                      max_elems: int = 2_000_000):
    """Index arrays (b, n) of bootstrap resamples, in batches that bound memory."""
    b = max(1, min(n_resamples, max_elems // max(n, 1)))
    done = 0
    while done < n_resamples:
        m = min(b, n_resamples - done)
        yield rng.integers(0, n, size=(m, n))
        done += m


def bootstrap_ci(x, statistic: Callable = np.mean, *, confidence: float = 0.95,
                 n_resamples: int = 2000, rng: np.random.Generator | int | None = None
                 ) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic(x)``.

    Args:
        x: 1-D sample.
        statistic: vectorised statistic, called as ``statistic(samples, axis=-1)``.
        confidence: two-sided level.
        n_resamples: bootstrap resamples.
        rng: a numpy Generator or a seed (resampling is reproducible).

    Returns:
        ``(low, high)``: the (1 - c)/2 and (1 + c)/2 quantiles of the resampled statistic;
        NaN for an empty sample.

    References:
        B. Efron and R. Tibshirani, "An Introduction to the Bootstrap", 1993, ch. 13.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(rng)
    stats = np.concatenate([statistic(x[idx], axis=-1)
                            for idx in _resample_batches(x.size, n_resamples, rng)])
    return _percentile_interval(stats, confidence)


def _percentile_interval(stats: np.ndarray, confidence: float) -> tuple[float, float]:
    stats = stats[~np.isnan(stats)]
    if stats.size == 0:
        return math.nan, math.nan
    a = (1.0 - confidence) / 2.0
    lo, hi = np.percentile(stats, [100 * a, 100 * (1 - a)])
    return float(lo), float(hi)


def paired_bootstrap(values: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                     confidence: float = 0.95, n_resamples: int = 2000,
                     rng: np.random.Generator | int | None = None
                     ) -> dict[str, tuple[float, float]]:
    """Percentile intervals of several weighted means over the same resampled units.

    Args:
        values: name -> ``(x, w)``, arrays over the same n units (scenarios); the statistic
            is ``sum(x w) / sum(w)`` (a mean over the units with w = 1; x where w = 0 is
            ignored, NaN included).
        confidence: two-sided level.
        n_resamples: bootstrap resamples (shared by all statistics).
        rng: a numpy Generator or a seed.

    Returns:
        name -> ``(low, high)``.
    """
    names = list(values)
    if not names:
        return {}
    n = len(values[names[0]][0])
    if n == 0:
        return {k: (math.nan, math.nan) for k in names}
    rng = np.random.default_rng(rng)
    xs, ws = [], []
    for k in names:
        x, w = values[k]
        w = np.asarray(w, dtype=np.float64)
        xs.append(np.where(w > 0, np.asarray(x, dtype=np.float64), 0.0) * w)
        ws.append(w)
    X, W = np.stack(xs), np.stack(ws)  # (K, n)
    out = [[] for _ in names]
    for idx in _resample_batches(n, n_resamples, rng, max_elems=4_000_000 // len(names)):
        sx = X[:, idx].sum(axis=-1)  # (K, b)
        sw = W[:, idx].sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = sx / sw
        for j in range(len(names)):
            out[j].append(r[j])
    return {k: _percentile_interval(np.concatenate(out[j]), confidence)
            for j, k in enumerate(names)}


# --- Paired proportions -----------------------------------------------------------------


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


# --- Paired differences of a metric -----------------------------------------------------


def bca_mean_diff(a, b=None, *, confidence: float = 0.95, n_resamples: int = 2000,
                  rng: np.random.Generator | int | None = None):
    """Mean of paired differences ``a - b`` with its BCa bootstrap interval.

    The units (scenarios) are resampled as pairs (the differences are resampled, which is
    the same as resampling the pairs for their mean difference) and the interval is the
    bias-corrected and accelerated percentile interval: second-order accurate where the
    percentile interval is first-order, which matters for the skewed differences of RMSE
    between controllers. The acceleration uses the jackknife of the mean in closed form,
    ``a = sum (x - m)^3 / (6 (sum (x - m)^2)^1.5)``, so that a sample of thousands costs
    no n x n jackknife (the same interval as ``scipy.stats.bootstrap(..., paired=True,
    method="BCa")``, checked in the tests). Leading axes are independent samples.

    Args:
        a, b: paired samples (..., n); `b` None takes `a` as the differences. NaN is not
            allowed (select the units first).
        confidence: two-sided level.
        n_resamples: bootstrap resamples.
        rng: a numpy Generator or a seed.

    Returns:
        ``(mean, lo, hi)``, floats for 1-D input; the interval is ``(mean, mean)`` when
        every difference is the same (no sampling variation to show), the percentile
        interval where the bias correction is undefined (every resampled mean on one side),
        and NaN under two units.

    References:
        B. Efron, "Better bootstrap confidence intervals", JASA 82 (1987) 171-185;
        B. Efron and R. Tibshirani, "An Introduction to the Bootstrap", 1993, ch. 14.
    """
    d = np.asarray(a, dtype=np.float64)
    if b is not None:
        d = d - np.asarray(b, dtype=np.float64)
    one = d.ndim == 1
    d = np.atleast_2d(d)
    n = d.shape[-1]
    mean = d.mean(axis=-1) if n else np.full(d.shape[:-1], np.nan)
    lo = np.full(d.shape[:-1], np.nan)
    hi = lo.copy()
    if n >= 2:
        rng = np.random.default_rng(rng)
        nd = NormalDist()
        za = nd.inv_cdf((1.0 - confidence) / 2)
        for j in range(d.shape[0]):
            x, m = d[j], mean[j]
            dev = x - m
            if np.ptp(x) <= 1e-12 * max(float(np.abs(x).max()), 1e-300):
                lo[j] = hi[j] = m
                continue
            boot = np.concatenate([x[idx].mean(axis=-1)
                                   for idx in _resample_batches(n, n_resamples, rng)])
            frac = float(np.mean(boot < m))
            if not 0.0 < frac < 1.0:
                lo[j], hi[j] = _percentile_interval(boot, confidence)
                continue
            z0 = nd.inv_cdf(frac)
            acc = float(np.sum(dev**3) / (6.0 * np.sum(dev**2) ** 1.5))
            qs = []
            for zq in (za, -za):
                w = z0 + zq
                qs.append(nd.cdf(z0 + w / (1.0 - acc * w)))
            lo[j], hi[j] = np.percentile(boot, [100 * qs[0], 100 * qs[1]])
    if one:
        return float(mean[0]), float(lo[0]), float(hi[0])
    return mean, lo, hi


# --- Censored times (time to event) -----------------------------------------------------


class KaplanMeier(NamedTuple):
    """A Kaplan-Meier estimate of the survival function S(t) = P(T > t).

    Attributes:
        time: (m,) distinct event times, ascending.
        n_risk: (m,) units at risk just before each time.
        n_event: (m,) events at each time.
        surv: (m,) S just after each time.
        lo, hi: (m,) pointwise interval of S (log-log transform, Greenwood variance).
        n: units.
        events: units with an event (the rest are censored).
        confidence: the intervals' level.
        obs_time, obs_event: (n,) every unit's time (ascending) and event flag.
    """

    time: np.ndarray
    n_risk: np.ndarray
    n_event: np.ndarray
    surv: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    n: int
    events: int
    confidence: float
    obs_time: np.ndarray
    obs_event: np.ndarray


def kaplan_meier(time, event, confidence: float = 0.95) -> KaplanMeier:
    """Kaplan-Meier product-limit estimate from right-censored times.

    ``S(t) = prod_{t_j <= t} (1 - d_j / n_j)`` over the distinct event times, with d_j events
    and n_j units still at risk (time >= t_j; a unit censored at t_j is at risk there).
    Pointwise intervals on the log-log scale: ``S^exp(+-z se)`` with
    ``se = sqrt(sum d / (n (n - d))) / |log S|`` (Greenwood), which stay inside [0, 1].

    Args:
        time: (n,) event or censoring times (NaN rows are dropped).
        event: (n,) True where the event was observed, False where the unit was censored.
        confidence: two-sided level of the pointwise intervals.

    References:
        E. L. Kaplan and P. Meier, JASA 53 (1958) 457-481; M. Greenwood, "The natural
        duration of cancer", 1926; J. D. Kalbfleisch and R. L. Prentice, "The Statistical
        Analysis of Failure Time Data", 2002, sec. 1.4.
    """
    t = np.asarray(time, dtype=np.float64)
    e = np.asarray(event, dtype=bool)
    keep = ~np.isnan(t)
    t, e = t[keep], e[keep]
    ts = np.sort(t)
    ut = np.unique(t[e])
    n_risk = t.size - np.searchsorted(ts, ut, side="left")
    te = np.sort(t[e])
    d = np.searchsorted(te, ut, side="right") - np.searchsorted(te, ut, side="left")
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.cumprod(1.0 - d / n_risk)
        gw = np.cumsum(d / (n_risk * (n_risk - d).astype(float)))
        se = np.sqrt(gw) / np.abs(np.log(s))
        z = _z(confidence)
        lo = np.where(s > 0, s ** np.exp(z * se), 0.0)
        hi = np.where(s > 0, s ** np.exp(-z * se), 0.0)
    lo = np.where(np.isfinite(lo), lo, 0.0)
    hi = np.where(np.isfinite(hi), hi, np.where(s > 0, 1.0, 0.0))
    order = np.argsort(t, kind="stable")
    return KaplanMeier(ut, n_risk.astype(np.int64), d.astype(np.int64), s, lo, hi,
                       int(t.size), int(e.sum()), confidence, t[order], e[order])


def km_at(km: KaplanMeier, t: float) -> tuple[float, float, float]:
    """S(t) with its pointwise interval.

    Where S(t) is 1 (no event yet) or 0 (no unit left), Greenwood's variance is 0 and the
    log-log interval a point; there the interval is Wilson's for the units whose state at
    t is known (events by t, and units still observed after t): ``[l(m, m), 1]`` or
    ``[0, u(0, m)]``, so that "none recovered by 1 s" of 30 flights reads 0 [0, 11.4] %,
    not 0 [0, 0].
    """
    if km.n == 0:
        return math.nan, math.nan, math.nan
    j = int(np.searchsorted(km.time, t, side="right")) - 1
    s = 1.0 if j < 0 else float(km.surv[j])
    if 0.0 < s < 1.0:
        return s, float(km.lo[j]), float(km.hi[j])
    tt, ee = km.obs_time, km.obs_event
    known = int(np.sum(tt > t) + np.sum(ee & (tt <= t)))
    if known == 0:
        return s, math.nan, math.nan
    if s >= 1.0:
        return 1.0, wilson_interval(known, known, km.confidence)[0], 1.0
    return 0.0, 0.0, wilson_interval(0, known, km.confidence)[1]


def km_median(km: KaplanMeier) -> tuple[float, float, float]:
    """Median time to event with the Brookmeyer-Crowley interval.

    The median is the first time S falls to 0.5 or below (midway to the next event time
    where S is exactly 0.5 over a stretch); the interval holds the times at which the
    pointwise (log-log) interval of S contains 0.5: from the first time its upper bound is
    at or below 0.5 to the first time its lower bound is. A bound that is never reached is
    +inf ("not reached": too few events, never a time made up from the end of the flight).

    Returns:
        ``(median, lo, hi)``; +inf where not reached, NaN without units.

    References:
        R. Brookmeyer and J. Crowley, "A confidence interval for the median survival
        time", Biometrics 38 (1982) 29-41.
    """
    if km.n == 0:
        return math.nan, math.nan, math.nan

    def first(v):
        j = np.flatnonzero(v <= 0.5 + 1e-12)
        return (j[0], float(km.time[j[0]])) if j.size else (None, math.inf)

    j, med = first(km.surv)
    if j is not None and abs(km.surv[j] - 0.5) < 1e-12 and j + 1 < km.time.size:
        med = 0.5 * (med + float(km.time[j + 1]))
    return med, first(km.lo)[1], first(km.hi)[1]


# --- Multiple comparisons ---------------------------------------------------------------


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


# --- Variance-based sensitivity ---------------------------------------------------------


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
    boot = np.concatenate([index(idx) for idx in _resample_batches(n, n_resamples, rng,
                                                                    max_elems=1_000_000)])
    # Resampled rows repeat units, which adds about (M - 1) / n of chance spread to the
    # bin means that the correction above (made for the original sample) does not remove:
    # the bootstrap distribution is shifted by that bias, so its spread is kept and its
    # centre moved back to the estimate.
    boot = boot[np.isfinite(boot)]
    lo, hi = _percentile_interval(boot - (boot.mean() - s), confidence)
    return s, lo, hi


# --- Tables of a sweep -----------------------------------------------------------------

TRACKING = ("rmse", "max_err", "pf_rmse", "pf_max_err", "effort", "sat_time")
"""Tracking metrics: their summary statistics are conditional on no crash (``_nocrash``)."""
PAIRED_METRICS = ("success", "rmse", "max_err", "pf_rmse", "effort", "rmse_all")
"""Metrics of the paired table: success over all scenarios; the tracking metrics over the
scenarios both controllers flew crash-free; ``rmse_all`` over all, a crash = crash_loss."""
RECOVERY_BY = (1.0, 5.0, 10.0)
"""Times after the fault onset [s] at which the fraction recovered is reported."""
DEFAULT_CRASH_LOSS = 3.0
"""The RMSE a crash counts as when the caller states none [m] (the default fly-away
distance, `qbjax.config.SimSpec.flyaway`: no flight that stays up has a larger error)."""
RECOVERED_TOL = 1e-4
"""[s] Slack of the "error still above tolerance at the end" test when the control period
is not known (the rollout's times are multiples of a control period of 1 ms or more)."""


def _seed(*parts) -> list[int]:
    return [zlib.crc32("|".join(map(str, parts)).encode()) & 0x7FFFFFFF]


def _q(x: np.ndarray, q: float) -> float:
    x = x[~np.isnan(x)]
    if not x.size:
        return math.nan
    with np.errstate(invalid="ignore"):  # inf next to inf
        v = float(np.quantile(x, q))
    return float(np.quantile(x, q, method="nearest")) if math.isnan(v) else v


def _mean(x: np.ndarray) -> float:
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else math.nan


def recovered_flags(df: pd.DataFrame, dt_control: float | None = None) -> np.ndarray:
    """Whether each faulty crash-free flight recovered before the flight ended.

    The rollout's ``recovery_time`` is the time from the onset until the error last left
    the tolerance; a flight whose error is still above it at its last sample gets
    ``flight end - onset`` there, which is a censoring time, not a recovery. Such a flight
    is *not recovered*; so is every flight without a fault or with a crash (those have no
    recovery to speak of: see `recovery_sample`).

    Args:
        df: rollouts with has_fault, crashed, fault_onset, recovery_time, flight_time.
        dt_control: the control period [s] (the slack is half of it; default
            `RECOVERED_TOL`).
    """
    tol = 0.5 * dt_control if dt_control else RECOVERED_TOL
    rt = df["recovery_time"].to_numpy(float)
    end = df["fault_onset"].to_numpy(float) + rt
    with np.errstate(invalid="ignore"):
        ok = end < df["flight_time"].to_numpy(float) - tol
    fault = df["has_fault"].to_numpy(bool) if "has_fault" in df else np.isfinite(rt)
    return fault & ~df["crashed"].to_numpy(bool) & np.isfinite(rt) & ok


def recovery_sample(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Recovery as a time to event over the faulty crash-free flights.

    Returns:
        ``(time, recovered)``: the recovery time where recovered, else the censoring time
        (end of the flight - onset) with ``recovered`` False.
    """
    rec = (df["recovered"].to_numpy(bool) if "recovered" in df else recovered_flags(df))
    fault = df["has_fault"].to_numpy(bool) if "has_fault" in df else np.isfinite(
        df["recovery_time"].to_numpy(float))
    keep = fault & ~df["crashed"].to_numpy(bool)
    return df["recovery_time"].to_numpy(float)[keep], rec[keep]


def detection_sample(df: pd.DataFrame, column: str = "ctrl_fdd_time"
                     ) -> tuple[np.ndarray, np.ndarray, int]:
    """Fault detection delay as a time to event over the faulty flights.

    A detection at or after the onset is the event (delay = detection - onset); a flight
    never detected is censored when it stopped flying (its end or its crash); a detection
    before the onset is a false alarm and leaves the flight out.

    Returns:
        ``(time, detected, false_alarms)``.
    """
    t_det = df[column].to_numpy(float)
    onset = df["fault_onset"].to_numpy(float)
    faulty = (df["fault_rotor"].to_numpy() > 0) & np.isfinite(onset)
    if "fault_k" in df:
        faulty &= df["fault_k"].to_numpy(float) > 0
    det = np.isfinite(t_det)
    early = faulty & det & (t_det < onset)
    keep = faulty & ~early
    stop = df["flight_time"].to_numpy(float)
    ev = det & keep
    time = np.where(ev, t_det - onset, stop - onset)
    return time[keep], ev[keep], int(early.sum())


def crash_sample(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Time to crash: the crash time, or the end of the flight (censored) for no crash."""
    crashed = df["crashed"].to_numpy(bool)
    t = np.where(crashed, df["crash_time"].to_numpy(float), df["flight_time"].to_numpy(float))
    return t, crashed


def unconditional_loss(df: pd.DataFrame, crash_loss: float, metric: str = "rmse"
                       ) -> np.ndarray:
    """`metric` of a flight that stayed up, `crash_loss` for a crash (every rollout)."""
    x = df[metric].to_numpy(float)
    return np.where(df["crashed"].to_numpy(bool), crash_loss, x)


def group_bins(df: pd.DataFrame, by: Sequence[str], bins: Sequence[Sequence[float] | None]
               ) -> list[tuple[str, dict[str, float], np.ndarray]]:
    """The bins of one group: ``(label, bounds, row mask)`` per non-empty bin.

    Numeric bins are half open ``[lo, hi)`` except the last, which includes its upper
    edge; values outside every bin fall in none. ``bins = None`` makes one bin per value.
    """
    per_axis = []
    for col, edges in zip(by, bins, strict=True):
        v = df[col].to_numpy()
        axis = []
        if edges is None:
            for val in sorted(pd.unique(v), key=lambda s: (str(type(s)), s)):
                axis.append((f"{col}={val}", {col: val}, v == val))
        else:
            for j in range(len(edges) - 1):
                lo, hi = edges[j], edges[j + 1]
                last = j == len(edges) - 2
                m = (v >= lo) & ((v <= hi) if last else (v < hi))
                br = "]" if last else ")"
                axis.append((f"{col}=[{lo:g}, {hi:g}{br}", {f"{col}_lo": lo, f"{col}_hi": hi}, m))
        per_axis.append(axis)
    out = []
    if len(per_axis) == 1:
        out = [a for a in per_axis[0] if a[2].any()]
    else:
        for la, ba, ma in per_axis[0]:
            for lb, bb, mb in per_axis[1]:
                m = ma & mb
                if m.any():
                    out.append((f"{la}, {lb}", {**ba, **bb}, m))
    return out


def _iter_groups(df: pd.DataFrame, groups) -> list[tuple[str, str, dict, pd.DataFrame]]:
    out = [("all", "all", {}, df)]
    for g in groups:
        for label, bounds, mask in group_bins(df, g.by, g.bins):
            out.append((g.name, label, bounds, df[mask]))
    return out


def _by_controller(sub: pd.DataFrame, labels: Sequence[str]) -> dict[str, pd.DataFrame]:
    """Per controller, rows indexed by rollout (the same scenarios for each)."""
    return {c: sub[sub["controller"] == c].set_index("rollout").sort_index() for c in labels}


def _km_row(prefix: str, time: np.ndarray, event: np.ndarray, confidence: float,
            by: Sequence[float] = ()) -> dict[str, float]:
    km = kaplan_meier(time, event, confidence)
    med, lo, hi = km_median(km) if km.n else (math.nan,) * 3
    row = {f"{prefix}_km_median": med, f"{prefix}_km_median_lo": lo,
           f"{prefix}_km_median_hi": hi}
    for t in by:
        s, slo, shi = km_at(km, t)
        row[f"{prefix}_by_{t:g}s"] = 1.0 - s
        row[f"{prefix}_by_{t:g}s_lo"] = 1.0 - shi
        row[f"{prefix}_by_{t:g}s_hi"] = 1.0 - slo
    return row


def summarize(rollouts: pd.DataFrame, labels: Sequence[str], *, groups=(),
              confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0,
              baseline: str | None = None, crash_loss: float = DEFAULT_CRASH_LOSS
              ) -> pd.DataFrame:
    """The summary table: one row per (group, bin, controller).

    Columns (module docstring for the conventions):

    - every rollout: ``n``, ``n_success``, ``success_rate`` with Wilson ``success_lo/hi``,
      ``n_crash``, ``crash_rate`` with Wilson ``crash_lo/hi``, ``n_crash_free``;
    - conditional on no crash: ``rmse_mean_nocrash`` with its BCa ``_lo/_hi``,
      ``rmse_{median,p95,cvar95}_nocrash``, ``max_err_{median,p95,max}_nocrash``,
      ``pf_rmse_{mean,median}_nocrash``, ``pf_max_err_{median,p95}_nocrash``,
      ``effort_mean_nocrash``, ``sat_time_mean_nocrash``;
    - unconditional risk (a crash = ``crash_loss`` [m], in the column of that name):
      ``rmse_mean_all`` with BCa ``_lo/_hi``, ``rmse_p95_all``, ``rmse_cvar95_all``;
    - recovery over the faulty crash-free flights: ``n_recovered``, ``n_not_recovered``,
      Kaplan-Meier ``recovery_km_median`` with Brookmeyer-Crowley ``_lo/_hi`` (inf: not
      reached) and ``recovery_by_<t>s`` (fraction recovered t s after the onset, with
      ``_lo/_hi``); time to crash ``crash_km_median`` (``_lo/_hi``); with an FDD
      (``ctrl_fdd_time``): ``n_detected``, ``n_never_detected``, ``detect_km_median``;
    - the median of every numeric ``ctrl_*`` diagnostic (over the rollouts that have it)
      and the rate of every boolean one (over the controllers that report it);
    - against the baseline (default: the first controller), this minus baseline:
      ``d_success`` with Newcombe's ``d_success_lo/hi`` and McNemar's exact
      ``d_success_p``; ``d_rmse_nocrash`` (pairs both flew crash-free, ``n_pairs_nocrash``)
      and ``d_rmse_all`` (all pairs), each with BCa ``_lo/_hi``.

    Group bounds are in ``<column>_lo/_hi`` (or ``<column>`` for value groups).

    Args:
        rollouts: the rollouts table (with its ``success`` column).
        labels: controllers in study order.
        groups: `qbjax.config.GroupSpec` entries.
        confidence: interval level.
        n_resamples: bootstrap resamples.
        seed: seeds the bootstrap (each cell draws from its own seeded stream).
        baseline: controller the differences are taken against.
        crash_loss: the RMSE a crash counts as in the unconditional risk [m].
    """
    baseline = baseline or labels[0]
    ctrl_cols = [c for c in rollouts.columns if c.startswith("ctrl_")]
    ctrl_flags = [c for c in ctrl_cols if pd.api.types.is_bool_dtype(rollouts[c])]
    ctrl_nums = [c for c in ctrl_cols if c not in ctrl_flags
                 and pd.api.types.is_numeric_dtype(rollouts[c])]
    has_fdd = "ctrl_fdd_time" in rollouts.columns
    rows = []
    for gname, blabel, bounds, sub in _iter_groups(rollouts, groups):
        per = _by_controller(sub, labels)
        base = per[baseline]
        for c in labels:
            d = per[c]
            n = len(d)
            if n == 0:
                continue
            crashed = d["crashed"].to_numpy(bool)
            ok = ~crashed
            succ = d["success"].to_numpy(bool)
            k = int(succ.sum())
            lo, hi = wilson_interval(k, n, confidence)
            clo, chi = wilson_interval(int(crashed.sum()), n, confidence)
            row = {"controller": c, "group": gname, "bin": blabel, **bounds, "n": n,
                   "n_success": k, "success_rate": k / n, "success_lo": lo, "success_hi": hi,
                   "n_crash": int(crashed.sum()), "crash_rate": float(crashed.mean()),
                   "crash_lo": clo, "crash_hi": chi, "n_crash_free": int(ok.sum())}
            rm = d["rmse"].to_numpy(float)[ok]
            rm = rm[~np.isnan(rm)]
            row["rmse_mean_nocrash"], row["rmse_mean_nocrash_lo"], row["rmse_mean_nocrash_hi"] \
                = bca_mean_diff(rm, confidence=confidence, n_resamples=n_resamples,
                                rng=_seed(seed, gname, blabel, c, "rmse")) if rm.size else \
                (math.nan,) * 3
            row["rmse_median_nocrash"] = _q(rm, 0.5)
            row["rmse_p95_nocrash"] = _q(rm, 0.95)
            row["rmse_cvar95_nocrash"] = cvar(rm, 0.95)
            me = d["max_err"].to_numpy(float)[ok]
            row["max_err_median_nocrash"] = _q(me, 0.5)
            row["max_err_p95_nocrash"] = _q(me, 0.95)
            row["max_err_max_nocrash"] = float(np.nanmax(me)) if me.size else math.nan
            pr = d["pf_rmse"].to_numpy(float)[ok]
            row["pf_rmse_mean_nocrash"] = _mean(pr)
            row["pf_rmse_median_nocrash"] = _q(pr, 0.5)
            pm = d["pf_max_err"].to_numpy(float)[ok]
            row["pf_max_err_median_nocrash"] = _q(pm, 0.5)
            row["pf_max_err_p95_nocrash"] = _q(pm, 0.95)
            row["effort_mean_nocrash"] = _mean(d["effort"].to_numpy(float)[ok])
            row["sat_time_mean_nocrash"] = _mean(d["sat_time"].to_numpy(float)[ok])
            # The unconditional view: every flight, a crash the worst outcome.
            loss = unconditional_loss(d, crash_loss)
            row["crash_loss"] = crash_loss
            row["rmse_mean_all"], row["rmse_mean_all_lo"], row["rmse_mean_all_hi"] = \
                bca_mean_diff(loss, confidence=confidence, n_resamples=n_resamples,
                              rng=_seed(seed, gname, blabel, c, "rmse_all"))
            row["rmse_p95_all"] = _q(loss, 0.95)
            row["rmse_cvar95_all"] = cvar(loss, 0.95)
            # Censored times.
            if {"fault_onset", "recovery_time", "flight_time"} <= set(d.columns):
                rt, rec = recovery_sample(d)
                row["n_recovered"] = int(rec.sum())
                row["n_not_recovered"] = int((~rec).sum())
                row.update(_km_row("recovery", rt, rec, confidence, RECOVERY_BY))
            if {"crash_time", "flight_time"} <= set(d.columns):
                row.update(_km_row("crash", *crash_sample(d), confidence))
            if has_fdd and d["ctrl_fdd_time"].notna().any():
                tt, ev, _ = detection_sample(d)
                row["n_detected"] = int(ev.sum())
                row["n_never_detected"] = int((~ev).sum())
                row.update(_km_row("detect", tt, ev, confidence))
            for cc in ctrl_nums:
                row[f"{cc}_median"] = _q(d[cc].to_numpy(float, na_value=np.nan), 0.5)
            for cc in ctrl_flags:
                v = d[cc].dropna()
                row[f"{cc}_rate"] = float(v.astype(bool).mean()) if len(v) else math.nan
            row["baseline"] = baseline
            nan3 = (math.nan,) * 3
            if c == baseline or len(base) != n:
                z = 0.0 if c == baseline else math.nan
                row.update(d_success=z, d_success_lo=math.nan, d_success_hi=math.nan,
                           d_success_p=math.nan, d_rmse_nocrash=z, d_rmse_nocrash_lo=math.nan,
                           d_rmse_nocrash_hi=math.nan, n_pairs_nocrash=n if z == 0 else 0,
                           d_rmse_all=z, d_rmse_all_lo=math.nan, d_rmse_all_hi=math.nan)
            else:
                rng = _seed(seed, gname, blabel, c, baseline, "d")
                sp = paired_success(d["success"].to_numpy(bool), base["success"].to_numpy(bool),
                                    confidence)
                both = ok & ~base["crashed"].to_numpy(bool)
                x = d["rmse"].to_numpy(float) - base["rmse"].to_numpy(float)
                both &= ~np.isnan(x)
                dn = bca_mean_diff(x[both], confidence=confidence, n_resamples=n_resamples,
                                   rng=rng) if both.any() else nan3
                da = bca_mean_diff(loss, unconditional_loss(base, crash_loss),
                                   confidence=confidence, n_resamples=n_resamples, rng=rng)
                row.update(d_success=sp["diff"], d_success_lo=sp["lo"], d_success_hi=sp["hi"],
                           d_success_p=sp["p"], d_rmse_nocrash=dn[0], d_rmse_nocrash_lo=dn[1],
                           d_rmse_nocrash_hi=dn[2], n_pairs_nocrash=int(both.sum()),
                           d_rmse_all=da[0], d_rmse_all_lo=da[1], d_rmse_all_hi=da[2])
            rows.append(row)
    return pd.DataFrame(rows)


def paired_success(a: np.ndarray, b: np.ndarray, confidence: float = 0.95) -> dict[str, Any]:
    """Paired success of a against b on the same units: the 2x2 counts, Newcombe's interval
    of ``rate_a - rate_b`` and the exact McNemar p-value."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    n11, n10 = int((a & b).sum()), int((a & ~b).sum())
    n01, n00 = int((~a & b).sum()), int((~a & ~b).sum())
    d, lo, hi = newcombe_paired(n11, n10, n01, n00, confidence)
    return {"diff": d, "lo": lo, "hi": hi, "p": mcnemar_exact(n10, n01), "a_only": n10,
            "b_only": n01, "n": a.size}


def paired_table(rollouts: pd.DataFrame, labels: Sequence[str], *, groups=(),
                 confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0,
                 crash_loss: float = DEFAULT_CRASH_LOSS) -> pd.DataFrame:
    """Paired differences between every two controllers, per (group, bin) and metric.

    Columns: group, bin, a, b, metric, condition (``all``: every scenario; ``no crash``:
    the scenarios both flew crash-free), n_pairs, mean_a, mean_b, diff (mean of a - b over
    the pairs) with ``diff_lo/hi``, p_value, a_only, b_only. Success: Newcombe's hybrid
    score interval and the exact McNemar test, with the discordant counts ``a_only`` /
    ``b_only``; the tracking metrics (no crash) and ``rmse_all`` (all, a crash =
    `crash_loss`): BCa bootstrap intervals of the mean difference, no p-value.
    """
    rows = []
    metrics = [m for m in PAIRED_METRICS
               if m in ("success", "rmse_all") or m in rollouts.columns]
    for gname, blabel, bounds, sub in _iter_groups(rollouts, groups):
        per = _by_controller(sub, labels)
        for i, a in enumerate(labels):
            for b in labels[i + 1:]:
                da, db = per[a], per[b]
                if len(da) == 0 or len(da) != len(db):
                    continue
                rng = _seed(seed, gname, blabel, a, b, "pairs")
                ok = ~da["crashed"].to_numpy(bool) & ~db["crashed"].to_numpy(bool)
                for m in metrics:
                    base = {"group": gname, "bin": blabel, **bounds, "a": a, "b": b,
                            "metric": m}
                    if m == "success":
                        sa, sb = da["success"].to_numpy(bool), db["success"].to_numpy(bool)
                        sp = paired_success(sa, sb, confidence)
                        rows.append({**base, "condition": "all", "n_pairs": len(sa),
                                     "mean_a": float(sa.mean()), "mean_b": float(sb.mean()),
                                     "diff": sp["diff"], "diff_lo": sp["lo"],
                                     "diff_hi": sp["hi"], "p_value": sp["p"],
                                     "a_only": sp["a_only"], "b_only": sp["b_only"]})
                        continue
                    if m == "rmse_all":
                        xa = unconditional_loss(da, crash_loss)
                        xb = unconditional_loss(db, crash_loss)
                        keep = np.ones(len(xa), bool)
                        cond = "all"
                    else:
                        xa, xb = da[m].to_numpy(float), db[m].to_numpy(float)
                        keep = ok & ~np.isnan(xa - xb)
                        cond = "no crash"
                    if keep.any():
                        diff, lo, hi = bca_mean_diff(xa[keep], xb[keep], confidence=confidence,
                                                     n_resamples=n_resamples, rng=rng)
                        ma, mb = float(xa[keep].mean()), float(xb[keep].mean())
                    else:
                        diff = lo = hi = ma = mb = math.nan
                    rows.append({**base, "condition": cond, "n_pairs": int(keep.sum()),
                                 "mean_a": ma, "mean_b": mb, "diff": diff, "diff_lo": lo,
                                 "diff_hi": hi, "p_value": math.nan, "a_only": pd.NA,
                                 "b_only": pd.NA})
    cols = ["group", "bin", "a", "b", "metric", "condition", "n_pairs", "mean_a", "mean_b",
            "diff", "diff_lo", "diff_hi", "p_value", "a_only", "b_only"]
    df = pd.DataFrame(rows) if rows else pd.DataFrame({c: [] for c in cols})
    df = df[[c for c in df.columns if c not in cols[2:]] + cols[2:]]
    df["n_pairs"] = df["n_pairs"].astype("int64")
    df["a_only"] = df["a_only"].astype("Int64")
    df["b_only"] = df["b_only"].astype("Int64")
    return df
