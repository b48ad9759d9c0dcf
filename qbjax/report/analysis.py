"""What a report computes from the rollouts beyond the sweep's summary and paired tables.

Error envelopes of the recorded trajectories, success per bin of fault magnitude and onset,
the sensitivity of the RMSE to each uncertain factor, fault-detection figures, and the
held-out before/after comparison of a tuning run. The statistical methods are those of
`qbjax.stats`; every function takes and returns tables (pandas), nothing is drawn here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from qbjax.errors import ConfigError
from qbjax.stats import (
    detection_sample,
    holm,
    kaplan_meier,
    km_median,
    paired_bootstrap,
    sobol_first_order,
    spearman,
    spearman_p,
    wilson_interval,
)
from qbjax.stats.sensitivity import average_ranks
from qbjax.stats.summary import bin_masks, stream_seed


def _quantiles(g: pd.core.groupby.DataFrameGroupBy, col: str) -> pd.DataFrame:
    q = g[col].quantile([0.05, 0.5, 0.95]).unstack()
    q.columns = ["q05", "q50", "q95"]
    q["n"] = g[col].count()
    return q


def mask_after_crash(traces: pd.DataFrame, rollouts: pd.DataFrame) -> pd.DataFrame:
    """Traces with samples after each rollout's crash dropped (a crashed vehicle's frozen
    state says nothing about tracking)."""
    ct = rollouts.set_index(["controller", "rollout"])["crash_time"]
    key = pd.MultiIndex.from_arrays([traces["controller"], traces["rollout"]])
    crash = ct.reindex(key).to_numpy(float)
    crash = np.where(np.isnan(crash), np.inf, crash)
    return traces[traces["t"].to_numpy(float) <= crash + 1e-9]


def error_traces(traces: pd.DataFrame, rollouts: pd.DataFrame, align_onset: bool = False,
                 before: float = 5.0) -> pd.DataFrame:
    """|Position error| of the recorded rollouts, cut at each crash.

    Args:
        traces: the sweep's traces (controller, rollout, t, err).
        rollouts: the rollouts table (crash_time, fault_onset).
        align_onset: time relative to each rollout's own fault onset, on the traces'
            sampling grid (rollouts without a fault are left out), from `before` seconds
            before the onset.

    Returns:
        Columns controller, rollout, t [s], err [m].
    """
    tr = mask_after_crash(traces, rollouts)
    tr = tr[["controller", "rollout", "t", "err"]].copy()
    if align_onset:
        on = rollouts.set_index(["controller", "rollout"])["fault_onset"]
        key = pd.MultiIndex.from_arrays([tr["controller"], tr["rollout"]])
        rel = tr["t"].to_numpy(float) - on.reindex(key).to_numpy(float)
        dt = _sample_step(traces)
        tr["t"] = np.round(rel / dt) * dt
        tr = tr[np.isfinite(tr["t"]) & (tr["t"] >= -before)]
    return tr


def envelope_table(errors: pd.DataFrame) -> pd.DataFrame:
    """5 %, 50 % and 95 % quantiles of |position error| at each time (`error_traces`).

    Returns:
        Columns controller, t, n (rollouts still flying), q05, q50, q95 [m].
    """
    q = _quantiles(errors.groupby(["controller", "t"]), "err").reset_index()
    return q[["controller", "t", "n", "q05", "q50", "q95"]]


def envelope_errors(s, labels: Sequence[str], rollouts: pd.DataFrame | None = None,
                    align_onset: bool = False, before: float = 5.0) -> dict:
    """Each controller's error envelope from the folder's envelope table, as matrices.

    Args:
        s: the loaded folder (`qbjax.sweep.folder.SweepResult` with an envelope).
        labels: the controllers.
        rollouts: the rollouts to keep (default: all); with `align_onset`, their own fault
            onsets (rollouts without a fault are left out).
        align_onset: time relative to each rollout's fault onset, on the envelope's
            sampling grid, from `before` seconds before the onset.

    Returns:
        label -> (t (samples,) [s], rollout indices (n,), E (n, samples) [m], NaN where a
        rollout is not flying: crashed, or outside its flight once aligned).
    """
    out = {}
    for lab in labels:
        m = s.envelope_matrix(lab)
        if m is None:
            continue
        t, ids, E = m
        if rollouts is not None:
            rr = rollouts[rollouts["controller"] == lab]
            keep = np.isin(ids, rr["rollout"].to_numpy())
            ids, E = ids[keep], E[keep]
        if align_onset:
            on = (rollouts if rollouts is not None else s.rollouts)
            on = on[on["controller"] == lab].set_index("rollout")["fault_onset"]
            onset = on.reindex(ids).to_numpy(float)
            ok = np.isfinite(onset)
            ids, E, onset = ids[ok], E[ok], onset[ok]
            dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
            off = np.round(onset / dt).astype(np.int64)
            k0 = -int(round(before / dt))
            k1 = t.size - 1 - (int(off.min()) if off.size else 0)
            ks = np.arange(k0, max(k1, k0) + 1)
            J = ks[None, :] + off[:, None]
            valid = (J >= 0) & (J < t.size)
            E = np.where(valid, E[np.arange(len(ids))[:, None], np.clip(J, 0, t.size - 1)],
                         np.float32(np.nan))
            t = ks * dt
        out[lab] = (t, ids, E)
    return out


def matrix_envelope_table(mats: Mapping[str, tuple]) -> pd.DataFrame:
    """5 %, 50 % and 95 % quantiles of |position error| at each time, over the rollouts
    still flying (`envelope_errors`); the columns of `envelope_table`."""
    import warnings

    frames = []
    for lab, (t, _, E) in mats.items():
        n = np.sum(~np.isnan(E), axis=0)
        with warnings.catch_warnings():  # times at which no rollout flies: NaN quantiles
            warnings.simplefilter("ignore", RuntimeWarning)
            q = np.nanquantile(E.astype(np.float64), [0.05, 0.5, 0.95], axis=0)
        frames.append(pd.DataFrame({"controller": lab, "t": t, "n": n.astype(np.int64),
                                    "q05": q[0], "q50": q[1], "q95": q[2]})[n > 0])
    cols = ["controller", "t", "n", "q05", "q50", "q95"]
    return (pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=cols))


def matrix_per_rollout(mats: Mapping[str, tuple], rollouts: pd.DataFrame):
    """label -> the (t, err, crashed) of each rollout in `mats` (`per_rollout`)."""
    crashed = rollouts.set_index(["controller", "rollout"])["crashed"]
    out = {}
    for lab, (t, ids, E) in mats.items():
        rows = []
        for rid, e in zip(ids, E, strict=True):
            m = ~np.isnan(e)
            rows.append((t[m], e[m].astype(float), bool(crashed.get((lab, rid), False))))
        out[lab] = rows
    return out


def per_rollout(errors: pd.DataFrame, rollouts: pd.DataFrame, labels: Sequence[str]):
    crashed = rollouts.set_index(["controller", "rollout"])["crashed"]
    return {lab: [(g["t"].to_numpy(float), g["err"].to_numpy(float),
                   bool(crashed.get((lab, rid), False)))
                  for rid, g in errors[errors["controller"] == lab].groupby("rollout")]
            for lab in labels}


def _sample_step(traces: pd.DataFrame) -> float:
    t = np.unique(traces["t"].to_numpy(float))
    return float(np.median(np.diff(t))) if t.size > 1 else 1.0


def fault_rows(rollouts: pd.DataFrame) -> pd.DataFrame:
    """Rollouts whose scenario has a fault (a rotor and a finite onset)."""
    r = rollouts
    return r[(r["fault_rotor"].to_numpy() > 0) & np.isfinite(r["fault_onset"].to_numpy(float))]


def binned_success(rollouts: pd.DataFrame, labels: Sequence[str], column: str,
                   edges: Sequence[float], confidence: float = 0.95) -> pd.DataFrame:
    """Success rate per bin of one column, with Wilson intervals.

    Bins follow the sweep's summary groups (`qbjax.stats.group_bins`): half open
    ``[lo, hi)`` except the last, which includes its upper edge; empty bins are kept as
    rows with n = 0.

    Returns:
        One row per (controller, bin): controller, lo, hi, n, k, rate, rate_lo, rate_hi.
    """
    rows = []
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        for j, m in enumerate(bin_masks(d[column].to_numpy(float), edges)):
            lo, hi = float(edges[j]), float(edges[j + 1])
            n = int(m.sum())
            k = int(d["success"].to_numpy(bool)[m].sum())
            wl, wh = wilson_interval(k, n, confidence)
            rows.append({"controller": lab, "lo": lo, "hi": hi, "n": n, "k": k,
                         "rate": k / n if n else math.nan, "rate_lo": wl, "rate_hi": wh})
    return pd.DataFrame(rows)


def success_grid(rollouts: pd.DataFrame, labels: Sequence[str], xcol: str,
                 xedges: Sequence[float], ycol: str, yedges: Sequence[float],
                 confidence: float = 0.95) -> tuple[dict, pd.DataFrame]:
    """Success rate over the cells of two columns' bins (same bin convention).

    Returns:
        ``(grids, table)``: label -> (x_edges, y_edges, rate (a, b), n (a, b)) for
        `qbjax.report.figures.sweep.heatmap_figure`, and the long table (one row per cell, with
        Wilson intervals).
    """
    grids, rows = {}, []
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        if d.empty:
            continue
        mx = bin_masks(d[xcol].to_numpy(float), xedges)
        my = bin_masks(d[ycol].to_numpy(float), yedges)
        succ = d["success"].to_numpy(bool)
        rate = np.full((len(mx), len(my)), np.nan)
        n = np.zeros((len(mx), len(my)), int)
        for i, a in enumerate(mx):
            for j, b in enumerate(my):
                m = a & b
                n[i, j] = int(m.sum())
                k = int(succ[m].sum())
                rate[i, j] = k / n[i, j] if n[i, j] else np.nan
                wl, wh = wilson_interval(k, int(n[i, j]), confidence)
                rows.append({"controller": lab, f"{xcol}_lo": xedges[i],
                             f"{xcol}_hi": xedges[i + 1], f"{ycol}_lo": yedges[j],
                             f"{ycol}_hi": yedges[j + 1], "n": int(n[i, j]), "k": k,
                             "rate": rate[i, j], "rate_lo": wl, "rate_hi": wh})
        grids[lab] = (np.asarray(xedges, float), np.asarray(yedges, float), rate, n)
    return grids, pd.DataFrame(rows)


def auto_edges(values: np.ndarray, support: tuple[float, float] | None, n_bins: int
                ) -> list[float]:
    lo, hi = (support if support is not None and all(map(math.isfinite, support))
              else (float(np.nanmin(values)), float(np.nanmax(values))))
    if hi <= lo:
        return [lo, hi]
    return [float(x) for x in np.round(np.linspace(lo, hi, n_bins + 1), 10)]


def group_edges(study, by: tuple[str, ...]):
    for g in study.groups:
        if tuple(g.by) == by and all(b is not None for b in g.bins):
            return [list(b) for b in g.bins]
    return None


SENSITIVITY_EXCLUDE = ("fault_rotor", "fault_shape")
"""Categorical factors: a rank correlation with them means nothing."""


def varied_factors(rollouts: pd.DataFrame, study) -> list[str]:
    """Scenario columns that take more than one value (the study's uncertain factors)."""
    from qbjax.study import factor_columns

    first = rollouts[rollouts["controller"] == rollouts["controller"].iloc[0]]
    out = []
    for c in factor_columns(study):
        if c in SENSITIVITY_EXCLUDE or c not in first.columns:
            continue
        if not pd.api.types.is_numeric_dtype(first[c]):
            continue
        v = first[c].to_numpy(float)
        v = v[np.isfinite(v)]
        if v.size == len(first) and np.unique(v).size > 1:
            out.append(c)
    return out


CIRCULAR_SUFFIX = "_phase"
"""Factors whose name ends so are angles [rad] (gust and gyroscopic phases): a rank
correlation with the angle itself means nothing (0 and 2 pi are the same phase), so they
enter the rank correlation as their sine and cosine."""


def sensitivity_terms(factors: Sequence[str]) -> list[tuple[str, str, Any]]:
    """``(term, factor, transform)`` per rank-correlation term: a circular factor gives
    ``<f> sin`` and ``<f> cos``, any other itself."""
    out = []
    for f in factors:
        if f.endswith(CIRCULAR_SUFFIX):
            out += [(f"{f} sin", f, np.sin), (f"{f} cos", f, np.cos)]
        else:
            out.append((f, f, None))
    return out


def _outcome(d: pd.DataFrame, metric: str) -> np.ndarray:
    """`metric` with a crash (or a missing value) as +inf: worse than any flight."""
    y = d[metric].to_numpy(float).copy()
    y[d["crashed"].to_numpy(bool) | np.isnan(y)] = np.inf
    return y


def sensitivity_table(rollouts: pd.DataFrame, labels: Sequence[str], factors: Sequence[str],
                      confidence: float = 0.95, metric: str = "rmse", alpha: float = 0.05,
                      n_resamples: int = 300, seed: int = 0) -> pd.DataFrame:
    """Rank correlation of `metric` with each factor, per controller, with Holm's
    multiplicity control, and first-order Sobol indices beside it.

    A crashed rollout's metric ranks above every crash-free one (its outcome is worse than
    any flight that stayed up), so both measures speak of crashes too. Circular factors
    (`CIRCULAR_SUFFIX`) enter the rank correlation as sine and cosine (two terms); the
    Sobol index needs no such care (it bins the factor). The p-values of every term of
    every controller form one family: ``p_holm`` is Holm-adjusted over all of them, and
    ``significant`` is ``p_holm < alpha`` (family-wise error rate alpha). The Sobol index
    is that of the rank of the metric (crash = worst rank): the share of its variance
    explained by the factor alone (`qbjax.stats.sobol_first_order`, bootstrap interval).

    Returns:
        Columns controller, factor, term, rho, rho_lo, rho_hi, p, p_holm, significant,
        sobol, sobol_lo, sobol_hi (the same for both terms of a circular factor), n,
        crashed.
    """
    terms = sensitivity_terms(factors)
    rows = []
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        y = _outcome(d, metric)
        yr = average_ranks(y) / max(len(y), 1)
        crashed = int(d["crashed"].to_numpy(bool).sum())
        sob = {}
        for f in factors:
            sob[f] = sobol_first_order(d[f].to_numpy(float), yr, confidence=confidence,
                                       n_resamples=n_resamples, rng=stream_seed(seed, lab, f))
        for term, f, tf in terms:
            x = d[f].to_numpy(float)
            x = tf(x) if tf is not None else x
            rho, lo, hi = spearman(x, y, confidence)
            rows.append({"controller": lab, "factor": f, "term": term, "rho": rho,
                         "rho_lo": lo, "rho_hi": hi, "p": spearman_p(rho, len(d)),
                         "sobol": sob[f][0], "sobol_lo": sob[f][1], "sobol_hi": sob[f][2],
                         "n": len(d), "crashed": crashed})
    cols = ["controller", "factor", "term", "rho", "rho_lo", "rho_hi", "p", "p_holm",
            "significant", "sobol", "sobol_lo", "sobol_hi", "n", "crashed"]
    df = pd.DataFrame(rows, columns=[c for c in cols if c not in ("p_holm", "significant")])
    df["p_holm"] = holm(df["p"].to_numpy(float)) if len(df) else []
    df["significant"] = df["p_holm"].to_numpy(float) < alpha
    return df[cols]


FDD_TIME = "ctrl_fdd_time"


FDD_ROTOR = "ctrl_fdd_rotor"


def fdd_tables(rollouts: pd.DataFrame, labels: Sequence[str], confidence: float = 0.95
               ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Detection figures of every controller that records FDD diagnostics.

    Definitions follow `qbjax.core.controllers.fdd.detection_report`: a detection at or after
    the onset counts, with delay ``t_detect - onset``; a detection before the onset, or any
    detection in a flight without a fault, is a false alarm; a detection is correctly
    isolated when the flagged rotor is the faulty one.

    Returns:
        ``(summary, delays)``: per controller n_fault, detected (count, rate, Wilson
        interval), never_detected (faulty flights without a detection before they stopped
        flying, censored there), the Kaplan-Meier median delay with its Brookmeyer-Crowley
        interval (``delay_km_median``; inf: not reached), the median and p95 of the
        detected delays alone (``_detected``: conditional on a detection), n_no_fault,
        false alarms (count, rate, Wilson interval), correct isolation rate; and one row
        per detected faulty rollout (controller, rollout, delay, fault_k, fault_onset).
    """
    rows, delays = [], []
    if FDD_TIME not in rollouts.columns:
        return pd.DataFrame(rows), pd.DataFrame(delays)
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        tdet = d[FDD_TIME].to_numpy(float)
        if d.empty or np.isnan(tdet).all():
            continue  # this controller has no FDD
        onset = d["fault_onset"].to_numpy(float)
        faulty = (d["fault_rotor"].to_numpy() > 0) & np.isfinite(onset)
        faulty &= d["fault_k"].to_numpy(float) > 0
        det = np.isfinite(tdet)
        after = det & faulty & (tdet >= onset)
        false = det & (~faulty | (tdet < onset))
        nf, nn = int(faulty.sum()), int((~faulty).sum())
        delay = (tdet - onset)[after]
        iso = math.nan
        if FDD_ROTOR in d.columns and after.any():
            iso = float(np.mean(d[FDD_ROTOR].to_numpy()[after] == d["fault_rotor"].to_numpy()
                                [after]))
        tt, ev, _ = detection_sample(d)
        med, mlo, mhi = km_median(kaplan_meier(tt, ev, confidence))
        dl, dh = wilson_interval(int(after.sum()), nf, confidence)
        fl, fh = wilson_interval(int(false.sum()), len(d), confidence)
        rows.append({"controller": lab, "n": len(d), "n_fault": nf, "detected": int(after.sum()),
                     "detection_rate": after.sum() / nf if nf else math.nan,
                     "detection_lo": dl, "detection_hi": dh,
                     "never_detected": int((~ev).sum()),
                     "delay_km_median": med, "delay_km_median_lo": mlo,
                     "delay_km_median_hi": mhi,
                     "delay_median_detected": float(np.median(delay)) if delay.size
                     else math.nan,
                     "delay_p95_detected": float(np.quantile(delay, 0.95)) if delay.size
                     else math.nan,
                     "n_no_fault": nn, "false_alarms": int(false.sum()),
                     "false_alarm_rate": false.sum() / len(d), "false_alarm_lo": fl,
                     "false_alarm_hi": fh, "isolation_rate": iso})
        delays.append(pd.DataFrame({"controller": lab, "rollout": d["rollout"].to_numpy()[after],
                                    "delay": delay, "fault_k": d["fault_k"].to_numpy()[after],
                                    "fault_onset": onset[after]}))
    return pd.DataFrame(rows), (pd.concat(delays, ignore_index=True) if delays
                                else pd.DataFrame(columns=["controller", "rollout", "delay",
                                                           "fault_k", "fault_onset"]))


def gains_table(gains: Mapping[str, Mapping[str, Any]]) -> pd.DataFrame:
    """Gain values side by side: one row per gain entry (field and index), one column per
    set (default or start, tuned, baseline)."""
    rows: dict[tuple[str, str], dict[str, float]] = {}
    for label, g in gains.items():
        for field, v in g.items():
            flat = np.ravel(np.asarray(v, dtype=float))
            for i, x in enumerate(flat):
                rows.setdefault((field, str(i + 1) if flat.size > 1 else ""), {})[label] = x
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index = pd.MultiIndex.from_tuples(df.index, names=["gain", "entry"])
    return df[[c for c in gains if c in df.columns]]


def compare_heldout(heldout: pd.DataFrame, a: str, b: str) -> dict[str, Any]:
    """`qbjax.tune.compare` when its `cost` column is there, else the RMSE and crash
    figures by the same conventions."""

    A = heldout[heldout["gains"] == a].sort_values("scenario")
    B = heldout[heldout["gains"] == b].sort_values("scenario")
    if not np.array_equal(A["scenario"].to_numpy(), B["scenario"].to_numpy()):
        raise ConfigError(f"heldout: gains {a!r} and {b!r} did not fly the same scenarios")
    ra, rb = A["rmse"].to_numpy(float), B["rmse"].to_numpy(float)
    ca, cb = A["crashed"].to_numpy(bool), B["crashed"].to_numpy(bool)
    both = ~ca & ~cb
    n = len(A)
    ci = paired_bootstrap({"a": (ra, (~ca).astype(float)), "b": (rb, (~cb).astype(float)),
                           "d": (rb - ra, both.astype(float))}, n_resamples=2000, rng=0)

    def mean(x, m):
        return float(x[m].mean()) if m.any() else math.nan

    wa, wb = wilson_interval(int(ca.sum()), n), wilson_interval(int(cb.sum()), n)
    return {"n": n, "a": a, "b": b, "rmse_a": mean(ra, ~ca), "rmse_a_lo": ci["a"][0],
            "rmse_a_hi": ci["a"][1], "rmse_b": mean(rb, ~cb), "rmse_b_lo": ci["b"][0],
            "rmse_b_hi": ci["b"][1], "d_rmse": mean(rb - ra, both), "d_rmse_lo": ci["d"][0],
            "d_rmse_hi": ci["d"][1], "crash_a": float(ca.mean()), "crash_a_lo": wa[0],
            "crash_a_hi": wa[1], "crash_b": float(cb.mean()), "crash_b_lo": wb[0],
            "crash_b_hi": wb[1],
            "b_better_rmse": float(np.mean(rb[both] < ra[both])) if both.any() else math.nan}
