"""Figures of a Monte Carlo sweep (host side, matplotlib): one style, readable in print.

Every function takes tables prepared by `qbjax.report.analysis` (pandas DataFrames, NumPy
arrays) and returns a `matplotlib.figure.Figure`; `qbjax.report.figures.style.save` writes
it as PNG and/or PDF. A function with nothing to draw raises `NothingToDraw` with the
reason, which the report prints in place of the figure: a figure is never drawn empty.

Style (`qbjax.report.figures.style`): the Okabe-Ito colour-blind-safe palette with one
fixed colour per controller across every figure, 8-9 pt text at a 6.5 in page width, light
grids, no top or right spines; the fault onset is a red dotted line (a shaded span when
onsets vary). One module for the seven figures of a sweep page: they share their helpers
(onset marks, error bars, panel grids, dodged markers).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402

from qbjax.report.figures.style import (  # noqa: E402
    FAULT_COLOR,
    REPORT_STYLE,
    SUCCESS_CMAP,
    WIDTH,
    NothingToDraw,
    controller_color,
)


def _mark_onset(ax, onset: tuple[float, float] | None, label: bool = True) -> None:
    """The fault onset: a line at a fixed onset, a shaded span over a range of onsets."""
    if onset is None:
        return
    lo, hi = onset
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return
    if hi - lo < 1e-9:
        ax.axvline(lo, color=FAULT_COLOR, linestyle=":", linewidth=1.2,
                   label="fault onset" if label else None)
    else:  # a bar along the top: shading most of the flight would hide the data's colour
        ax.axvspan(lo, hi, ymin=0.965, ymax=1.0, color=FAULT_COLOR, alpha=0.55, linewidth=0,
                   label="fault onset range" if label else None)


def _err(v, lo, hi) -> np.ndarray:
    """Error-bar lengths (2, n) of intervals [lo, hi] around v; rounding can put a bound a
    hair inside its estimate (a Wilson bound at a rate of 1), so lengths are floored at 0."""
    v, lo, hi = (np.atleast_1d(np.asarray(a, float)) for a in (v, lo, hi))
    return np.clip(np.vstack([v - lo, hi - v]), 0.0, None)


def _grid(n: int) -> tuple[int, int]:
    return (n, 1) if n <= 3 else (math.ceil(n / 2), 2)


# --- Envelopes ---------------------------------------------------------------------------


def envelope_figure(env: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str],
                    onset: tuple[float, float] | None, crashed: Mapping[str, int],
                    traces: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]]
                    | None = None, x_label: str = "time [s]", log: bool | None = None,
                    title_suffix: str = ""):
    """Position-error envelope over time: median and 5-95 % band, one panel per controller.

    Args:
        env: columns controller, t, n (rollouts flying), q05, q50, q95 [m].
        labels: controllers in panel order.
        names: label -> display name.
        onset: fault onset (lo, hi) [s] on the x axis (None: no fault).
        crashed: label -> recorded rollouts that crashed (they leave the envelope then).
        traces: label -> the individual (t, err, crashed) of each recorded rollout, drawn
            instead of a band when there are fewer than 10 (a crash marked by a cross).
        x_label: the x axis (time, or time since onset).
        log: log scale of the error (default: when the band spans over two decades).
    """
    labels = [lab for lab in labels if (env["controller"] == lab).any()]
    if not labels:
        raise NothingToDraw("no recorded trajectories")
    pos = env[["q05", "q50", "q95"]].to_numpy(float)
    pos = pos[np.isfinite(pos) & (pos > 0)]
    floor = max(float(np.quantile(pos, 0.01)), 1e-5) if pos.size else 1e-5
    if log is None:
        log = pos.size > 0 and np.quantile(pos, 0.99) / floor > 100
    rows, cols = _grid(len(labels))
    kinds: set[str] = set()
    with plt.rc_context(REPORT_STYLE):
        fig, axs = plt.subplots(rows, cols, figsize=(WIDTH, 1.55 * rows + 0.8), sharex=True,
                                sharey=True, squeeze=False)
        for k, ax in enumerate(axs.flat):
            if k >= len(labels):
                ax.set_visible(False)
                continue
            lab = labels[k]
            c = controller_color(lab, labels)
            e = env[env["controller"] == lab].sort_values("t")
            n_max = int(e["n"].max())
            few = traces is not None and n_max < 10 and lab in traces
            if few:
                kinds.add("each")
                for tt, ee, crash in traces[lab]:
                    ax.plot(tt, ee, color=c, linewidth=0.8, alpha=0.8)
                    if crash and tt.size:
                        kinds.add("crash")
                        ax.plot(tt[-1], ee[-1], marker="x", color="k", markersize=5,
                                linestyle="none")
            else:
                kinds.add("band")
                # Quantiles of the last few survivors would draw noise: keep the times at
                # which at least a quarter of the rollouts (and 3) are still flying.
                e = e[e["n"] >= max(3, math.ceil(0.25 * n_max))]
                lo = np.maximum(e["q05"], floor) if log else e["q05"]
                ax.fill_between(e["t"], lo, e["q95"], color=c, alpha=0.25, linewidth=0)
                ax.plot(e["t"], e["q50"], color=c, linewidth=1.3)
            _mark_onset(ax, onset, label=False)
            if log:
                ax.set_yscale("log")
            n_rec = n_max if not few else len(traces[lab])
            extra = f", {crashed.get(lab, 0)} crashed" if crashed.get(lab, 0) else ""
            ax.set_title(f"{names.get(lab, lab)}  (n = {n_rec}{extra})", loc="left")
            if k % cols == 0:
                ax.set_ylabel("|position error| [m]")
        if log:  # errors under the floor (1e-5 m or the 1st percentile) run off the axis
            top = max([float(pos.max()), *(float(np.nanmax(ee)) for tr in (traces or {}).values()
                                           for _, ee, _ in tr if ee.size)]) if pos.size else 1.0
            axs[0, 0].set_ylim(floor, top * 1.6)
        for ax in axs[-1, :]:
            ax.set_xlabel(x_label)
        if cols == 2 and len(labels) % 2:
            axs[-2, 1].xaxis.set_tick_params(labelbottom=True)
            axs[-2, 1].set_xlabel(x_label)
        what = "Position error" if kinds == {"each"} else "Position-error envelope"
        fig.suptitle(f"{what} over time" + title_suffix, x=0.01, ha="left",
                     fontweight="bold")
        # Room for one legend line between the title and the panels' own titles.
        height = fig.get_figheight()
        fig.tight_layout()
        top = fig.subplotpars.top
        fig.subplots_adjust(top=top - 0.25 / height)
        _envelope_legend(fig, kinds, onset, top + 0.22 / height)
    return fig


def _envelope_legend(fig, kinds: set[str], onset, top: float) -> None:
    """One legend for every panel, in neutral grey (each panel has its own colour)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    h = []
    if "band" in kinds:
        h += [Line2D([], [], color="0.3", linewidth=1.3, label="median"),
              Patch(color="0.3", alpha=0.25, linewidth=0, label="5–95 %")]
    if "each" in kinds:
        h.append(Line2D([], [], color="0.3", linewidth=0.8, label="each rollout"))
    if "crash" in kinds:
        h.append(Line2D([], [], color="k", marker="x", linestyle="none", label="crash"))
    if onset is not None and all(map(math.isfinite, onset)):
        if onset[1] - onset[0] < 1e-9:
            h.append(Line2D([], [], color=FAULT_COLOR, linestyle=":", linewidth=1.2,
                            label="fault onset"))
        else:
            h.append(Patch(color=FAULT_COLOR, alpha=0.55, linewidth=0,
                           label="fault onset range (bar at the top)"))
    fig.legend(handles=h, loc="upper left", ncol=len(h), bbox_to_anchor=(0.0, top),
               borderaxespad=0.1)


# --- Distributions -----------------------------------------------------------------------


def rmse_figure(rollouts: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str],
                metric: str = "rmse", y_label: str = "RMSE of position error [m]"):
    """Distribution of a per-rollout metric per controller (crash-free rollouts): box,
    whiskers at 5-95 %, every rollout as a dot when there are few enough; crash rate above."""
    data, crash, keep = [], [], []
    for lab in labels:
        d = rollouts[rollouts["controller"] == lab]
        ok = ~d["crashed"].to_numpy(bool)
        v = d[metric].to_numpy(float)[ok]
        v = v[np.isfinite(v)]
        if v.size:
            data.append(v)
            crash.append(float((~ok).mean()))
            keep.append(lab)
    if not keep:
        raise NothingToDraw(f"no crash-free rollout has a finite {metric}")
    if max(len(v) for v in data) < 5:
        raise NothingToDraw("under 5 crash-free rollouts per controller (a distribution "
                            "needs more; the robustness table lists the values)")
    allv = np.concatenate(data)
    log = allv.min() > 0 and allv.max() / allv.min() > 30
    with plt.rc_context(REPORT_STYLE):
        fig, ax = plt.subplots(figsize=(min(WIDTH, 1.3 + 0.9 * len(keep)), 3.0))
        bp = ax.boxplot(data, whis=(5, 95), widths=0.55, patch_artist=True, showfliers=False,
                        medianprops={"color": "k", "linewidth": 1.3})
        rng = np.random.default_rng(0)  # jitter only: fixed so the figure is reproducible
        for i, (lab, v) in enumerate(zip(keep, data, strict=True)):
            c = controller_color(lab, labels)
            bp["boxes"][i].set(facecolor=c, alpha=0.35, edgecolor=c)
            if len(v) <= 400:
                x = i + 1 + rng.uniform(-0.18, 0.18, len(v))
                ax.scatter(x, v, s=5, color=c, alpha=0.7, linewidths=0, zorder=3)
        ax.set_xticks(range(1, len(keep) + 1), [names.get(k, k) for k in keep])
        if log:
            ax.set_yscale("log")
        ax.set_ylabel(y_label)
        top = ax.get_ylim()[1]
        for i, cr in enumerate(crash):
            ax.annotate(f"crash {100 * cr:.0f} %" if cr else "no crash", (i + 1, 1.0),
                        xycoords=("data", "axes fraction"), ha="center", va="bottom",
                        fontsize=7.5, color="0.25")
        ax.set_ylim(top=top)
        ax.set_title("RMSE per controller", loc="left", pad=14)
        fig.tight_layout()
    return fig


def overall_figure(summary: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str],
                   confidence: float):
    """Success rate (Wilson interval) and mean RMSE conditional on no crash (bootstrap
    interval, the crash rate printed beside it) per controller."""
    s = summary[(summary["group"] == "all") & summary["controller"].isin(labels)]
    if s.empty:
        raise NothingToDraw("no summary rows")
    if int(s["n"].max()) < 5:
        raise NothingToDraw("under 5 rollouts per controller (the intervals would say little)")
    s = s.set_index("controller").loc[[lab for lab in labels if lab in set(s["controller"])]]
    cols = (("rmse_mean_nocrash", "rmse_mean_nocrash_lo", "rmse_mean_nocrash_hi")
            if "rmse_mean_nocrash" in s.columns else ("rmse_mean", "rmse_mean_lo",
                                                       "rmse_mean_hi"))
    y = np.arange(len(s))[::-1]
    cl = f"{100 * confidence:.0f} %"
    with plt.rc_context(REPORT_STYLE):
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(WIDTH, 0.35 * len(s) + 1.4), sharey=True)
        for yi, (lab, r) in zip(y, s.iterrows(), strict=True):
            c = controller_color(lab, labels)
            p, lo, hi = 100 * r["success_rate"], 100 * r["success_lo"], 100 * r["success_hi"]
            a1.errorbar(p, yi, xerr=_err(p, lo, hi), fmt="o", color=c, capsize=3)
            m, mlo, mhi = r[cols[0]], r[cols[1]], r[cols[2]]
            if np.isfinite(m):
                a2.errorbar(m, yi, xerr=_err(m, mlo, mhi) if np.isfinite(mlo) else None,
                            fmt="o", color=c, capsize=3)
                a2.annotate(f"crash {100 * r['crash_rate']:.1f} %", (m, yi),
                            xytext=(0, 5), textcoords="offset points", ha="center",
                            va="bottom", fontsize=6.5, color="0.35")
        rm = s[list(cols)].to_numpy(float)
        rm = rm[np.isfinite(rm) & (rm > 0)]
        if rm.size and rm.max() / rm.min() > 30:
            a2.set_xscale("log")
        a1.set_yticks(y, [names.get(k, k) for k in s.index])
        a1.set_ylim(-0.6, len(s) - 0.4)
        a1.set_xlim(-3, 103)
        a1.set_xlabel(f"success rate [%]\n(Wilson {cl} interval)")
        a2.set_xlabel(f"mean RMSE | no crash [m]\n(BCa bootstrap {cl} interval)")
        a1.set_title("Success", loc="left")
        a2.set_title("Tracking error", loc="left")
        fig.tight_layout()
    return fig


# --- Fault envelope ----------------------------------------------------------------------


def success_curve_figure(table: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str],
                         x_label: str, confidence: float, scale: float = 1.0,
                         min_n: int = 20):
    """Success rate against the bins of one factor, with Wilson intervals.

    Args:
        table: columns controller, lo, hi, n, k, rate, rate_lo, rate_hi (one row per bin).
        x_label: the factor and its unit, as printed under the axis.
        scale: multiplies the bin edges for printing (100: fractions as %).
        min_n: bins with fewer rollouts are drawn as open markers (n is printed above
            every bin).
    """
    t = table[table["controller"].isin(labels) & (table["n"] > 0)]
    if t[["lo", "hi"]].drop_duplicates().shape[0] < 2:
        raise NothingToDraw("the factor takes one value in this study (no curve to draw)")
    keep = [lab for lab in labels if (t["controller"] == lab).any()]
    width = float((t["hi"] - t["lo"]).min()) * scale
    with plt.rc_context(REPORT_STYLE):
        fig, ax = plt.subplots(figsize=(WIDTH * 0.75, 3.0))
        for j, lab in enumerate(keep):
            d = t[t["controller"] == lab].sort_values("lo")
            x = 0.5 * (d["lo"] + d["hi"]).to_numpy() * scale
            x = x + (j - (len(keep) - 1) / 2) * 0.06 * width  # dodge: intervals stay apart
            p = 100 * d["rate"].to_numpy()
            err = _err(p, 100 * d["rate_lo"].to_numpy(), 100 * d["rate_hi"].to_numpy())
            col = controller_color(lab, labels)
            ax.errorbar(x, p, yerr=err, fmt="o-", color=col, capsize=2.5, markersize=4,
                        linewidth=1.2, label=names.get(lab, lab))
            few = d["n"].to_numpy() < min_n
            if few.any():  # too few flights for a rate: hollow
                ax.plot(x[few], p[few], "o", color=col, markerfacecolor="white",
                        markersize=4, zorder=3)
        edges = np.unique(np.concatenate([t["lo"], t["hi"]])) * scale
        for e in edges:
            ax.axvline(e, color="0.85", linewidth=0.6, zorder=0)
        first = t[t["controller"] == keep[0]].sort_values("lo")
        for _, b in first.iterrows():  # the same scenarios for every controller: one n
            ax.annotate(f"n={int(b['n'])}", (0.5 * (b["lo"] + b["hi"]) * scale, 1.0),
                        xycoords=("data", "axes fraction"), ha="center", va="bottom",
                        fontsize=7, color="0.35")
        ax.set_ylim(-3, 103)
        ax.set_xlabel(x_label)
        ax.set_ylabel("success rate [%]")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5))
        ax.set_title(f"Success rate per bin (Wilson {100 * confidence:.0f} % intervals)",
                     loc="left", pad=12)
        fig.tight_layout()
    return fig


def heatmap_figure(grids: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                   labels: Sequence[str], names: Mapping[str, str], x_label: str,
                   y_label: str, x_scale: float = 1.0, min_n: int = 20):
    """Success rate over two factors (fault magnitude x onset), one panel per controller.

    Args:
        grids: label -> (x_edges (a+1,), y_edges (b+1,), rate (a, b), n (a, b)).
        min_n: cells with fewer rollouts are grey and print their n only (not coloured as
            a rate); empty cells (n = 0) are hatched. Every other cell prints its rate and n.
    """
    keep = [lab for lab in labels if lab in grids]
    if not keep:
        raise NothingToDraw("no grid")
    rows, cols = (1, len(keep)) if len(keep) <= 3 else (math.ceil(len(keep) / 3), 3)
    with plt.rc_context(REPORT_STYLE):
        fig, axs = plt.subplots(rows, cols, figsize=(WIDTH, 2.2 * rows + 0.6), squeeze=False,
                                sharex=True, sharey=True)
        im = None
        for k, ax in enumerate(axs.flat):
            if k >= len(keep):
                ax.set_visible(False)
                continue
            lab = keep[k]
            xe, ye, rate, n = grids[lab]
            xe = np.asarray(xe) * x_scale
            ax.grid(False)
            ax.set_facecolor("white")
            ax.add_patch(plt.Rectangle((xe[0], ye[0]), xe[-1] - xe[0], ye[-1] - ye[0],
                                       fill=False, hatch="////", edgecolor="0.8",
                                       linewidth=0, zorder=0))
            few = (n.T > 0) & (n.T < min_n)
            ax.pcolormesh(xe, ye, np.ma.masked_where(~few, np.ones_like(rate.T)),
                          cmap=LinearSegmentedColormap.from_list("few", ["0.85", "0.85"]),
                          vmin=0, vmax=1, edgecolors="white", linewidth=0.6)
            im = ax.pcolormesh(xe, ye, np.ma.masked_where(n.T < min_n, 100 * rate.T),
                               cmap=SUCCESS_CMAP, vmin=0, vmax=100, edgecolors="white",
                               linewidth=0.6)
            small = len(xe) > 5 or len(ye) > 5 or len(keep) > 3
            fs = 5.0 if small else 6.5
            for i in range(len(xe) - 1):
                for j in range(len(ye) - 1):
                    if not n[i, j]:
                        continue
                    cx, cy = 0.5 * (xe[i] + xe[i + 1]), 0.5 * (ye[j] + ye[j + 1])
                    if n[i, j] < min_n:
                        ax.text(cx, cy, f"n={n[i, j]}", ha="center", va="center",
                                fontsize=fs, color="0.35")
                        continue
                    v = 100 * rate[i, j]
                    ax.text(cx, cy, f"{v:.0f}\nn={n[i, j]}", ha="center", va="center",
                            fontsize=fs, linespacing=0.95,
                            color="white" if v < 20 or v > 80 else "black")
            ax.set_title(names.get(lab, lab), loc="left")
            if k % cols == 0:
                ax.set_ylabel(y_label)
            if k >= len(keep) - cols:
                ax.set_xlabel(x_label)
        fig.suptitle(f"Success rate [%] over fault magnitude × onset (grey: n < {min_n}, "
                     "hatched: no rollouts)", x=0.01, ha="left", fontweight="bold")
        fig.tight_layout()
        if im is not None:
            fig.colorbar(im, ax=axs.ravel().tolist(), label="success rate [%]", shrink=0.9,
                         pad=0.02)
    return fig


# --- Sensitivity -------------------------------------------------------------------------


def tornado_figure(sens: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str],
                   factor_names: Mapping[str, str], top: int = 10):
    """Rank correlation and first-order Sobol index of RMSE for each uncertain factor: a
    pair of panels per controller (rank correlation per term, solid where significant
    after the multiplicity correction; Sobol index per factor), factors ordered by their
    largest effect (the same order in every panel).

    Args:
        sens: `qbjax.report.sensitivity_table` (columns controller, factor, term, rho,
            rho_lo, rho_hi, significant, sobol, sobol_lo, sobol_hi, n).
        factor_names: term or factor -> printed name.
        top: the most influential terms shown.
    """
    s = sens[sens["controller"].isin(labels) & np.isfinite(sens["rho"])]
    if s.empty:
        raise NothingToDraw("no factor varies across the rollouts")
    if "term" not in s.columns:
        s = s.assign(term=s["factor"])
    if "significant" not in s.columns:
        s = s.assign(significant=True)
    order = (s.assign(a=s["rho"].abs()).groupby("term")["a"].max()
             .sort_values(ascending=False).index[:top].tolist())
    has_sobol = "sobol" in s.columns and np.isfinite(s["sobol"]).any()
    keep = [lab for lab in labels if (s["controller"] == lab).any()]
    per_row = 1 if len(keep) == 1 else 2  # controllers per row, each a pair of panels
    pcols = per_row * (2 if has_sobol else 1)
    rows = math.ceil(len(keep) / per_row)
    with plt.rc_context(REPORT_STYLE):
        fig, axs = plt.subplots(rows, pcols, figsize=(WIDTH, (0.2 * len(order) + 0.95) * rows),
                                sharey=True, squeeze=False)
        y = np.arange(len(order))[::-1]
        for ax in axs.flat:
            ax.set_visible(False)
        for k, lab in enumerate(keep):
            r, c0 = divmod(k, per_row)
            c0 *= 2 if has_sobol else 1
            ax = axs[r, c0]
            ax.set_visible(True)
            d = s[s["controller"] == lab].set_index("term").reindex(order)
            rho = d["rho"].to_numpy(float)
            sig = d["significant"].fillna(False).to_numpy(bool)
            col = controller_color(lab, labels)
            ax.barh(y[sig], rho[sig], color=col, alpha=0.85, height=0.65)
            ax.barh(y[~sig], rho[~sig], color=col, alpha=0.25, height=0.65)
            err = np.clip(np.vstack([rho - d["rho_lo"].to_numpy(float),
                                     d["rho_hi"].to_numpy(float) - rho]), 0, None)
            ax.errorbar(rho, y, xerr=err, fmt="none", ecolor="0.2", capsize=1.5,
                        linewidth=0.8)
            ax.axvline(0, color="0.3", linewidth=0.8)
            ax.set_xlim(-1, 1)
            ax.set_yticks(y, [factor_names.get(f, f) for f in order])
            n = int(d["n"].max())
            ax.set_title(f"{names.get(lab, lab)}  (n = {n})", loc="left")
            if r == rows - 1 or k + per_row >= len(keep):
                ax.set_xlabel("Spearman ρ")
            if has_sobol:
                a2 = axs[r, c0 + 1]
                a2.set_visible(True)
                so = d["sobol"].to_numpy(float)
                a2.barh(y, np.clip(so, 0, None), color=col, alpha=0.6, height=0.65)
                e2 = np.clip(np.vstack([so - d["sobol_lo"].to_numpy(float),
                                        d["sobol_hi"].to_numpy(float) - so]), 0, None)
                a2.errorbar(so, y, xerr=e2, fmt="none", ecolor="0.2", capsize=1.5,
                            linewidth=0.8)
                a2.axvline(0, color="0.3", linewidth=0.8)
                a2.set_xlim(-0.05, 1.0)
                a2.tick_params(labelleft=False)
                if r == rows - 1 or k + per_row >= len(keep):
                    a2.set_xlabel("Sobol S₁")
        fig.suptitle("Sensitivity of RMSE (crash = worst)\nSpearman ρ (solid: significant "
                     "after Holm) and first-order Sobol index, 95 % intervals", x=0.01,
                     ha="left", fontweight="bold", fontsize=9)
        fig.tight_layout()
    return fig


# --- Fault detection ---------------------------------------------------------------------


def fdd_delay_figure(delays: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str]):
    """Detection delays of the fault detection and diagnosis: their distribution per
    controller and, where the fault magnitude varies, the delay against it.

    Args:
        delays: columns controller, delay [s] (detections after the onset), fault_k.
    """
    d = delays[delays["controller"].isin(labels) & np.isfinite(delays["delay"])]
    if d.empty:
        raise NothingToDraw("no fault was detected after its onset")
    keep = [lab for lab in labels if (d["controller"] == lab).any()]
    vary = d["fault_k"].nunique() > 1
    with plt.rc_context(REPORT_STYLE):
        fig, axs = plt.subplots(1, 2 if vary else 1, figsize=(WIDTH if vary else WIDTH * 0.6,
                                                             2.8), squeeze=False)
        ax = axs[0, 0]
        allv = d["delay"].to_numpy(float)
        lo, hi = float(allv.min()), float(allv.max())
        log = lo > 0 and hi / lo > 20  # a few slow detections beside many fast ones
        bins = (np.geomspace(lo / 1.1, hi * 1.1, 30) if log
                else np.linspace(0.0, max(hi, 1e-3) * 1.05, 25))
        for lab in keep:
            v = d.loc[d["controller"] == lab, "delay"].to_numpy(float)
            c = controller_color(lab, labels)
            ax.hist(v, bins=bins, histtype="stepfilled", alpha=0.35, color=c, edgecolor=c,
                    linewidth=1.0,
                    label=f"{names.get(lab, lab)} (median {np.median(v):.3g} s, n = {len(v)})")
        if log:
            ax.set_xscale("log")
        ax.set_xlabel("detection delay after fault onset [s]")
        ax.set_ylabel("rollouts")
        ax.legend(loc="upper right")
        ax.set_title("Detection delay", loc="left")
        if vary:
            ax = axs[0, 1]
            for lab in keep:
                e = d[d["controller"] == lab]
                ax.scatter(100 * e["fault_k"], e["delay"], s=8, alpha=0.7,
                           color=controller_color(lab, labels), label=names.get(lab, lab),
                           linewidths=0)
            ax.set_xlabel("loss of effectiveness k [%]")
            ax.set_ylabel("detection delay [s]")
            if log:
                ax.set_yscale("log")
            ax.set_title("Delay against fault magnitude", loc="left")
            if len(keep) > 1:
                ax.legend(loc="upper right")
        fig.tight_layout()
    return fig
