"""Censored times (time to an event that may not happen before the flight ends): the
Kaplan-Meier estimate with its median (Brookmeyer-Crowley) and pointwise values, and the
samples a rollouts table gives for recovery, detection and crash."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pandas as pd

from qbjax.stats.intervals import (
    normal_quantile,
    wilson_interval,
)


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
        z = normal_quantile(confidence)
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


RECOVERED_TOL = 1e-4
"""[s] Slack of the "error still above tolerance at the end" test when the control period
is not known (the rollout's times are multiples of a control period of 1 ms or more)."""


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
