"""The columns of a sweep's tables (rollouts, summary, paired, traces): built and described.

`metric_table` and `trace_table` turn a compiled rollout's outputs into the rollouts and
traces columns, and `success_column` adds the study's success flag; the rest documents every
column with its unit and meaning: `qbjax columns` prints it, `docs/columns.md` is generated
from it, and the sweep writes it into each Parquet file's schema metadata
(``df.attrs["columns"]``, a JSON string of `describe`, which pandas keeps in the schema and
reads back). The names and their documentation live in one module so that they change
together (hence its length).

A documented name may be a family: ``<window>``, ``<axis>``, ``<name>``, ``<t>``, ``<metric>``
stand for any part of a name, and ``<rollouts column>`` for any rollouts column (a group's
bin bounds in the summary and paired tables carry the unit of the column they bin).
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

_CHANNEL_UNITS = {"x": "m", "y": "m", "z": "m", "xd": "m/s", "yd": "m/s", "zd": "m/s",
                  "theta": "rad", "phi": "rad", "psi": "rad", "thetad": "rad/s",
                  "phid": "rad/s", "psid": "rad/s"}
_PARAM_UNITS = {"m": ("kg", "mass"), "Jx": ("kg m^2", "pitch inertia"),
                "Jy": ("kg m^2", "roll inertia"), "Jz": ("kg m^2", "yaw inertia"),
                "l": ("m", "arm length"), "Ka": ("N", "actuator gain per unit PWM"),
                "omega_act": ("rad/s", "rotor (actuator) bandwidth"),
                "c": ("m", "yaw torque per unit rotor force"),
                "Jr": ("kg m^2", "rotor inertia"), "F_max": ("N", "thrust limit per rotor"),
                "g": ("m/s^2", "gravity")}
_DIST_UNITS = {"gyro_mean": "rad/s", "gyro_amp": "rad/s", "gyro_freq": "Hz",
               "gyro_phase": "rad", "gust_freq": "Hz", "gust_phase": "rad"}


def rollouts_columns() -> list[tuple[str, str, str]]:
    """(column or pattern, unit, meaning) of the rollouts table, in table order."""
    from qbjax.core.params import PARAM_NAMES
    from qbjax.core.reference import WINDOW_NAMES
    from qbjax.core.scenario import CHANNELS, DISTURBANCE_FIELDS

    rows = [("controller", "", "the controller's label in the study"),
            ("rollout", "", "scenario index; equal indices are the same scenario for every "
                            "controller (common random numbers)")]
    for p in PARAM_NAMES:
        per = "mass" if p in ("dx", "dy", "dz") else "inertia"
        unit, what = _PARAM_UNITS.get(p, ("1/s", f"drag per unit {per}"))
        rows.append((f"p_{p}", unit, f"true plant: {what} (sampled)"))
    for c in CHANNELS:
        rows.append((f"noise_sigma_{c}", _CHANNEL_UNITS[c], f"sensor noise std of {c}"))
    for c in CHANNELS:
        rows.append((f"noise_bias_{c}", _CHANNEL_UNITS[c], f"sensor bias of {c}"))
    rows.append(("noise_delay", "s", "sensor delay"))
    for f in DISTURBANCE_FIELDS:
        rows.append((f"dist_{f}", _DIST_UNITS.get(f, "m/s^2"),
                     "gyroscopic rotor speed Omega term" if f.startswith("gyro") else
                     "wind / gust acceleration term (earth frame)"))
    for c in CHANNELS:
        rows.append((f"init_{c}", _CHANNEL_UNITS[c], f"initial {c}"))
    rows += [
        ("fault_rotor", "", "faulty rotor 1..4 (0: no fault)"),
        ("fault_k", "1", "loss of effectiveness k of that rotor (0: healthy, 1: lost)"),
        ("fault_onset", "s", "fault onset (inf: no fault)"),
        ("fault_shape", "", "abrupt, incipient or intermittent"),
        ("fault_ramp", "s", "incipient fault's ramp time"),
        ("fault_period", "s", "intermittent fault's period"),
        ("fault_duty", "1", "intermittent fault's duty fraction"),
        ("crashed", "bool", "the flight ended in a crash (then frozen; metrics up to it)"),
        ("crash_time", "s", "time of the crash (inf: none)"),
        ("crash_cause", "", "none, tilt, touchdown, flyaway or nonfinite"),
        ("flight_time", "s", "time flown before any crash"),
        ("rmse", "m", "RMS position error |ref - pos| over the flight"),
        ("rmse_x, rmse_y, rmse_z", "m", "RMS error of each axis"),
        ("max_err", "m", "largest position error"),
        ("max_tilt", "rad", "largest |pitch| or |roll|"),
        ("rate_rms", "rad/s", "RMS pitch and roll rate"),
        ("has_fault", "bool", "a fault occurred during the flight"),
        ("pf_rmse", "m", "RMS position error after the fault onset (NaN: no fault)"),
        ("pf_z_rmse", "m", "RMS altitude error after the fault onset"),
        ("pf_max_err", "m", "largest position error after the fault onset"),
        ("recovery_time", "s", "from the onset until the error last exceeded sim.recovery_tol "
                               "(NaN: no fault or crashed)"),
        ("recovered", "bool", "recovery_time is a recovery (False for a faulty crash-free "
                              "flight still above the tolerance at its end: recovery_time is "
                              "then censored, end of flight - onset)"),
        ("effort", "N^2", "mean over the flight of the sum of squared rotor forces"),
        ("sat_time", "s", "time with some rotor at a thrust limit"),
    ]
    wins = ", ".join(w.replace("-", "_") for w in WINDOW_NAMES)
    rows += [
        ("win_mean_<window>_<axis>", "m", f"mean position in a thesis window ({wins}; "
         "axis x, y, z); NaN where not flown, and on references other than the square "
         "except overall"),
        ("win_var_<window>_<axis>", "m^2", "variance of the position in that window"),
        ("ctrl_<name>", "", "a controller's own diagnostics (e.g. FDD detection times [s]; "
         "vectors get _1.. suffixes); missing for controllers without them"),
        ("success", "bool", "the study's success criteria all hold"),
    ]
    return rows


_GROUP_ROWS = [
    ("group", "", "the study's group the row belongs to (all: every rollout)"),
    ("bin", "", "the group's bin, e.g. fault_k=[0.1, 0.2) (all: every rollout)"),
]
_LEVEL = "at stats.confidence"


def _ci(name: str, unit: str, what: str) -> list[tuple[str, str, str]]:
    """A statistic and its interval's bounds (the method named in `what`'s parentheses)."""
    m = re.search(r"\(([^;)]*interval)", what)
    return [(name, unit, what), (f"{name}_lo, {name}_hi", unit,
                                 f"{m.group(1) if m else 'interval'} of {name} {_LEVEL}")]


def summary_columns() -> list[tuple[str, str, str]]:
    """(column or pattern, unit, meaning) of the summary table (`qbjax.stats.summarize`)."""
    nc = "over the crash-free rollouts"
    rows = [("controller", "", "the controller's label in the study"), *_GROUP_ROWS,
            ("n", "", "rollouts in the cell"),
            ("n_success", "", "rollouts meeting the study's success criteria"),
            ("success_rate", "1", "fraction successful"),
            ("success_lo, success_hi", "1", f"its Wilson interval {_LEVEL}"),
            ("n_crash", "", "rollouts that crashed"),
            ("crash_rate", "1", "fraction crashed"),
            ("crash_lo, crash_hi", "1", f"its Wilson interval {_LEVEL}"),
            ("n_crash_free", "", "rollouts that did not crash")]
    rows += [
        *_ci("rmse_mean_nocrash", "m", f"mean rmse {nc} (BCa bootstrap interval)"),
        ("rmse_median_nocrash", "m", f"median rmse {nc}"),
        ("rmse_p95_nocrash", "m", f"95th percentile of rmse {nc}"),
        ("rmse_cvar95_nocrash", "m", f"CVaR95 of rmse {nc}: mean of its worst 5 %"),
        ("max_err_median_nocrash", "m", f"median max_err {nc}"),
        ("max_err_p95_nocrash", "m", f"95th percentile of max_err {nc}"),
        ("max_err_max_nocrash", "m", f"largest max_err {nc}"),
        ("pf_rmse_mean_nocrash", "m", f"mean post-fault rmse {nc} (faulty flights)"),
        ("pf_rmse_median_nocrash", "m", f"median post-fault rmse {nc}"),
        ("pf_max_err_median_nocrash", "m", f"median post-fault max_err {nc}"),
        ("pf_max_err_p95_nocrash", "m", f"95th percentile of post-fault max_err {nc}"),
        ("effort_mean_nocrash", "N^2", f"mean effort {nc}"),
        ("sat_time_mean_nocrash", "s", f"mean sat_time {nc}"),
        ("crash_loss", "m", "the rmse a crash counts as in the _all columns (sim.flyaway)"),
        *_ci("rmse_mean_all", "m", "mean rmse over every rollout, a crash = crash_loss "
             "(BCa bootstrap interval)"),
        ("rmse_p95_all", "m", "95th percentile of that loss over every rollout"),
        ("rmse_cvar95_all", "m", "CVaR95 of that loss: mean of its worst 5 %"),
        ("n_recovered", "", "faulty crash-free rollouts that recovered"),
        ("n_not_recovered", "", "faulty crash-free rollouts still above sim.recovery_tol at "
                                "the end (censored)"),
        *_ci("recovery_km_median", "s", "Kaplan-Meier median recovery time after the onset "
             "(Brookmeyer-Crowley interval; inf: not reached)"),
        *_ci("recovery_by_<t>s", "1", "Kaplan-Meier fraction recovered <t> s after the onset "
             "(t = 1, 5, 10)"),
        *_ci("crash_km_median", "s", "Kaplan-Meier median time to crash (no crash: censored "
             "at the end of the flight; inf: not reached)"),
        ("n_detected", "", "faulty rollouts the FDD detected at or after the onset"),
        ("n_never_detected", "", "faulty rollouts never detected (censored)"),
        *_ci("detect_km_median", "s", "Kaplan-Meier median detection delay after the onset "
             "(inf: not reached)"),
        ("ctrl_<name>_median", "", "median of a numeric controller diagnostic (unit as in "
                                   "the rollouts table)"),
        ("ctrl_<name>_rate", "1", "fraction of rollouts where a boolean diagnostic is True"),
        ("baseline", "", "the controller the d_ columns are taken against (stats.baseline)"),
        *_ci("d_success", "1", "success_rate minus the baseline's, paired by scenario "
             "(Newcombe interval)"),
        ("d_success_p", "1", "exact McNemar p-value of d_success"),
        *_ci("d_rmse_nocrash", "m", "mean rmse minus the baseline's over the scenarios both "
             "flew crash-free (BCa interval)"),
        ("n_pairs_nocrash", "", "scenarios both this controller and the baseline flew "
                                "crash-free"),
        *_ci("d_rmse_all", "m", "mean rmse (a crash = crash_loss) minus the baseline's over "
             "every scenario (BCa interval)"),
        *_bound_rows(),
    ]
    return rows


def _bound_rows() -> list[tuple[str, str, str]]:
    return [("<rollouts column>_lo, <rollouts column>_hi", "(of the column)",
             "bounds [lo, hi) of a group's numeric bin (the last bin includes hi)"),
            ("<rollouts column>", "(of the column)", "the value of a group's value bin")]


def paired_columns() -> list[tuple[str, str, str]]:
    """(column or pattern, unit, meaning) of the paired table (`qbjax.stats.paired_table`)."""
    from qbjax.stats import PAIRED_METRICS

    mu = "(of the metric)"
    return [
        *_GROUP_ROWS,
        ("a, b", "", "the two controllers compared (a before b in study order)"),
        ("metric", "", f"the metric compared: {', '.join(PAIRED_METRICS)} (rmse_all: a crash "
                       "= the sweep's crash loss, sim.flyaway)"),
        ("condition", "", "all: every scenario; no crash: the scenarios both flew crash-free"),
        ("n_pairs", "", "scenarios in the comparison"),
        ("mean_a, mean_b", mu, "mean of the metric over those scenarios (success: the rate, "
                               "unit 1; effort: N^2; the others: m)"),
        ("diff", mu, "mean of a - b over the pairs"),
        ("diff_lo, diff_hi", mu, f"its interval {_LEVEL} (success: Newcombe; else BCa "
                                 "bootstrap)"),
        ("p_value", "1", "exact McNemar p-value (success only; NaN otherwise)"),
        ("a_only, b_only", "", "discordant pairs: scenarios only a (only b) succeeded in "
                               "(success only)"),
        *_bound_rows(),
    ]


def traces_columns() -> list[tuple[str, str, str]]:
    """(column or pattern, unit, meaning) of the traces table (`trace_table`)."""
    from qbjax.study import CHANNELS

    rows = [("controller", "", "the controller's label in the study"),
            ("rollout", "", "scenario index (as in the rollouts table)"),
            ("t", "s", "time of the sample"),
            ("crashed", "bool", "t at or after the crash: the vehicle is frozen there")]
    rows += [(c, _CHANNEL_UNITS[c], f"true state {c}") for c in CHANNELS]
    rows += [("x_ref, y_ref, z_ref", "m", "reference position"),
             ("err", "m", "|reference - position|"),
             ("u1", "m/s^2", "sum of the commanded rotor forces / m (thesis eq. 5-7)"),
             ("u2, u3, u4", "1/(m s^2)", "(F1 - F2)/Jx, (F3 - F4)/Jy, (F1 + F2 - F3 - F4)/Jz "
              "of the commanded forces (thesis eq. 5-7)"),
             ("F1, F2, F3, F4", "N", "force each rotor delivers (after the fault)")]
    return rows


def envelope_columns() -> list[tuple[str, str, str]]:
    """(column or pattern, unit, meaning) of the envelope table (`envelope_frame`)."""
    return [("controller", "", "the controller's label in the study"),
            ("rollout", "", "scenario index (as in the rollouts table)"),
            ("<t>", "m", "|reference - position| at the time the column is named after [s]; "
             "NaN after the rollout's crash")]


TABLES = {"rollouts": rollouts_columns, "summary": summary_columns,
          "paired": paired_columns, "traces": traces_columns, "envelope": envelope_columns}
"""Each written table's column documentation, by the table's file stem."""


def _pattern(name: str) -> list[str]:
    return [re.sub(r"<[^>]+>", "*", p.strip()) for p in name.split(",")]


def _entries(table: str) -> list[tuple[str, str, str]]:
    """(fnmatch pattern, unit, meaning) of `table`, a group bound expanded over the
    rollouts columns with that column's unit."""
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; one of {', '.join(TABLES)}")
    base = [(p, u, w) for n, u, w in rollouts_columns() for p in _pattern(n)]
    out = []
    for name, unit, what in TABLES[table]():
        for part in (p.strip() for p in name.split(",")):
            if "<rollouts column>" in part:
                suffix = part.replace("<rollouts column>", "")
                out += [(p + suffix, u, f"{what}: {w}") for p, u, w in base]
            else:
                out.extend((p, unit, what) for p in _pattern(part))
    return out


def undocumented(columns, table: str = "rollouts") -> list[str]:
    """The columns of `table` its documentation does not describe."""
    pats = [p for p, _, _ in _entries(table)]
    return [c for c in columns if not any(fnmatch.fnmatchcase(c, p) for p in pats)]


_INTRO = {
    "rollouts": "One row per (controller, rollout).",
    "summary": "One row per (group, bin, controller): `qbjax.stats.summarize`. Tracking "
               "statistics `_nocrash` are over the crash-free rollouts; `_all` over every "
               "rollout, a crash counting as `crash_loss`.",
    "paired": "One row per (group, bin, pair of controllers, metric): "
              "`qbjax.stats.paired_table`.",
    "traces": "One row per (controller, rollout, sample) of the recorded rollouts "
              "(`record.rollouts`, every `record.every` s); float32.",
    "envelope": "One row per (controller, rollout) of every rollout flown (`record.envelope`), "
                "one column per sample time (every `record.every` s, named by the time in "
                "seconds); float32. What the error envelopes are drawn from.",
}


def markdown(tables=None) -> str:
    """The Markdown tables of `tables` (default: every table), as in docs/columns.md."""
    tables = list(TABLES) if tables is None else list(tables)
    lines = ["# Columns of a sweep's tables", "",
             "Generated by `qbjax columns --format md`; the same units and meanings are in "
             "each Parquet file's schema metadata (`pandas.read_parquet(path)"
             ".attrs[\"columns\"]`, a JSON string). `<...>` stands for any part of a name.",
             ""]
    for t in tables:
        lines += [f"## `{t}.parquet`", "", _INTRO[t], "", "| column | unit | meaning |",
                  "|---|---|---|"]
        for name, unit, what in TABLES[t]():
            lines.append(f"| `{name}` | {unit} | {what} |")
        lines.append("")
    return "\n".join(lines)


def describe(columns, table: str = "rollouts") -> dict[str, dict[str, str]]:
    """``{column: {"unit": .., "meaning": ..}}`` for each of `columns` of `table` that is
    documented."""
    entries = _entries(table)
    out = {}
    for c in columns:
        for p, unit, what in entries:
            if fnmatch.fnmatchcase(c, p):
                out[c] = {"unit": unit, "meaning": what}
                break
    return out


# --- Building the rollouts and traces tables ---------------------------------------------


def _columns(name: str, arr: np.ndarray) -> dict[str, np.ndarray]:
    """Flatten one metric (n, ...) into named columns."""
    if arr.dtype == np.bool_:
        conv = arr
    elif np.issubdtype(arr.dtype, np.integer):
        conv = arr.astype(np.int64)
    else:
        conv = arr.astype(np.float64)
    if conv.ndim == 1:
        return {name: conv}
    from qbjax.core.reference import WINDOW_NAMES

    if name in ("win_mean", "win_var") and conv.shape[1:] == (len(WINDOW_NAMES), 3):
        return {f"{name}_{w.replace('-', '_')}_{ax}": conv[:, i, j]
                for i, w in enumerate(WINDOW_NAMES) for j, ax in enumerate("xyz")}
    base = "rmse" if name == "rmse_xyz" else name
    flat = conv.reshape(conv.shape[0], -1)
    if conv.shape[1:] == (3,):
        suffixes = ["x", "y", "z"]
    else:
        suffixes = [str(i + 1) for i in range(flat.shape[1])]
    return {f"{base}_{s}": flat[:, i] for i, s in enumerate(suffixes)}


METRIC_ORDER = ("crashed", "crash_time", "crash_cause", "flight_time", "rmse", "rmse_xyz",
                "max_err", "max_tilt", "rate_rms", "has_fault", "pf_rmse", "pf_z_rmse",
                "pf_max_err", "recovery_time", "effort", "sat_time", "win_mean", "win_var")
"""Rollouts columns of the metrics, in this order (others follow, then ``ctrl_*``)."""


def metric_table(out: Mapping[str, Any], n: int) -> dict[str, np.ndarray]:
    """Host-side columns of a rollout's outputs (first n rows; no trajectories)."""
    from qbjax.core.rollout import CRASH_CAUSES

    cols: dict[str, np.ndarray] = {}
    keys = [k for k in METRIC_ORDER if k in out]
    keys += sorted(k for k in out if k not in METRIC_ORDER and k not in ("record", "ctrl"))
    for k in keys:
        cols.update(_columns(k, np.asarray(out[k])[:n]))
    for kk, vv in (out.get("ctrl") or {}).items():
        cols.update(_columns(f"ctrl_{kk}", np.asarray(vv)[:n]))
    if "crash_cause" in cols:
        cols["crash_cause"] = np.asarray(CRASH_CAUSES, dtype=object)[cols["crash_cause"]]
    if "recovery_censored" in cols:
        # The censoring flag of recovery_time, beside it: a faulty crash-free flight whose
        # error was back under the tolerance for good before the flight ended.
        cens = cols.pop("recovery_censored")
        rec = cols["has_fault"] & ~cols["crashed"] & ~cens
        ordered = {}
        for k, v in cols.items():
            ordered[k] = v
            if k == "recovery_time":
                ordered["recovered"] = rec
        cols = ordered
    return cols


def trace_table(label: str, record: Mapping[str, Any], indices: np.ndarray,
                crash_time: np.ndarray) -> pd.DataFrame:
    """Long table of recorded trajectories (one row per rollout and sample).

    After a crash the vehicle is frozen where it crashed while the reference moves on;
    ``crashed`` marks those samples (t >= the rollout's crash time).
    """
    t = np.asarray(record["t"])[: len(indices)]
    r, s = t.shape
    ct = np.repeat(np.asarray(crash_time, np.float64)[:r], s)
    cols: dict[str, Any] = {
        "controller": np.full(r * s, label, dtype=object),
        "rollout": np.repeat(np.asarray(indices, np.int64), s),
        "t": t.reshape(-1).astype(np.float32),
        "crashed": t.reshape(-1) >= ct,
    }
    state = np.asarray(record["state"])[:r].reshape(r * s, -1)
    from qbjax.study import CHANNELS

    for j, c in enumerate(CHANNELS):
        cols[c] = state[:, j].astype(np.float32)
    ref = np.asarray(record["ref"])[:r].reshape(r * s, 3)
    for j, ax in enumerate("xyz"):
        cols[f"{ax}_ref"] = ref[:, j].astype(np.float32)
    pos = state[:, [0, 2, 4]]
    cols["err"] = np.linalg.norm(ref - pos, axis=1).astype(np.float32)
    U = np.asarray(record["U"])[:r].reshape(r * s, 4)
    F = np.asarray(record["F"])[:r].reshape(r * s, 4)
    for j in range(4):
        cols[f"u{j + 1}"] = U[:, j].astype(np.float32)
    for j in range(4):
        cols[f"F{j + 1}"] = F[:, j].astype(np.float32)
    return pd.DataFrame(cols)


def envelope_frame(label: str, err: np.ndarray, indices: np.ndarray,
                   crash_time: np.ndarray, every: float) -> pd.DataFrame:
    """Wide table of the error envelope of some rollouts (one row each, a column per time).

    `err` (rollouts, samples): |position error| at t = k * `every`. Samples after a
    rollout's crash (the vehicle frozen where it fell) are NaN: they say nothing of
    tracking, and an envelope is over the rollouts still flying.
    """
    from qbjax.sweep.folder import envelope_times

    err = np.asarray(err, np.float32)
    r, s = err.shape
    t = np.arange(s, dtype=np.float64) * every
    alive = t[None, :] <= np.asarray(crash_time, np.float64)[:r, None] + 1e-9
    wide = pd.DataFrame(np.where(alive, err, np.float32(np.nan)),
                        columns=envelope_times(every, s))
    head = pd.DataFrame({"controller": np.full(r, label, dtype=object),
                         "rollout": np.asarray(indices, np.int64)[:r]})
    return pd.concat([head, wide], axis=1)


def success_column(df: pd.DataFrame, study) -> np.ndarray:
    """Whether each rollout meets the study's success criteria (a NaN metric passes)."""
    s = study.success
    ok = np.ones(len(df), bool)
    if s.crash_free:
        ok &= ~df["crashed"].to_numpy(bool)
    for name in ("max_err", "rmse", "pf_rmse", "pf_max_err", "recovery_time"):
        bound = getattr(s, name)
        if bound is not None:
            ok &= ~(df[name].to_numpy(float) > bound)
    if s.recovery_time is not None and "recovered" in df:
        # A faulty flight that never recovered has a censoring time, not a recovery time,
        # in recovery_time: it fails a recovery bound whatever that time is.
        ok &= ~(df["has_fault"].to_numpy(bool) & ~df["crashed"].to_numpy(bool)
                & ~df["recovered"].to_numpy(bool))
    return ok
