"""Reports for papers: the figures and tables of a sweep or tuning results folder.

    qbjax report results/fault15                  # -> results/reports/fault15/
    report = qbjax.report.build_report("results/fault15", formats=("png",))

A report folder holds::

    report.html           one self-contained page: figures (embedded PNG), tables, the
                          resolved config and the manifest, to share a study as one file
    report.md             the same page in Markdown, linking the files below
    report.json           what was written, and why any figure or table was left out
    figures/<name>.png, .pdf
    tables/<name>.md, .tex (booktabs), .csv (full precision)

Figures of a sweep (each drawn only when the study holds what it needs; otherwise the
report says why in its place):

    error_envelope         |position error| over time per controller: median and 5-95 %
                           band of the recorded rollouts (traces.parquet), fault onset
                           marked; a crashed rollout leaves the envelope at its crash
    error_envelope_onset   the same against time since the fault onset (onsets that vary)
    rmse_distribution      RMSE per controller over the crash-free rollouts (box and dots)
    success_overall        success rate (Wilson) and mean RMSE conditional on no crash
                           (BCa bootstrap), the crash rate beside it, per controller
    success_vs_magnitude   success rate per fault-magnitude bin, Wilson intervals, n per bin
    success_heatmap        success rate over fault magnitude x onset, per controller; every
                           cell prints its n, cells under ``min_n`` rollouts are grey
    sensitivity            Spearman rank correlation of RMSE with every factor that varies
                           (a crash ranks as the worst RMSE; phases as sine and cosine;
                           Holm-corrected over the table) beside the first-order Sobol
                           index of the RMSE's rank
    fdd_delay              detection delays of the FDD (the AFTC's ``ctrl_fdd_*`` columns)

Tables: ``windows_x/y/z`` (the thesis' layout of Tables 4-1..4-3 and 5-1..5-3: per-window
mean and variance of one axis, the reference and each controller), ``robustness`` (per
controller: success and crash rates, RMSE conditional on no crash and the unconditional
RMSE risk with a crash as the worst outcome, recovery counts and Kaplan-Meier median,
differences to the baseline) and one per summary group (``robustness_<group>``, with n in
every row), ``paired`` (differences of every two controllers on the same scenarios:
Newcombe / McNemar for success, BCa for metrics), ``time_to_event`` (recovery, crash and
detection as censored times), ``sensitivity``, ``sobol``, ``success_by_fault_k``,
``success_grid``, ``fdd`` and ``envelope`` (the quantiles drawn). The statistical
conventions are those of `qbjax.stats`.

A tuning folder (what `qbjax tune` writes: ``history.parquet``, and with ``--baseline`` and
``--test`` also ``baseline_history.parquet``, ``heldout.parquet`` and
``heldout_summary.csv``) gives the history figure (``tuning_history``), the before/after
table on the held-out test set (``before_after``) and the gains side by side (``gains``).

Writing is atomic: the report is built in a temporary folder beside the target and moved
into place, so a failed report leaves nothing behind and an old report stays whole until
the new one replaces it. A results folder that lacks a file the report needs is a
`ConfigError` naming the file, raised before anything is written.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import math
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from qbjax import atomic
from qbjax import report_figures as rf
from qbjax import tables as T
from qbjax.errors import ConfigError

SWEEP_FILES = ("config.resolved.yaml", "manifest.json", "rollouts.parquet", "summary.parquet",
               "paired.parquet")
"""Files every sweep report reads (``traces.parquet`` too when the study recorded any)."""

ROLLOUT_COLUMNS = ("controller", "rollout", "crashed", "crash_time", "rmse", "max_err",
                   "success", "fault_rotor", "fault_k", "fault_onset")
"""Rollouts columns the report cannot do without."""

TUNING_HISTORY = ("history.parquet", "history.csv")
FIGURE_FORMATS = ("png", "pdf")

NAMES = {"flc": "FLC", "flc_att": "FLC (attitude loop)", "smc": "SMC", "bsc": "BSC",
         "pftc": "PFTC", "aftc": "AFTC", "aftc_oracle": "AFTC (oracle)"}
"""Display names of the registered controllers (others print their label upper-cased)."""

FACTOR_NAMES = {
    "p_m": "mass m", "p_Jx": "inertia Jx", "p_Jy": "inertia Jy", "p_Jz": "inertia Jz",
    "p_l": "arm l", "p_Ka": "PWM gain Ka", "p_omega_act": "actuator ω", "p_c": "yaw gain c",
    "p_Jr": "rotor inertia Jr", "p_dx": "drag dx", "p_dy": "drag dy", "p_dz": "drag dz",
    "p_dtheta": "drag dθ", "p_dphi": "drag dφ", "p_dpsi": "drag dψ", "p_F_max": "F max",
    "p_g": "gravity g", "noise_delay": "sensor delay", "dist_gyro_mean": "gyro Ω mean",
    "dist_gyro_amp": "gyro Ω amplitude", "dist_gyro_freq": "gyro Ω frequency",
    "dist_gyro_phase": "gyro Ω phase", "fault_k": "fault magnitude k",
    "fault_onset": "fault onset", "fault_ramp": "fault ramp", "fault_period": "fault period",
    "fault_duty": "fault duty",
}
"""Rollouts factor column -> the name a figure prints (others print the column name)."""

MIN_CELL_N = 20
"""Fewest rollouts a heat-map cell needs to be coloured as a rate (a Wilson interval on
fewer spans tens of percentage points)."""

SENSITIVITY_EXCLUDE = ("fault_rotor", "fault_shape")
"""Categorical factors: a rank correlation with them means nothing."""


@dataclasses.dataclass
class Report:
    """A written report.

    Attributes:
        folder: the report folder.
        kind: "sweep" or "tuning".
        files: every file written, relative to `folder`.
        figures: figure name -> caption, for those drawn.
        tables: table name -> caption.
        notes: figure or table name -> why it was left out.
    """

    folder: Path
    kind: str
    files: list[str]
    figures: dict[str, str]
    tables: dict[str, str]
    notes: dict[str, str]


def default_out(results: str | os.PathLike) -> Path:
    """Where a report goes by default: next to the results it reads, ``<results>/report``
    (``results/fault15`` -> ``results/fault15/report``), so that reporting one study never
    replaces another's (or the committed) report; ``--out`` chooses any other folder."""
    return Path(results).resolve() / "report"


def display_names(labels: Sequence[str]) -> dict[str, str]:
    return {lab: NAMES.get(lab, lab.upper()) for lab in labels}


# --- Loading -----------------------------------------------------------------------------


def _missing(folder: Path, name: str, what: str) -> ConfigError:
    return ConfigError(f"{folder / name}: missing; {folder} is not a complete {what} results "
                       f"folder (a report needs {name})")


def _read_table(path: Path) -> pd.DataFrame:
    try:
        return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad input file
        raise ConfigError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None


def _read_text(path: Path, parse):
    try:
        return parse(path.read_text())
    except Exception as exc:  # noqa: BLE001
        raise ConfigError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None


@dataclasses.dataclass
class SweepData:
    """A sweep results folder, read and checked."""

    folder: Path
    rollouts: pd.DataFrame
    summary: pd.DataFrame
    paired: pd.DataFrame
    traces: pd.DataFrame | None
    manifest: dict[str, Any]
    config: dict[str, Any]
    config_text: str
    study: Any  # qbjax.config.Study
    labels: list[str]


def result_kind(folder: str | os.PathLike) -> str:
    """``"sweep"`` or ``"tuning"``: what a results folder holds (ConfigError if neither)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such results folder")
    if any((folder / n).is_file() for n in TUNING_HISTORY):
        return "tuning"
    if any((folder / n).exists() for n in SWEEP_FILES):
        return "sweep"
    raise ConfigError(f"{folder}: neither a sweep results folder (no "
                      f"{', '.join(SWEEP_FILES)}) nor a tuning one (no "
                      f"{' or '.join(TUNING_HISTORY)})")


def load_sweep(folder: str | os.PathLike) -> SweepData:
    """Read a sweep results folder for a report.

    Raises:
        ConfigError: naming the first file (or rollouts column) that is missing or
            unreadable; nothing has been written when it is raised.
    """
    from qbjax.config import parse_study

    folder = Path(folder)
    for name in SWEEP_FILES:
        if not (folder / name).is_file():
            raise _missing(folder, name, "sweep")
    cfg_path = folder / "config.resolved.yaml"
    config_text = cfg_path.read_text()
    config = _read_text(cfg_path, yaml.safe_load)
    if not isinstance(config, Mapping):
        raise ConfigError(f"{cfg_path}: not a study config")
    study = parse_study(config, file=str(cfg_path), base=folder, check_registry=False)
    manifest = _read_text(folder / "manifest.json", json.loads)
    rollouts = _read_table(folder / "rollouts.parquet")
    for c in ROLLOUT_COLUMNS:
        if c not in rollouts.columns:
            raise ConfigError(f"{folder / 'rollouts.parquet'}: no column {c!r}; written by "
                              "another qbjax version? rerun the sweep")
    summary = _read_table(folder / "summary.parquet")
    paired = _read_table(folder / "paired.parquet")
    traces = None
    if study.record.rollouts > 0:
        if not (folder / "traces.parquet").is_file():
            raise _missing(folder, "traces.parquet", "sweep")
        traces = _read_table(folder / "traces.parquet")
    labels = [c.label for c in study.controllers if (rollouts["controller"] == c.label).any()]
    if not labels:
        raise ConfigError(f"{folder / 'rollouts.parquet'}: no rows of the study's controllers")
    return SweepData(folder, rollouts, summary, paired, traces, manifest, config, config_text,
                     study, labels)


# --- Tables the figures draw -------------------------------------------------------------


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


def _per_rollout(errors: pd.DataFrame, rollouts: pd.DataFrame, labels: Sequence[str]):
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
    from qbjax.stats import wilson_interval

    rows = []
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        for j in range(len(edges) - 1):
            lo, hi = float(edges[j]), float(edges[j + 1])
            v = d[column].to_numpy(float)
            last = j == len(edges) - 2
            m = (v >= lo) & ((v <= hi) if last else (v < hi))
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
        `qbjax.report_figures.heatmap_figure`, and the long table (one row per cell, with
        Wilson intervals).
    """
    from qbjax.stats import wilson_interval

    def masks(v, edges):
        out = []
        for j in range(len(edges) - 1):
            last = j == len(edges) - 2
            out.append((v >= edges[j]) & ((v <= edges[j + 1]) if last else (v < edges[j + 1])))
        return out

    grids, rows = {}, []
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        if d.empty:
            continue
        mx = masks(d[xcol].to_numpy(float), xedges)
        my = masks(d[ycol].to_numpy(float), yedges)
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


def _ranks(x: np.ndarray) -> np.ndarray:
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
    from statistics import NormalDist

    x, y = np.asarray(x, float), np.asarray(y, float)
    n = x.size
    if n < 4:
        return math.nan, math.nan, math.nan
    rx, ry = _ranks(x), _ranks(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return math.nan, math.nan, math.nan
    rho = float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))
    rho = min(max(rho, -1.0), 1.0)
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    se = math.sqrt((1 + rho * rho / 2) / (n - 3))
    a = math.atanh(min(max(rho, -0.999999), 0.999999))
    # At |rho| = 1 the clipped atanh can put a bound a rounding step inside rho.
    return rho, min(math.tanh(a - z * se), rho), max(math.tanh(a + z * se), rho)


def varied_factors(rollouts: pd.DataFrame, study) -> list[str]:
    """Scenario columns that take more than one value (the study's uncertain factors)."""
    from qbjax.config import factor_columns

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
    from qbjax.stats import _seed, holm, sobol_first_order

    terms = sensitivity_terms(factors)
    rows = []
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        y = _outcome(d, metric)
        yr = _ranks(y) / max(len(y), 1)
        crashed = int(d["crashed"].to_numpy(bool).sum())
        sob = {}
        for f in factors:
            sob[f] = sobol_first_order(d[f].to_numpy(float), yr, confidence=confidence,
                                       n_resamples=n_resamples, rng=_seed(seed, lab, f))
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
    from qbjax.stats import detection_sample, kaplan_meier, km_median, wilson_interval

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


def fdd_display(fdd: pd.DataFrame, names: Mapping[str, str]) -> pd.DataFrame:
    rows = []
    for _, r in fdd.iterrows():
        rows.append({
            "faulty flights": str(int(r["n_fault"])),
            "detected [%]": T.fmt_ci(r["detection_rate"], r["detection_lo"], r["detection_hi"],
                                     scale=100, decimals=1),
            "never detected": str(int(r["never_detected"])),
            "delay KM median [s]": T.fmt_ci(r["delay_km_median"], r["delay_km_median_lo"],
                                            r["delay_km_median_hi"]),
            "delay p95 | detected [s]": T.fmt_num(r["delay_p95_detected"]),
            "false alarms [%]": T.fmt_ci(r["false_alarm_rate"], r["false_alarm_lo"],
                                         r["false_alarm_hi"], scale=100, decimals=1),
            "correct rotor [%]": T.fmt_fixed(100 * r["isolation_rate"], 1),
        })
    return pd.DataFrame(rows, index=pd.Index([names.get(c, c) for c in fdd["controller"]],
                                             name="controller"))


def time_to_event_table(summary: pd.DataFrame, labels: Sequence[str],
                        names: Mapping[str, str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Recovery, crash and detection as times to an event (the "all" summary rows).

    Returns:
        ``(display, numeric)``: per controller the faulty crash-free flights, how many
        recovered and how many did not (censored at the end of the flight), the
        Kaplan-Meier median recovery time with its Brookmeyer-Crowley interval and the
        fraction recovered by each of `qbjax.stats.RECOVERY_BY` (pointwise log-log
        intervals), the crashes and the median time to crash, and the detection counts
        where there is an FDD. Empty when the summary has no such columns.
    """
    from qbjax.stats import RECOVERY_BY

    s = summary[(summary["group"] == "all") & summary["controller"].isin(labels)]
    if s.empty or "n_recovered" not in s.columns:
        return pd.DataFrame(), pd.DataFrame()
    s = s.set_index("controller").loc[[lab for lab in labels if lab in set(s["controller"])]]
    disp, num = [], []
    for _lab, r in s.iterrows():
        nf = int(r["n_recovered"] + r["n_not_recovered"])
        row = {"faulty, no crash": str(nf), "recovered": str(int(r["n_recovered"])),
               "not recovered": str(int(r["n_not_recovered"])),
               "recovery KM median [s]": T.fmt_ci(r["recovery_km_median"],
                                                  r["recovery_km_median_lo"],
                                                  r["recovery_km_median_hi"])}
        cols = ["n_recovered", "n_not_recovered", "recovery_km_median",
                "recovery_km_median_lo", "recovery_km_median_hi"]
        for t in RECOVERY_BY:
            k = f"recovery_by_{t:g}s"
            if k in r.index:
                row[f"recovered by {t:g} s [%]"] = T.fmt_ci(r[k], r[k + "_lo"], r[k + "_hi"],
                                                           scale=100, decimals=1)
                cols += [k, k + "_lo", k + "_hi"]
        row["crashed"] = str(int(r["n_crash"]))
        row["time to crash KM median [s]"] = T.fmt_ci(r["crash_km_median"],
                                                      r["crash_km_median_lo"],
                                                      r["crash_km_median_hi"])
        cols += ["n_crash", "crash_km_median", "crash_km_median_lo", "crash_km_median_hi"]
        if "n_detected" in r.index and r["n_detected"] == r["n_detected"]:
            row["detected"] = str(int(r["n_detected"]))
            row["never detected"] = str(int(r["n_never_detected"]))
            row["detection KM median [s]"] = T.fmt_ci(r["detect_km_median"],
                                                      r["detect_km_median_lo"],
                                                      r["detect_km_median_hi"])
            cols += ["n_detected", "n_never_detected", "detect_km_median",
                     "detect_km_median_lo", "detect_km_median_hi"]
        disp.append(row)
        num.append({c: r[c] for c in cols})
    idx = pd.Index([names.get(lab, lab) for lab in s.index], name="controller")
    return pd.DataFrame(disp, index=idx).fillna("–"), pd.DataFrame(num, index=idx)


def _auto_edges(values: np.ndarray, support: tuple[float, float] | None, n_bins: int
                ) -> list[float]:
    lo, hi = (support if support is not None and all(map(math.isfinite, support))
              else (float(np.nanmin(values)), float(np.nanmax(values))))
    if hi <= lo:
        return [lo, hi]
    return [float(x) for x in np.round(np.linspace(lo, hi, n_bins + 1), 10)]


def _group_edges(study, by: tuple[str, ...]):
    for g in study.groups:
        if tuple(g.by) == by and all(b is not None for b in g.bins):
            return [list(b) for b in g.bins]
    return None


# --- Writing -----------------------------------------------------------------------------


class _Writer:
    """Collects the report's files, captions and notes in a staging folder."""

    def __init__(self, root: Path, formats: Sequence[str]):
        self.root = root
        self.formats = tuple(formats)
        self.files: list[str] = []
        self.figures: dict[str, str] = {}
        self.tables: dict[str, str] = {}
        self.table_md: dict[str, str] = {}
        self.table_html: dict[str, str] = {}
        self.notes: dict[str, str] = {}
        self.png: dict[str, bytes] = {}
        self.order: list[tuple[str, str]] = []  # ("figure" | "table" | "note", name)

    def _rel(self, p: Path) -> str:
        return str(p.relative_to(self.root))

    def figure(self, name: str, caption: str, make) -> None:
        """Draw a figure (``make()`` returns it) or note why it could not be drawn."""
        try:
            fig = make()
        except rf.NothingToDraw as exc:
            self.note(name, str(exc))
            return
        if "png" not in self.formats:  # the page embeds a PNG even when none is written
            self.png[name] = rf.png_bytes(fig)
        paths = rf.save(fig, self.root / "figures" / name, self.formats)
        self.files += [self._rel(p) for p in paths]
        self.figures[name] = caption
        self.order.append(("figure", name))

    def table(self, name: str, caption: str, display: pd.DataFrame,
              numeric: pd.DataFrame | None = None, latex: bool = True, sig: int = 4,
              sparse: bool = False, show: bool = True) -> None:
        """Write a table as Markdown, LaTeX and CSV (`numeric` at full precision, else the
        display table itself); `show` puts it on the page (else the page links it)."""
        d = self.root / "tables"
        d.mkdir(parents=True, exist_ok=True)
        md = T.to_markdown(display, sig=sig, sparse=sparse, number=T.fmt_sig)
        (d / f"{name}.md").write_text(f"**{caption}**\n\n{md}")
        self.files.append(f"tables/{name}.md")
        if latex:
            tex = T.to_latex(display, sig=sig, caption=caption, label=f"tab:{name}",
                             small=display.shape[1] > 7, number=T.fmt_sig)
            (d / f"{name}.tex").write_text(tex)
            self.files.append(f"tables/{name}.tex")
        csv = numeric if numeric is not None else display
        index = not isinstance(csv.index, pd.RangeIndex)
        csv.to_csv(d / f"{name}.csv", index=index, float_format="%.17g")
        self.files.append(f"tables/{name}.csv")
        self.tables[name] = caption
        self.table_md[name] = md
        self.table_html[name] = _html_table(display, sig)
        self.order.append(("table" if show else "link", name))

    def data(self, name: str, df: pd.DataFrame) -> None:
        """A CSV of the data behind a figure, not shown on the page (9 significant figures:
        beyond the float32 trajectories, a third the size of full precision)."""
        d = self.root / "tables"
        d.mkdir(parents=True, exist_ok=True)
        df.to_csv(d / f"{name}.csv", index=False, float_format="%.9g")
        self.files.append(f"tables/{name}.csv")

    def note(self, name: str, reason: str) -> None:
        self.notes[name] = reason
        self.order.append(("note", name))


def _html_table(df: pd.DataFrame, sig: int) -> str:
    shown = df.copy()
    for c in shown.columns:
        shown[c] = [T._cell(v, sig, T.fmt_sig) for v in shown[c]]
    if not isinstance(shown.index, pd.RangeIndex):
        shown = shown.reset_index()  # index labels as plain columns: one header row
    return shown.to_html(escape=True, border=0, classes="tbl", na_rep="–", index=False)


def _staging(out: Path) -> Path:
    tmp = out.parent / f".{out.name}.tmp{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


def _install(tmp: Path, out: Path) -> None:
    """Move the staged report into place (the old one stays whole until then)."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old{os.getpid()}"
        if old.exists():
            shutil.rmtree(old)
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _check_out(out: Path, results: Path) -> None:
    if out.resolve() == results.resolve():
        raise ConfigError(f"--out: {out} is the results folder itself; choose another")
    if out.exists() and (not out.is_dir() or (any(out.iterdir())
                                              and not (out / "report.json").is_file())):
        raise ConfigError(f"--out: {out} exists and is not a qbjax report folder; choose "
                          "another, or remove it")


def build_report(results: str | os.PathLike, out: str | os.PathLike | None = None,
                 formats: Sequence[str] = FIGURE_FORMATS, min_n: int = MIN_CELL_N) -> Report:
    """Write the report of a sweep or tuning results folder.

    Args:
        results: the results folder.
        out: the report folder (default `default_out`); an older report there is replaced.
        formats: figure formats, of "png" and "pdf".
        min_n: heat-map cells with fewer rollouts are greyed out, not coloured as a rate.

    Returns:
        The `Report`.

    Raises:
        ConfigError: a missing or unreadable input file (named), an unknown format, or an
            `out` that holds something other than a report; nothing is written then.
    """
    results = Path(results)
    formats = tuple(dict.fromkeys(f.strip().lower() for f in formats if f.strip()))
    bad = [f for f in formats if f not in FIGURE_FORMATS]
    if bad or not formats:
        raise ConfigError(f"--formats: expected some of {', '.join(FIGURE_FORMATS)}, got "
                          f"{','.join(formats) or 'nothing'}")
    if int(min_n) < 1:
        raise ConfigError(f"--min-n: must be >= 1, got {min_n}")
    kind = result_kind(results)
    data = load_sweep(results) if kind == "sweep" else load_tuning(results)
    out = Path(out) if out is not None else default_out(results)
    _check_out(out, results)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _staging(out)
    try:
        w = _Writer(tmp, formats)
        if kind == "sweep":
            meta = _sweep_report(data, w, int(min_n))
        else:
            meta = _tuning_report(data, w)
        _write_pages(w, meta, kind)
        _install(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Report(folder=out, kind=kind, files=w.files, figures=w.figures, tables=w.tables,
                  notes=w.notes)


# --- The sweep report --------------------------------------------------------------------


def _sweep_report(s: SweepData, w: _Writer, min_n: int = 20) -> dict[str, Any]:
    from qbjax.core.rollout import reference_rows
    from qbjax.sweep import sim_config

    study, r, labels = s.study, s.rollouts, s.labels
    names = display_names(labels)
    conf = study.stats.confidence
    cl = f"{100 * conf:g} %"
    faults = fault_rows(r)
    n_per = int((r["controller"] == labels[0]).sum())
    onset_vals = faults["fault_onset"].to_numpy(float)
    k_vals = faults["fault_k"].to_numpy(float)

    # Envelopes.
    if s.traces is None or s.traces.empty:
        w.note("error_envelope", "the study recorded no trajectories (record.rollouts: 0); "
               "set record.rollouts to keep a decimated trajectory of the first rollouts")
    else:
        rec_ids = np.unique(s.traces["rollout"].to_numpy())
        rec = r[r["rollout"].isin(rec_ids)]
        rec_f = fault_rows(rec)
        on = rec_f["fault_onset"].to_numpy(float)
        onset = (float(on.min()), float(on.max())) if on.size else None
        crashed = {lab: int(rec.loc[rec["controller"] == lab, "crashed"].sum())
                   for lab in labels}
        errs = error_traces(s.traces, r)
        env = envelope_table(errs)
        few = _per_rollout(errs, r, labels)
        w.data("envelope", env)
        n_rec = len(rec_ids)
        mark = ("" if onset is None else " The red dotted line marks the fault onset."
                if onset[1] - onset[0] < 1e-9 else
                " The red bar along the top of each panel spans the fault onsets of the "
                "recorded rollouts (the figure aligned on each rollout's onset follows).")
        w.figure("error_envelope",
                 f"Norm of the position error against time for the first {n_rec} rollouts of each "
                 f"controller (n = {n_rec}, the same scenarios for each; of {n_per} flown): "
                 "median and 5–95 % band over the "
                 "rollouts still flying (a crashed rollout leaves the envelope at its crash "
                 "time; times at which under a quarter of them fly are not drawn), or each "
                 f"rollout when there are under 10.{mark}",
                 lambda: rf.envelope_figure(env, labels, names, onset, crashed, few))
        if onset is not None and onset[1] - onset[0] > 1e-9:
            errs_on = error_traces(s.traces, rec_f, align_onset=True)
            env_on = envelope_table(errs_on)
            few_on = _per_rollout(errs_on, r, labels)
            crashed_f = {lab: int(rec_f.loc[rec_f["controller"] == lab, "crashed"].sum())
                         for lab in labels}
            w.data("envelope_onset", env_on)
            w.figure("error_envelope_onset",
                     "Norm of the position error against time since each rollout's own fault onset "
                     "(at 0, red line): median and 5–95 % band of the recorded faulty "
                     "rollouts, from 5 s before the onset; late onsets leave little flight "
                     "after them, so the band ends where under a quarter of the rollouts fly.",
                     lambda: rf.envelope_figure(env_on, labels, names, (0.0, 0.0), crashed_f,
                                                few_on, x_label="time since fault onset [s]",
                                                title_suffix=" (aligned on fault onset)"))

    # Distributions and the overall comparison.
    w.figure("rmse_distribution",
             "RMSE of the 3-D position error over each crash-free flight, per controller: "
             "box 25–75 % with the median, whiskers 5–95 %, every rollout as a dot; the "
             "crash rate is printed above each box.",
             lambda: rf.rmse_figure(r, labels, names))
    w.figure("success_overall",
             f"Left: success rate per controller with its Wilson {cl} interval (success: "
             f"{_success_text(study)}). Right: mean RMSE conditional on no crash (over the "
             f"crash-free rollouts) with its BCa bootstrap {cl} interval; the crash rate "
             "is printed beside it.",
             lambda: rf.overall_figure(s.summary, labels, names, conf))

    # Fault envelope: success against magnitude, and over magnitude x onset.
    support_k = study.fault.magnitude.support() if study.fault is not None else None
    support_on = study.fault.onset.support() if study.fault is not None else None
    if faults.empty:
        w.note("success_vs_magnitude", "the study has no fault")
    elif np.unique(k_vals).size < 2:
        w.note("success_vs_magnitude", f"the fault magnitude is fixed at k = "
               f"{k_vals[0]:g} in this study (no curve to draw; see the robustness table)")
    else:
        edges = _group_edges(study, ("fault_k",))
        edges = edges[0] if edges else _auto_edges(k_vals, support_k,
                                                   int(np.clip(n_per // 15, 3, 8)))
        curve = binned_success(faults, labels, "fault_k", edges, conf)
        w.data("success_by_fault_k", curve)
        w.figure("success_vs_magnitude",
                 f"Success rate against the loss of effectiveness k of the faulty rotor, per "
                 f"bin of k (grey lines: bin edges), with Wilson {cl} intervals and the "
                 f"number of rollouts n of each bin (open markers: n < {min_n}); points are "
                 "dodged sideways so that the intervals stay apart.",
                 lambda: rf.success_curve_figure(curve, labels, names,
                                                 "loss of effectiveness k [%]", conf, 100.0,
                                                 min_n=min_n))
    if faults.empty:
        w.note("success_heatmap", "the study has no fault")
    elif np.unique(k_vals).size < 2 or np.unique(onset_vals).size < 2:
        w.note("success_heatmap", "needs both the fault magnitude and the onset to vary "
               "(this study fixes " + ("both" if np.unique(k_vals).size < 2
                                       and np.unique(onset_vals).size < 2 else
                                       "the magnitude" if np.unique(k_vals).size < 2
                                       else "the onset") + ")")
    else:
        edges = _group_edges(study, ("fault_k", "fault_onset"))
        nb = 3 if n_per < 100 else 5
        xe = edges[0] if edges else _auto_edges(k_vals, support_k, nb)
        ye = edges[1] if edges else _auto_edges(onset_vals, support_on, nb - 1)
        grids, cells = success_grid(faults, labels, "fault_k", xe, "fault_onset", ye, conf)
        w.data("success_grid", cells)
        w.figure("success_heatmap",
                 "Success rate [%] in each cell of fault magnitude k × fault onset time, per "
                 "controller: each cell prints its rate and its number of rollouts n; cells "
                 f"with n < {min_n} are grey and print n only (too few flights for a rate); "
                 "hatched: no rollouts. Cell counts and Wilson intervals are in "
                 "tables/success_grid.csv.",
                 lambda: rf.heatmap_figure(grids, labels, names, "loss of effectiveness k [%]",
                                           "fault onset [s]", 100.0, min_n=min_n))

    # Sensitivity.
    factors = varied_factors(r, study)
    if not factors:
        w.note("sensitivity", "no scenario factor varies across the rollouts")
    elif n_per < 10:
        w.note("sensitivity", f"{n_per} rollouts per controller; a rank correlation needs 10 "
               "or more")
    else:
        sens = sensitivity_table(r, labels, factors, conf, seed=study.seed)
        fn = {f: FACTOR_NAMES.get(f, f) for f in factors}
        tn = {t: (fn[f] + t[len(f):]) for t, f, _ in sensitivity_terms(factors)}
        m_tests = int(sens["p"].notna().sum())
        w.figure("sensitivity",
                 "Left of each pair: Spearman rank correlation of each controller's RMSE with "
                 f"every factor that varies in the study, with {cl} Fisher-z intervals; a "
                 "crashed rollout ranks as the worst RMSE; circular factors (phases) enter as "
                 "their sine and cosine. Solid bars: significant at a family-wise 5 % after "
                 f"Holm's correction over all {m_tests} correlations of the table; pale bars: "
                 "not. Right: first-order Sobol index of the RMSE's rank (the share of its "
                 "variance the factor explains alone, estimated from the sampled design by "
                 f"binning) with bootstrap {cl} intervals. The ten factors with the largest "
                 "effect are shown; all are in the tables.",
                 lambda: rf.tornado_figure(sens, labels, names, tn))
        disp = sens.pivot(index="term", columns="controller", values="rho")
        disp = disp.loc[(disp.abs().max(axis=1)).sort_values(ascending=False).index]
        disp = disp[[lab for lab in labels if lab in disp.columns]]
        lo = sens.pivot(index="term", columns="controller", values="rho_lo")
        hi = sens.pivot(index="term", columns="controller", values="rho_hi")
        sig = sens.pivot(index="term", columns="controller", values="significant")
        cells = pd.DataFrame({names[lab]: [T.fmt_ci(disp.loc[f, lab], lo.loc[f, lab],
                                                    hi.loc[f, lab], sig=2)
                                           + (" *" if bool(sig.loc[f, lab]) else "")
                                           for f in disp.index]
                              for lab in disp.columns},
                             index=pd.Index([tn[f] for f in disp.index], name="factor"))
        w.table("sensitivity", f"Spearman ρ of RMSE with each factor [{cl} interval]; "
                f"*: significant after Holm's correction over all {m_tests} tests "
                "(family-wise 5 %); phases as sine and cosine", cells, sens)
        sob = sens.drop_duplicates(["controller", "factor"])
        sd = sob.pivot(index="factor", columns="controller", values="sobol")
        sd = sd.loc[sd.max(axis=1).sort_values(ascending=False).index]
        sd = sd[[lab for lab in labels if lab in sd.columns]]
        slo = sob.pivot(index="factor", columns="controller", values="sobol_lo")
        shi = sob.pivot(index="factor", columns="controller", values="sobol_hi")
        scells = pd.DataFrame({names[lab]: [T.fmt_ci(sd.loc[f, lab], slo.loc[f, lab],
                                                     shi.loc[f, lab], sig=2)
                                            for f in sd.index] for lab in sd.columns},
                              index=pd.Index([fn[f] for f in sd.index], name="factor"))
        w.table("sobol", "First-order Sobol index of the RMSE's rank (crash = worst) for each "
                f"factor, from the sampled design (binned given-data estimator) [bootstrap "
                f"{cl} interval]", scells,
                sob[["controller", "factor", "sobol", "sobol_lo", "sobol_hi", "n"]])

    # Fault detection.
    fdd, delays = fdd_tables(r, labels, conf)
    if fdd.empty:
        w.note("fdd_delay", "no controller of this study records fault detections (the "
               f"{FDD_TIME} column of the AFTC's diagnostics)")
    else:
        w.figure("fdd_delay",
                 "Fault detection: the delay from the fault onset to its detection by the FDD "
                 "(detections at or after the onset), per controller with an FDD" +
                 (", and against the fault magnitude." if delays["fault_k"].nunique() > 1
                  else "."),
                 lambda: rf.fdd_delay_figure(delays, labels, names))
        w.table("fdd", f"Fault detection and isolation (Wilson {cl} intervals)",
                fdd_display(fdd, names), fdd)
        w.data("fdd_delays", delays)

    # Censored times.
    disp, num = time_to_event_table(s.summary, labels, names)
    if len(disp):
        w.table("time_to_event",
                "Times to an event that may not happen before the flight ends (Kaplan-Meier "
                f"medians with Brookmeyer-Crowley {cl} intervals, ∞: not reached; fractions "
                f"with pointwise {cl} intervals): recovery after the fault (the error back "
                f"under {study.sim.recovery_tol:g} m for the rest of the flight) over the "
                "faulty flights that did not crash, a flight still above the tolerance at "
                "its end counted as not recovered (censored); time to crash over every "
                "flight; fault detection over the faulty flights of an FDD", disp, num)

    # Thesis tables.
    ref_mean, _ = reference_rows(sim_config(study))
    rows, counts = T.monte_carlo_window_rows(r, labels, names)
    long = []
    for j, axis in enumerate(T.AXES):
        df = T.window_table(ref_mean, rows, axis)
        n_txt = ", ".join(f"{k} {v}" for k, v in counts.items())
        thesis = {"x": "4-1 / 5-1", "y": "4-2 / 5-2", "z": "4-3 / 5-3"}[axis]
        w.table(f"windows_{axis}",
                f"Position {axis} [m]: mean and variance [m²] per time window [s] (layout of "
                f"thesis Tables {thesis}); controller rows average each crash-free rollout's "
                f"own window mean and variance (rollouts: {n_txt})",
                df, None, sig=4, sparse=True)
        long.append(df.reset_index().assign(axis=axis))
        del j
    w.data("windows", pd.concat(long, ignore_index=True))

    # Robustness summaries.
    disp, num = T.robustness_table(s.summary, labels, "all", names)
    w.table("robustness",
            f"Robustness summary over {n_per} rollouts per controller: success ("
            f"{_success_text(study)}) and crash rates with Wilson {cl} intervals; '| no "
            "crash': over the crash-free rollouts only (conditional on no crash); '| all': "
            f"over every rollout, a crash counted as an RMSE of {study.sim.flyaway:g} m (the "
            "fly-away distance, worse than any flight that stays up); means and differences "
            f"to the baseline with BCa bootstrap {cl} intervals, Δsuccess with Newcombe's "
            f"{cl} interval and the exact McNemar test; recovery: recovered / faulty "
            "crash-free flights and the Kaplan-Meier median (∞: not reached)", disp, num)
    for g in study.groups:
        disp, num = T.robustness_table(s.summary, labels, g.name, names)
        if len(disp):
            w.table(f"robustness_{_slug(g.name)}",
                    f"Robustness summary per bin of {g.name.replace('*', ' × ')}", disp, num,
                    show=len(g.by) == 1)
    if len(labels) > 1 and len(s.paired):
        disp, num = T.paired_display(s.paired, "all", names)
        if len(disp):
            w.table("paired",
                    f"Paired differences a − b over the same scenarios: success with "
                    f"Newcombe's hybrid score {cl} interval and the exact McNemar p-value "
                    "('a only / b only': scenarios only one of the two passed); tracking "
                    f"figures with BCa bootstrap {cl} intervals, '| both no crash' over the "
                    "scenarios both flew crash-free, '| all' over every scenario with a "
                    f"crash counted as an RMSE of {study.sim.flyaway:g} m",
                    disp, num)

    return {
        "title": f"{study.name}: {n_per} rollouts × {len(labels)} controllers",
        "study": study.name, "source": _shown(s.folder), "controllers": labels,
        "rollouts_per_controller": n_per, "config_text": s.config_text,
        "manifest": s.manifest,
        "lead": _lead(study, labels, names, n_per) + _gains_text(s, names),
    }


def _shown(folder: Path) -> str:
    """A folder as the command line would name it: relative to here when inside."""
    rel = os.path.relpath(Path(folder).resolve())
    return rel if not rel.startswith("..") else str(folder)


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name.replace("*", "-x-"))


def _success_text(study) -> str:
    s = study.success
    parts = ["no crash"] if s.crash_free else []
    units = {"max_err": ("max error", "m"), "rmse": ("RMSE", "m"),
             "pf_rmse": ("post-fault RMSE", "m"), "pf_max_err": ("post-fault max error", "m"),
             "recovery_time": ("recovery", "s")}
    for k, (txt, u) in units.items():
        v = getattr(s, k)
        if v is not None:
            parts.append(f"{txt} ≤ {v:g} {u}")
    return " and ".join(parts) or "every rollout"


def _lead(study, labels, names, n) -> str:
    f = study.fault
    if f is None:
        fault = "no fault"
    else:
        mag = f.magnitude.to_yaml()
        on = f.onset.to_yaml()
        rotor = "a random rotor" if len(f.rotor) > 1 else f"rotor {f.rotor[0]}"
        fault = (f"a loss of effectiveness of {rotor}, k = {_dist_text(mag)}, from t = "
                 f"{_dist_text(on)} s")
    unc = ", ".join(sorted(study.uncertainty)) or "none"
    return (f"{', '.join(names[x] for x in labels)} on the {study.sim.altitude:g} m square "
            f"({study.sim.duration:g} s), {n} sampled scenarios each (seed {study.seed}); "
            f"uncertain parameters: {unc}; sensor noise: "
            f"{'yes' if study.noise.any_noise else 'none'}; fault: {fault}.")


def gains_flown(s: SweepData) -> dict[str, str]:
    """Per controller: "default" when the gains it flew (the results folder's
    ``gains/<label>.yaml``) equal its ``default_gains()``, else the file they came from."""
    from qbjax.config import gains_to_data
    from qbjax.core.controllers import get_controller

    src = {c.get("label"): str(c.get("gains", "")) for c in s.manifest.get("controllers") or []}
    out = {}
    for spec in s.study.controllers:
        if spec.label not in s.labels:
            continue
        path = s.folder / "gains" / f"{spec.label}.yaml"
        try:
            flown = _read_text(path, yaml.safe_load) if path.is_file() else None
            default = gains_to_data(get_controller(spec.name).default_gains())
        except (ConfigError, ImportError):
            flown, default = None, None
        if flown is not None and default is not None and _same_gains(flown, default):
            out[spec.label] = "default"
        else:
            out[spec.label] = src.get(spec.label) or (str(path) if flown else "unknown")
    return out


def _same_gains(a: Mapping, b: Mapping) -> bool:
    for k, v in b.items():
        if isinstance(v, Mapping):
            if not isinstance(a.get(k), Mapping) or not _same_gains(a[k], v):
                return False
        elif k not in a or np.shape(a[k]) != np.shape(v) or not np.allclose(
                np.asarray(a[k], float), np.asarray(v, float), rtol=1e-6, atol=0):
            return False
    return True


def _gains_text(s: SweepData, names: Mapping[str, str]) -> str:
    """Which gains each controller flew."""
    flown = gains_flown(s)
    default = [names[k] for k, v in flown.items() if v == "default"]
    other = [f"{names[k]} (not its defaults; recorded source: "
             f"{v if v.startswith('default') else _shown(Path(v))})"
             for k, v in flown.items() if v != "default"]
    parts = ([f"default gains: {', '.join(default)}"] if default else []) + (
        [f"other gains: {', '.join(other)}"] if other else [])
    return f" Gains flown: {'; '.join(parts)}." if parts else ""


def _dist_text(d) -> str:
    if not isinstance(d, Mapping):
        return f"{d:g}"
    if d.get("dist") == "uniform":
        return f"U({d['low']:g}, {d['high']:g})"
    return ", ".join(f"{k}={v}" for k, v in d.items())


# --- The tuning report -------------------------------------------------------------------


@dataclasses.dataclass
class TuningData:
    folder: Path
    histories: dict[str, pd.DataFrame]
    heldout: pd.DataFrame | None
    heldout_summary: pd.DataFrame | None
    gains: dict[str, dict[str, Any]]
    controller: str | None
    config_text: str
    manifest: dict[str, Any]


def load_tuning(folder: str | os.PathLike) -> TuningData:
    """Read a tuning results folder (the layout `qbjax tune` writes).

    Reads ``history.parquet`` (or ``.csv``: one row per gradient step) and, when present,
    ``baseline_history.*`` (the gradient-free baseline, one row per generation),
    ``heldout.parquet`` (per-scenario metrics of each candidate's gains on the held-out
    test set: gains, scenario, rmse, crashed, cost, ...), ``heldout_summary.csv``
    (`qbjax.tune_io.compare` of each candidate against the default gains), the gains
    files ``gains.yaml`` and ``baseline_gains.yaml``, and the settings ``resolved.yaml``.

    Raises:
        ConfigError: the history is missing or a file is unreadable (named).
    """
    folder = Path(folder)

    def first(stem, exts=(".parquet", ".csv")):
        for ext in exts:
            if (folder / f"{stem}{ext}").is_file():
                return _read_table(folder / f"{stem}{ext}")
        return None

    hist = first("history")
    if hist is None:
        raise _missing(folder, "history.parquet", "tuning")
    method = str(hist["method"].iloc[0]) if "method" in hist and len(hist) else "gradient"
    histories = {method: hist}
    b = first("baseline_history")
    if b is not None:
        m = str(b["method"].iloc[0]) if "method" in b and len(b) else "baseline"
        histories[m if m != method else f"{m} baseline"] = b
    heldout = first("heldout")
    if heldout is not None:
        for c in ("gains", "scenario", "rmse", "crashed"):
            if c not in heldout.columns:
                raise ConfigError(f"{folder / 'heldout.parquet'}: no column {c!r}")
    summary = first("heldout_summary", (".csv", ".parquet"))
    controller = str(hist["controller"].iloc[0]) if "controller" in hist and len(hist) else None
    config_text = ""
    for name in ("resolved.yaml", "config.resolved.yaml"):
        if (folder / name).is_file():
            config_text = (folder / name).read_text()
            break
    gains = {}
    for label, name in (("tuned", "gains.yaml"), ("baseline", "baseline_gains.yaml")):
        if (folder / name).is_file():
            g = _read_text(folder / name, yaml.safe_load)
            if isinstance(g, Mapping):
                gains[label] = {k: v for k, v in g.items() if k != "meta"}
                controller = controller or (g.get("meta") or {}).get("controller")
    if gains and controller is not None:
        start = "default"
        if config_text:
            cfg = yaml.safe_load(config_text) or {}
            start = ((cfg.get("tune") or {}).get("start")) or "default"
        try:
            from qbjax.config import gains_to_data, load_gains
            from qbjax.core.controllers import get_controller

            g0 = (get_controller(controller).default_gains() if start == "default"
                  else load_gains(controller, start))
            gains = {"default" if start == "default" else "start": gains_to_data(g0), **gains}
        except (ConfigError, ImportError):
            pass  # the starting gains are unknown here; the table shows what was tuned
    man = folder / "manifest.json"
    manifest = _read_text(man, json.loads) if man.is_file() else {}
    return TuningData(folder, histories, heldout, summary, gains, controller, config_text,
                      manifest)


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


def _tuning_report(t: TuningData, w: _Writer) -> dict[str, Any]:
    w.figure("tuning_history",
             "Loss against the training rollouts flown: the loss of each training batch "
             "(thin line; for the gradient-free baseline, the mean over its population) and "
             "the validated loss on the held-out validation set with the true control laws "
             "(dots).",
             lambda: rf.tuning_history_figure(t.histories))
    for m, h in t.histories.items():
        w.data(f"history_{_slug(m)}", h)
    if t.heldout is None and t.heldout_summary is None:
        w.note("before_after", "no held-out comparison in the folder (heldout.parquet, "
               "written by `qbjax tune --test`)")
    else:
        if t.heldout_summary is not None and {"a", "b", "rmse_a", "d_rmse"} <= set(
                t.heldout_summary.columns):
            cmps = t.heldout_summary.to_dict("records")
        else:
            cands = list(dict.fromkeys(t.heldout["gains"]))
            base = "default" if "default" in cands else cands[0]
            cmps = [_compare(t.heldout, base, c) for c in cands if c != base]
        rows = []
        for cmp in cmps:
            row = {"n": str(int(cmp["n"])),
                   "RMSE before [m]": T.fmt_ci(cmp["rmse_a"], cmp.get("rmse_a_lo"),
                                               cmp.get("rmse_a_hi")),
                   "RMSE after [m]": T.fmt_ci(cmp["rmse_b"], cmp.get("rmse_b_lo"),
                                              cmp.get("rmse_b_hi")),
                   "ΔRMSE [m]": T.fmt_ci(cmp["d_rmse"], cmp.get("d_rmse_lo"),
                                         cmp.get("d_rmse_hi")),
                   "crash before [%]": T.fmt_ci(cmp["crash_a"], cmp.get("crash_a_lo"),
                                                cmp.get("crash_a_hi"), scale=100, decimals=1),
                   "crash after [%]": T.fmt_ci(cmp["crash_b"], cmp.get("crash_b_lo"),
                                               cmp.get("crash_b_hi"), scale=100, decimals=1)}
            if "d_cost" in cmp:
                row["Δcost"] = T.fmt_ci(cmp["d_cost"], cmp.get("d_cost_lo"),
                                        cmp.get("d_cost_hi"))
            row["after better [%]"] = T.fmt_fixed(100 * float(cmp["b_better_rmse"]), 1)
            rows.append(row)
        if rows:
            idx = pd.Index([f"{c['a']} → {c['b']}" for c in cmps], name="gains")
            w.table("before_after",
                    "Held-out test set, the same scenarios before (a) and after (b) tuning: "
                    "mean RMSE over crash-free flights with bootstrap 95 % intervals, ΔRMSE = "
                    "b − a paired over the scenarios both flew crash-free, crash rates with "
                    "Wilson intervals, and the share of scenarios where b tracks better",
                    pd.DataFrame(rows, index=idx), pd.DataFrame(cmps))
        else:
            w.note("before_after", "the held-out table holds one set of gains only")
    if t.gains:
        df = gains_table(t.gains)
        w.table("gains", "Gains before and after tuning", df, sig=4, sparse=True)
    name = t.folder.name
    ctrl = NAMES.get(t.controller or "", (t.controller or "").upper())
    steps = {m: len(h) for m, h in t.histories.items()}
    flown = {m: int(h["rollouts"].max()) for m, h in t.histories.items() if "rollouts" in h
             and len(h)}
    lead = (f"Gain tuning of {ctrl or name}: "
            + "; ".join(f"{m}: {steps[m]} rows, {flown.get(m, 0)} training rollouts"
                        for m in steps) + ".")
    return {"title": f"Gain tuning: {ctrl or name}", "study": name, "source": _shown(t.folder),
            "controllers": [t.controller] if t.controller else [],
            "config_text": t.config_text, "manifest": t.manifest, "lead": lead}


def _compare(heldout: pd.DataFrame, a: str, b: str) -> dict[str, Any]:
    """`qbjax.tune_io.compare` when its `cost` column is there, else the RMSE and crash
    figures by the same conventions."""
    from qbjax.stats import paired_bootstrap, wilson_interval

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


# --- Pages -------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;max-width:60rem;
margin:2rem auto;padding:0 1rem;color:#222;line-height:1.45}
h1{font-size:1.5rem}h2{font-size:1.2rem;margin-top:2rem;border-bottom:1px solid #ddd}
figure{margin:1.2rem 0}figure img{max-width:100%;height:auto}
figcaption{font-size:.9rem;color:#444}
table.tbl{border-collapse:collapse;font-size:.82rem;margin:.6rem 0 1.2rem}
table.tbl th,table.tbl td{padding:.2rem .5rem;text-align:right;border:0}
table.tbl thead th{border-bottom:1.5px solid #333}table.tbl tbody tr:last-child td,
table.tbl tbody tr:last-child th{border-bottom:1.5px solid #333}
table.tbl tbody th,table.tbl td:first-child,table.tbl th:first-child{text-align:left}
.caption{font-size:.9rem;font-weight:600;margin-bottom:0}
.note{background:#f6f6f6;border-left:3px solid #bbb;padding:.4rem .8rem;font-size:.9rem}
pre{background:#f6f6f6;padding:.7rem;overflow-x:auto;font-size:.78rem}
"""

FIGURE_TITLES = {
    "error_envelope": "Position-error envelope", "error_envelope_onset":
    "Position-error envelope, aligned on the fault onset",
    "rmse_distribution": "RMSE distribution", "success_overall": "Success and tracking error",
    "success_vs_magnitude": "Success rate against fault magnitude",
    "success_heatmap": "Success over fault magnitude × onset",
    "sensitivity": "Sensitivity to the uncertain factors", "fdd_delay": "Fault detection delay",
    "tuning_history": "Tuning history", "before_after": "Before and after tuning",
}


def _manifest_brief(m: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("study", "created", "config_hash", "scenario_hash", "seed",
            "rollouts_per_controller", "commit", "versions", "devices", "throughput")
    return {k: m[k] for k in keys if k in m}


def _write_pages(w: _Writer, meta: Mapping[str, Any], kind: str) -> None:
    root = w.root
    created = datetime.now(UTC).isoformat(timespec="seconds")
    cmd = f"qbjax report {meta['source']}"
    # Markdown.
    md = [f"# {meta['title']}", "", meta["lead"], "",
          f"Made by `{cmd}` on {created}.", ""]
    notes = [(n, r) for (k, n) in w.order if k == "note" for r in [w.notes[n]]]
    for k, name in w.order:
        if k == "figure":
            md += [f"## {FIGURE_TITLES.get(name, name)}", "",
                   f"![{FIGURE_TITLES.get(name, name)}](figures/{name}.png)", "",
                   w.figures[name], ""]
        elif k == "table":
            md += [f"### Table: {name}", "", f"**{w.tables[name]}**", "", w.table_md[name],
                   f"Files: [md](tables/{name}.md), [tex](tables/{name}.tex), "
                   f"[csv](tables/{name}.csv)", ""]
    links = [n for k, n in w.order if k == "link"]
    if links:
        md += ["## More tables", ""] + [
            f"- {w.tables[n]}: [md](tables/{n}.md), [tex](tables/{n}.tex), "
            f"[csv](tables/{n}.csv)" for n in links] + [""]
    if notes:
        md += ["## Left out", ""] + [f"- **{n}**: {r}" for n, r in notes] + [""]
    if meta.get("config_text"):
        md += ["## Config", "", "```yaml", meta["config_text"].rstrip(), "```", ""]
    if meta.get("manifest"):
        md += ["## Manifest (excerpt)", "", "```json",
               json.dumps(_manifest_brief(meta["manifest"]), indent=2, default=str), "```", ""]
    if "png" not in w.formats:
        md = [x.replace(".png)", f".{w.formats[0]})") for x in md]
    (root / "report.md").write_text("\n".join(md))

    # HTML.
    esc = html.escape
    body = [f"<h1>{esc(meta['title'])}</h1>", f"<p>{esc(meta['lead'])}</p>",
            f"<p><small>Made by <code>{esc(cmd)}</code> on {esc(created)}.</small></p>"]
    for k, name in w.order:
        if k == "figure":
            png = root / "figures" / f"{name}.png"
            data = png.read_bytes() if png.is_file() else w.png[name]
            src = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
            body += [f"<h2>{esc(FIGURE_TITLES.get(name, name))}</h2>",
                     f'<figure><img alt="{esc(name)}" src="{src}">'
                     f"<figcaption>{esc(w.figures[name])}</figcaption></figure>"]
        elif k == "table":
            body += [f'<p class="caption">{esc(w.tables[name])}</p>', w.table_html[name]]
    if links:
        body.append("<h2>More tables</h2>")
        body += [f"<details><summary>{esc(w.tables[n])}</summary>{w.table_html[n]}</details>"
                 for n in links]
    if notes:
        body.append("<h2>Left out</h2>")
        body += [f'<p class="note"><b>{esc(n)}</b>: {esc(r)}</p>' for n, r in notes]
    if meta.get("config_text"):
        body += ["<h2>Config</h2>", f"<pre>{esc(meta['config_text'])}</pre>"]
    if meta.get("manifest"):
        body += ["<h2>Manifest</h2>", "<details><summary>manifest.json</summary>"
                 f"<pre>{esc(json.dumps(meta['manifest'], indent=2, default=str))}</pre>"
                 "</details>"]
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(meta['title'])}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
    (root / "report.html").write_text(page)
    w.files += ["report.md", "report.html", "report.json"]
    index = {"kind": kind, "study": meta["study"], "source": meta["source"],
             "created": created, "formats": list(w.formats),
             "figures": w.figures, "tables": w.tables, "notes": w.notes,
             "files": sorted(w.files)}
    atomic.write_json(index, root / "report.json")
