"""Robustness statistics of a sweep (host side): intervals, tail risk, paired comparisons.

Primitives: `wilson_interval` (a success rate), `bootstrap_ci` (any statistic of a sample,
percentile method), `cvar` (conditional value at risk, the mean of the worst tail) and
`paired_bootstrap` (several statistics of the same resampled scenarios, so that
differences between controllers flown on the same scenarios keep their pairing).

`summarize` and `paired_table` turn a rollouts table into the summary and the
paired-differences tables of a results folder.

Conventions. Tracking statistics (RMSE, maximum error, post-fault figures, recovery,
effort) are taken over the crash-free rollouts: a crashed flight has no meaningful error
after the crash, and its share is the crash rate. Bootstrap resamples scenarios: a
resampled mean over crash-free rollouts is the ratio ``sum(x w) / sum(w)`` of the resampled
values x and crash-free flags w. Paired differences use the scenarios both controllers flew
crash-free (success differences use all scenarios).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from statistics import NormalDist

import numpy as np
import pandas as pd


def _z(confidence: float) -> float:
    return NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (no continuity correction).

    Args:
        successes: number of successes k.
        n: number of trials.
        confidence: two-sided level.

    Returns:
        ``(low, high)``; ``(nan, nan)`` when n is 0.

    References:
        E. B. Wilson, "Probable inference, the law of succession, and statistical
        inference", JASA 22 (1927) 209-212.

    Example:
        >>> lo, hi = wilson_interval(9, 10)
        >>> round(lo, 4), round(hi, 4)
        (0.5958, 0.9821)
    """
    if n <= 0:
        return math.nan, math.nan
    z = _z(confidence)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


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


# --- Tables of a sweep -----------------------------------------------------------------

TRACKING = ("rmse", "max_err", "pf_rmse", "pf_max_err", "recovery_time", "effort", "sat_time")
PAIRED_METRICS = ("success", "rmse", "max_err", "pf_rmse", "effort")


def _seed(*parts) -> list[int]:
    return [zlib.crc32("|".join(map(str, parts)).encode()) & 0x7FFFFFFF]


def _q(x: np.ndarray, q: float) -> float:
    x = x[~np.isnan(x)]
    if not x.size:
        return math.nan
    with np.errstate(invalid="ignore"):  # inf (e.g. "never detected") next to inf
        v = float(np.quantile(x, q))
    return float(np.quantile(x, q, method="nearest")) if math.isnan(v) else v


def _mean(x: np.ndarray) -> float:
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else math.nan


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


def summarize(rollouts: pd.DataFrame, labels: Sequence[str], *, groups=(),
              confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0,
              baseline: str | None = None) -> pd.DataFrame:
    """The summary table: one row per (group, bin, controller).

    Columns: n, n_success, success_rate with Wilson ``success_lo/hi``, crash_rate,
    n_crash_free; over crash-free rollouts: rmse mean with bootstrap ``rmse_mean_lo/hi``,
    median, p95 and CVaR95; max error median, p95 and max; post-fault RMSE and peak error;
    recovery time median and p95; effort and saturation time means; the median of every
    numeric ``ctrl_*`` diagnostic and the rate of every boolean one (over the controllers
    that report it); and against the baseline controller (default: the first) the
    paired differences ``d_success`` and ``d_rmse`` (this minus baseline) with bootstrap
    intervals. Group bounds are in ``<column>_lo/_hi`` (or ``<column>`` for value groups).

    Args:
        rollouts: the rollouts table (with its ``success`` column).
        labels: controllers in study order.
        groups: `qbjax.config.GroupSpec` entries.
        confidence: interval level.
        n_resamples: bootstrap resamples.
        seed: seeds the bootstrap (each cell draws from its own seeded stream).
        baseline: controller the differences are taken against.
    """
    baseline = baseline or labels[0]
    ctrl_cols = [c for c in rollouts.columns if c.startswith("ctrl_")]
    ctrl_flags = [c for c in ctrl_cols if pd.api.types.is_bool_dtype(rollouts[c])]
    ctrl_nums = [c for c in ctrl_cols if c not in ctrl_flags
                 and pd.api.types.is_numeric_dtype(rollouts[c])]
    rows = []
    for gname, blabel, bounds, sub in _iter_groups(rollouts, groups):
        per = _by_controller(sub, labels)
        base = per[baseline]
        for c in labels:
            d = per[c]
            n = len(d)
            if n == 0:
                continue
            ok = ~d["crashed"].to_numpy(bool)
            succ = d["success"].to_numpy(bool)
            k = int(succ.sum())
            lo, hi = wilson_interval(k, n, confidence)
            row = {"controller": c, "group": gname, "bin": blabel, **bounds, "n": n,
                   "n_success": k, "success_rate": k / n, "success_lo": lo, "success_hi": hi,
                   "crash_rate": float((~ok).mean()), "n_crash_free": int(ok.sum())}
            rm = d["rmse"].to_numpy(float)[ok]
            row["rmse_mean"] = _mean(rm)
            cis = paired_bootstrap({"rmse": (d["rmse"].to_numpy(float), ok.astype(float))},
                                   confidence=confidence, n_resamples=n_resamples,
                                   rng=_seed(seed, gname, blabel, c, "rmse"))
            row["rmse_mean_lo"], row["rmse_mean_hi"] = cis["rmse"]
            row["rmse_median"] = _q(rm, 0.5)
            row["rmse_p95"] = _q(rm, 0.95)
            row["rmse_cvar95"] = cvar(rm, 0.95)
            me = d["max_err"].to_numpy(float)[ok]
            row["max_err_median"] = _q(me, 0.5)
            row["max_err_p95"] = _q(me, 0.95)
            row["max_err_max"] = float(np.nanmax(me)) if me.size else math.nan
            pr = d["pf_rmse"].to_numpy(float)[ok]
            row["pf_rmse_mean"] = _mean(pr)
            row["pf_rmse_median"] = _q(pr, 0.5)
            pm = d["pf_max_err"].to_numpy(float)[ok]
            row["pf_max_err_median"] = _q(pm, 0.5)
            row["pf_max_err_p95"] = _q(pm, 0.95)
            rt = d["recovery_time"].to_numpy(float)[ok]
            row["recovery_time_median"] = _q(rt, 0.5)
            row["recovery_time_p95"] = _q(rt, 0.95)
            row["effort_mean"] = _mean(d["effort"].to_numpy(float)[ok])
            row["sat_time_mean"] = _mean(d["sat_time"].to_numpy(float)[ok])
            for cc in ctrl_nums:
                row[f"{cc}_median"] = _q(d[cc].to_numpy(float, na_value=np.nan), 0.5)
            for cc in ctrl_flags:
                v = d[cc].dropna()
                row[f"{cc}_rate"] = float(v.astype(bool).mean()) if len(v) else math.nan
            row["baseline"] = baseline
            if c == baseline or len(base) != n:
                row.update(d_success=0.0 if c == baseline else math.nan, d_success_lo=math.nan,
                           d_success_hi=math.nan, d_rmse=0.0 if c == baseline else math.nan,
                           d_rmse_lo=math.nan, d_rmse_hi=math.nan)
            else:
                diff = _paired(d, base, confidence, n_resamples,
                               _seed(seed, gname, blabel, c, baseline, "d"))
                row.update(d_success=diff["success"][0], d_success_lo=diff["success"][1],
                           d_success_hi=diff["success"][2], d_rmse=diff["rmse"][0],
                           d_rmse_lo=diff["rmse"][1], d_rmse_hi=diff["rmse"][2])
            rows.append(row)
    return pd.DataFrame(rows)


def _paired(a: pd.DataFrame, b: pd.DataFrame, confidence, n_resamples, rng,
            metrics: Sequence[str] = ("success", "rmse")) -> dict[str, tuple]:
    """(diff, lo, hi, n_pairs) of a - b for each metric over the same scenarios."""
    ok = ~a["crashed"].to_numpy(bool) & ~b["crashed"].to_numpy(bool)
    vals, point = {}, {}
    for m in metrics:
        if m == "success":
            x = a["success"].to_numpy(float) - b["success"].to_numpy(float)
            w = np.ones_like(x)
        else:
            x = a[m].to_numpy(float) - b[m].to_numpy(float)
            w = (ok & ~np.isnan(x)).astype(float)
        vals[m] = (x, w)
        point[m] = (float((x * w)[w > 0].sum() / w.sum()) if w.sum() else math.nan,
                    int(w.sum()))
    cis = paired_bootstrap(vals, confidence=confidence, n_resamples=n_resamples, rng=rng)
    return {m: (point[m][0], *cis[m], point[m][1]) for m in metrics}


def paired_table(rollouts: pd.DataFrame, labels: Sequence[str], *, groups=(),
                 confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0
                 ) -> pd.DataFrame:
    """Paired differences between every two controllers, per (group, bin) and metric.

    Columns: group, bin, a, b, metric, n_pairs, mean_a, mean_b, diff (mean of a - b over
    the pairs) with bootstrap ``diff_lo/hi``; for success also ``a_only`` and ``b_only``
    (scenarios only a, or only b, succeeded: McNemar's discordant counts).
    """
    rows = []
    metrics = [m for m in PAIRED_METRICS if m == "success" or m in rollouts.columns]
    for gname, blabel, bounds, sub in _iter_groups(rollouts, groups):
        per = _by_controller(sub, labels)
        for i, a in enumerate(labels):
            for b in labels[i + 1:]:
                da, db = per[a], per[b]
                if len(da) == 0 or len(da) != len(db):
                    continue
                diff = _paired(da, db, confidence, n_resamples,
                               _seed(seed, gname, blabel, a, b, "pairs"), metrics)
                ok = ~da["crashed"].to_numpy(bool) & ~db["crashed"].to_numpy(bool)
                for m in metrics:
                    d, lo, hi, npairs = diff[m]
                    if m == "success":
                        sa, sb = da["success"].to_numpy(bool), db["success"].to_numpy(bool)
                        ma, mb = float(sa.mean()), float(sb.mean())
                        extra = {"a_only": int((sa & ~sb).sum()), "b_only": int((~sa & sb).sum())}
                    else:
                        xa, xb = da[m].to_numpy(float), db[m].to_numpy(float)
                        keep = ok & ~np.isnan(xa - xb)
                        ma = float(xa[keep].mean()) if keep.any() else math.nan
                        mb = float(xb[keep].mean()) if keep.any() else math.nan
                        extra = {"a_only": pd.NA, "b_only": pd.NA}
                    rows.append({"group": gname, "bin": blabel, **bounds, "a": a, "b": b,
                                 "metric": m, "n_pairs": npairs, "mean_a": ma, "mean_b": mb,
                                 "diff": d, "diff_lo": lo, "diff_hi": hi, **extra})
    cols = ["group", "bin", "a", "b", "metric", "n_pairs", "mean_a", "mean_b", "diff",
            "diff_lo", "diff_hi", "a_only", "b_only"]
    df = pd.DataFrame(rows) if rows else pd.DataFrame({c: [] for c in cols})
    df = df[[c for c in df.columns if c not in cols[2:]] + cols[2:]]
    df["n_pairs"] = df["n_pairs"].astype("int64")
    df["a_only"] = df["a_only"].astype("Int64")
    df["b_only"] = df["b_only"].astype("Int64")
    return df
