"""What a report page shows: the figures, tables and notes of a sweep (`sweep_sections`)
and of a tuning run (`tuning_sections`), each added to a `qbjax.report.page.Writer`.

A sweep page is a sequence of sections, one function each (`_envelopes`, `_overall`, ...),
in page order; a new section is a function of `_Sweep` and the writer, named in that
sequence.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qbjax.report import tables as T
from qbjax.report.analysis import (
    FDD_TIME,
    auto_edges,
    binned_success,
    compare_heldout,
    envelope_errors,
    envelope_table,
    error_traces,
    fault_rows,
    fdd_tables,
    gains_table,
    group_edges,
    matrix_envelope_table,
    matrix_per_rollout,
    per_rollout,
    sensitivity_table,
    sensitivity_terms,
    success_grid,
    varied_factors,
)
from qbjax.report.figures import sweep as rf
from qbjax.report.figures.tuning import tuning_history_figure
from qbjax.report.load import TuningData, gains_flown
from qbjax.report.names import FACTOR_NAMES, NAMES, display_names
from qbjax.report.page import Writer
from qbjax.study import Study
from qbjax.sweep.folder import SweepResult


@dataclasses.dataclass(frozen=True)
class _Sweep:
    """What every section of a sweep report reads."""

    s: SweepResult
    study: Study
    r: pd.DataFrame  # the rollouts
    labels: list[str]
    names: dict[str, str]
    conf: float
    cl: str  # the confidence level as printed, "95 %"
    faults: pd.DataFrame  # the rollouts with a fault
    n_per: int  # rollouts per controller
    onset_vals: np.ndarray  # fault onsets of `faults`
    k_vals: np.ndarray  # fault magnitudes of `faults`
    min_n: int


def sweep_sections(s: SweepResult, w: Writer, min_n: int = 20) -> dict[str, Any]:
    """Add the figures, tables and notes of a sweep report to `w`, in page order.

    Returns:
        The page's metadata (title, lead paragraph, config and manifest) for
        `qbjax.report.page.write_pages`.
    """
    study, r, labels = s.study, s.rollouts, s.labels
    names = display_names(labels)
    faults = fault_rows(r)
    n_per = int((r["controller"] == labels[0]).sum())
    conf = study.stats.confidence
    c = _Sweep(s, study, r, labels, names, conf, f"{100 * conf:g} %", faults, n_per,
               faults["fault_onset"].to_numpy(float), faults["fault_k"].to_numpy(float),
               int(min_n))
    for section in (_envelopes, _overall, _fault_envelope, _sensitivity, _detection,
                    _time_to_event, _thesis_windows, _robustness):
        section(c, w)
    return {
        "title": f"{study.name}: {n_per} rollouts × {len(labels)} controllers",
        "study": study.name, "source": _shown(s.folder), "controllers": labels,
        "rollouts_per_controller": n_per, "config_text": s.config_text,
        "manifest": s.manifest,
        "lead": _lead(study, labels, names, n_per) + _gains_text(s, names),
    }


def _envelopes(c: _Sweep, w: Writer) -> None:
    """The error envelopes: of every rollout (the folder's envelope table), or, in a folder
    without one, of the recorded trajectories."""
    s, r, labels, names, n_per = c.s, c.r, c.labels, c.names, c.n_per
    if s.envelope is not None:
        _envelopes_of_every_rollout(c, w)
        return
    if s.traces is None or s.traces.empty:
        w.note("error_envelope", "the study recorded no error envelope (record.envelope: "
               "false) and no trajectories (record.rollouts: 0)")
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
        few = per_rollout(errs, r, labels)
        w.data("envelope", env)
        n_rec = len(rec_ids)
        w.figure("error_envelope",
                 f"Norm of the position error against time for the first {n_rec} rollouts of each "
                 f"controller (n = {n_rec}, the same scenarios for each; of {n_per} flown): "
                 "median and 5–95 % band over the "
                 "rollouts still flying (a crashed rollout leaves the envelope at its crash "
                 "time; times at which under a quarter of them fly are not drawn), or each "
                 f"rollout when there are under 10.{_onset_mark(onset, 'recorded rollouts')}",
                 lambda: rf.envelope_figure(env, labels, names, onset, crashed, few))
        if onset is not None and onset[1] - onset[0] > 1e-9:
            errs_on = error_traces(s.traces, rec_f, align_onset=True)
            env_on = envelope_table(errs_on)
            few_on = per_rollout(errs_on, r, labels)
            crashed_f = {lab: int(rec_f.loc[rec_f["controller"] == lab, "crashed"].sum())
                         for lab in labels}
            _onset_figure(w, c, env_on, crashed_f, few_on, "of the recorded faulty rollouts")


def _onset_figure(w: Writer, c: _Sweep, env_on, crashed_f, few_on, over: str) -> None:
    """The envelope against time since each rollout's own fault onset."""
    w.data("envelope_onset", env_on)
    w.figure("error_envelope_onset",
             "Norm of the position error against time since each rollout's own fault onset "
             f"(at 0, red line): median and 5–95 % band {over}, from 5 s before the onset; "
             "late onsets leave little flight after them, so the band ends where under a "
             "quarter of the rollouts fly.",
             lambda: rf.envelope_figure(env_on, c.labels, c.names, (0.0, 0.0), crashed_f,
                                        few_on, x_label="time since fault onset [s]",
                                        title_suffix=" (aligned on fault onset)"))


def _onset_mark(onset, which: str) -> str:
    if onset is None:
        return ""
    if onset[1] - onset[0] < 1e-9:
        return " The red dotted line marks the fault onset."
    return (" The red bar along the top of each panel spans the fault onsets of the "
            f"{which} (the figure aligned on each rollout's onset follows).")


def _few(mats, r: pd.DataFrame):
    """The individual rollouts of the controllers with under 10 (drawn instead of a band)."""
    return matrix_per_rollout({lab: m for lab, m in mats.items() if len(m[1]) < 10}, r)


def _envelopes_of_every_rollout(c: _Sweep, w: Writer) -> None:
    s, r, labels, names, faults = c.s, c.r, c.labels, c.names, c.faults
    every = s.study.record.every
    mats = envelope_errors(s, labels)
    if not mats:
        w.note("error_envelope", "the envelope table has no rows of the study's controllers")
        return
    env = matrix_envelope_table(mats)
    on = faults["fault_onset"].to_numpy(float)
    onset = (float(on.min()), float(on.max())) if on.size else None
    crashed = {lab: int(r.loc[r["controller"] == lab, "crashed"].sum()) for lab in labels}
    w.data("envelope", env)
    ns = sorted({len(m[1]) for m in mats.values()})
    n_txt = f"n = {ns[0]}" if len(ns) == 1 else f"n = {ns[0]}–{ns[-1]}"
    w.figure("error_envelope",
             f"Norm of the position error against time over every rollout of each controller "
             f"({n_txt} per controller, the same scenarios for each; sampled every {every:g} s "
             "inside the flight): median and 5–95 % band over the rollouts still flying (a "
             "crashed rollout leaves the envelope at its crash time; times at which under a "
             "quarter of them fly are not drawn), or each rollout when there are under 10."
             f"{_onset_mark(onset, 'rollouts')}",
             lambda: rf.envelope_figure(env, labels, names, onset, crashed, _few(mats, r)))
    if onset is not None and onset[1] - onset[0] > 1e-9:
        mats_on = envelope_errors(s, labels, faults, align_onset=True)
        env_on = matrix_envelope_table(mats_on)
        crashed_f = {lab: int(faults.loc[faults["controller"] == lab, "crashed"].sum())
                     for lab in labels}
        _onset_figure(w, c, env_on, crashed_f, _few(mats_on, r),
                      "over every faulty rollout still flying")


def _overall(c: _Sweep, w: Writer) -> None:
    """The RMSE distribution and the overall success and RMSE."""
    s, study, r, labels, names, conf, cl = c.s, c.study, c.r, c.labels, c.names, c.conf, c.cl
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


def _fault_envelope(c: _Sweep, w: Writer) -> None:
    """Success against the fault magnitude, and over magnitude x onset."""
    (study, labels, names, conf, cl, faults, n_per, onset_vals, k_vals, min_n) = (
        c.study, c.labels, c.names, c.conf, c.cl, c.faults, c.n_per, c.onset_vals, c.k_vals,
        c.min_n)
    support_k = study.fault.magnitude.support() if study.fault is not None else None
    support_on = study.fault.onset.support() if study.fault is not None else None
    if faults.empty:
        w.note("success_vs_magnitude", "the study has no fault")
    elif np.unique(k_vals).size < 2:
        w.note("success_vs_magnitude", f"the fault magnitude is fixed at k = "
               f"{k_vals[0]:g} in this study (no curve to draw; see the robustness table)")
    else:
        edges = group_edges(study, ("fault_k",))
        edges = edges[0] if edges else auto_edges(k_vals, support_k,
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
        edges = group_edges(study, ("fault_k", "fault_onset"))
        nb = 3 if n_per < 100 else 5
        xe = edges[0] if edges else auto_edges(k_vals, support_k, nb)
        ye = edges[1] if edges else auto_edges(onset_vals, support_on, nb - 1)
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


def _sensitivity(c: _Sweep, w: Writer) -> None:
    """Rank correlations and Sobol indices of the RMSE with every varied factor."""
    (study, r, labels, names, conf, cl, n_per) = (
        c.study, c.r, c.labels, c.names, c.conf, c.cl, c.n_per)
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


def _detection(c: _Sweep, w: Writer) -> None:
    """Detection delay, rate and isolation of the controllers with an FDD."""
    r, labels, names, conf, cl = c.r, c.labels, c.names, c.conf, c.cl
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
                T.fdd_display(fdd, names), fdd)
        w.data("fdd_delays", delays)


def _time_to_event(c: _Sweep, w: Writer) -> None:
    """Recovery, crash and detection as censored times."""
    s, study, labels, names, cl = c.s, c.study, c.labels, c.names, c.cl
    disp, num = T.time_to_event_table(s.summary, labels, names)
    if len(disp):
        w.table("time_to_event",
                "Times to an event that may not happen before the flight ends (Kaplan-Meier "
                f"medians with Brookmeyer-Crowley {cl} intervals, ∞: not reached; fractions "
                f"with pointwise {cl} intervals): recovery after the fault (the error back "
                f"under {study.sim.recovery_tol:g} m for the rest of the flight) over the "
                "faulty flights that did not crash, a flight still above the tolerance at "
                "its end counted as not recovered (censored); time to crash over every "
                "flight; fault detection over the faulty flights of an FDD", disp, num)


def _thesis_windows(c: _Sweep, w: Writer) -> None:
    """The per-window mean and variance in the thesis' layout (Tables 4-1..5-3)."""
    study, r, labels, names = c.study, c.r, c.labels, c.names
    from qbjax.core.rollout import reference_rows
    from qbjax.sweep import sim_config

    ref_mean, _ = reference_rows(sim_config(study))
    rows, counts = T.monte_carlo_window_rows(r, labels, names)
    long = []
    for axis in T.AXES:
        df = T.window_table(ref_mean, rows, axis)
        n_txt = ", ".join(f"{k} {v}" for k, v in counts.items())
        thesis = {"x": "4-1 / 5-1", "y": "4-2 / 5-2", "z": "4-3 / 5-3"}[axis]
        w.table(f"windows_{axis}",
                f"Position {axis} [m]: mean and variance [m²] per time window [s] (layout of "
                f"thesis Tables {thesis}); controller rows average each crash-free rollout's "
                f"own window mean and variance (rollouts: {n_txt})",
                df, None, sig=4, sparse=True)
        long.append(df.reset_index().assign(axis=axis))
    w.data("windows", pd.concat(long, ignore_index=True))


def _robustness(c: _Sweep, w: Writer) -> None:
    """The robustness summary, per group, and the paired differences."""
    s, study, labels, names, cl, n_per = c.s, c.study, c.labels, c.names, c.cl, c.n_per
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


def _gains_text(s: SweepResult, names: Mapping[str, str]) -> str:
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


def tuning_sections(t: TuningData, w: Writer) -> dict[str, Any]:
    """Add the figures and tables of a tuning report to `w`: the loss history, the held-out
    before/after table and the gains side by side.

    Returns:
        The page's metadata, as `sweep_sections`.
    """
    w.figure("tuning_history",
             "Loss against the training rollouts flown: the loss of each training batch "
             "(thin line; for the gradient-free baseline, the mean over its population) and "
             "the validated loss on the held-out validation set with the true control laws "
             "(dots).",
             lambda: tuning_history_figure(t.histories))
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
            cmps = [compare_heldout(t.heldout, base, c) for c in cands if c != base]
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
