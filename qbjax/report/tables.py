"""Tables in the thesis' layout (Tables 4-1..4-3, 5-1..5-3) and robustness tables, as
DataFrames, Markdown and LaTeX (booktabs).

Host side: uses pandas. Two kinds of table come out of here:

* numeric tables (`window_table`): cells are numbers, printed with `fmt` to a number of
  significant figures;
* display tables (`robustness_table`, `paired_display`, `fdd_display`,
  `time_to_event_table`): cells are already formatted strings such as
  ``"0.0123 [0.0119, 0.0127]"`` (`fmt_ci`), beside a numeric twin that holds the same
  numbers at full precision for CSV.

`to_markdown` and `to_latex` take either kind. One module, a little over 500 lines: the
cell formats, the tables built from them and their two writers are read together (a
display table's cells are the strings `parse_ci` reads back).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from qbjax.core.reference import WINDOW_NAMES

AXES = ("x", "y", "z")
WINDOW_COLUMNS = tuple(w.replace("-", "_") for w in WINDOW_NAMES)
"""Window names as they appear in rollouts columns (``win_mean_<window>_<axis>``)."""


def window_table(
    ref_mean: np.ndarray,
    rows: Mapping[str, tuple[np.ndarray, np.ndarray]],
    axis: str,
) -> pd.DataFrame:
    """One thesis table: per-window mean (and variance) of one axis.

    Args:
        ref_mean: (6, 3) reference means per window (the "Ref" row).
        rows: controller name -> ``(mean (6, 3), variance (6, 3))``.
        axis: "x", "y" or "z".

    Returns:
        A DataFrame indexed by (row, statistic) with the six windows as columns.
    """
    j = AXES.index(axis)
    data = {("Ref", "Mean"): np.asarray(ref_mean)[:, j]}
    for name, (mean, var) in rows.items():
        data[(name, "Mean")] = np.asarray(mean)[:, j]
        data[(name, "Variance")] = np.asarray(var)[:, j]
    df = pd.DataFrame.from_dict(data, orient="index", columns=list(WINDOW_NAMES))
    df.index = pd.MultiIndex.from_tuples(df.index, names=["", "statistic"])
    return df


def monte_carlo_window_rows(
    rollouts: pd.DataFrame, labels: Sequence[str], names: Mapping[str, str] | None = None
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, int]]:
    """The thesis tables' controller rows from a sweep's rollouts.

    A thesis table holds one flight: per window, the mean and the variance of the position.
    Over a Monte Carlo study each crash-free rollout has its own per-window mean and
    variance (``win_mean_*``, ``win_var_*``); a row here is their average over the
    crash-free rollouts (a window some rollout never flew is averaged over those that did).

    Args:
        rollouts: the rollouts table.
        labels: controllers, in table order.
        names: label -> row name (default: the label).

    Returns:
        ``(rows, n)``: row name -> ``(mean (6, 3), variance (6, 3))`` for `window_table`,
        and row name -> the number of crash-free rollouts averaged.
    """
    names = names or {}
    rows, counts = {}, {}
    for lab in labels:
        d = rollouts[(rollouts["controller"] == lab) & ~rollouts["crashed"].astype(bool)]
        out = []
        for stat in ("win_mean", "win_var"):
            cols = [[f"{stat}_{w}_{ax}" for ax in AXES] for w in WINDOW_COLUMNS]
            a = np.full((len(WINDOW_COLUMNS), 3), np.nan)
            for i, row in enumerate(cols):
                for j, c in enumerate(row):
                    v = d[c].to_numpy(float)
                    v = v[~np.isnan(v)]
                    if v.size:
                        a[i, j] = v.mean()
            out.append(a)
        name = names.get(lab, lab)
        rows[name] = (out[0], out[1])
        counts[name] = len(d)
    return rows, counts


# --- Number formatting -------------------------------------------------------------------


def fmt(value: float, sig: int = 4) -> str:
    """A number with `sig` significant figures, as the thesis prints them."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if value == 0:
        return "0"
    return f"{value:.{sig}g}"


def fmt_sig(value, sig: int = 4) -> str:
    """`sig` significant figures in fixed notation, as the thesis prints its tables
    (``0.0000428``, ``-0.7581``, ``1.5``); e-notation only outside 1e-6 <= |v| < 1e7."""
    if _isnan(value):
        return "–"
    v = float(value)
    if v == 0:
        return "0"
    if not math.isfinite(v) or not 1e-6 <= abs(v) < 1e7:
        return fmt(v, sig)
    d = max(sig - 1 - math.floor(math.log10(abs(v))), 0)
    out = f"{v:.{d}f}"
    if "." in out and d > 0:  # as with %g: no trailing zeros
        out = out.rstrip("0").rstrip(".")
    return out


def _isnan(v) -> bool:
    return v is None or v is pd.NA or (isinstance(v, float | np.floating) and math.isnan(v))


def decimals_for(values: Sequence[float], sig: int = 3, max_decimals: int = 8) -> int:
    """Decimal places that give the largest finite |value| `sig` significant figures.

    Point estimates and their interval bounds are printed with the same decimals, so that
    the interval reads against the estimate ("0.0123 [0.0119, 0.0127]").
    """
    finite = [abs(float(v)) for v in values if not _isnan(v) and math.isfinite(float(v))]
    big = max(finite, default=0.0)
    if big == 0.0:
        return 0
    d = sig - 1 - math.floor(math.log10(big))
    return int(min(max(d, 0), max_decimals))


def fmt_fixed(value, decimals: int) -> str:
    """`value` with a fixed number of decimals; NaN as an en dash, inf as ∞."""
    if _isnan(value):
        return "–"
    v = float(value)
    if math.isinf(v):
        return "∞" if v > 0 else "−∞"
    s = f"{v:.{decimals}f}"
    return "0" if float(s) == 0 and decimals == 0 else s


def fmt_num(value, sig: int = 3) -> str:
    """One number to `sig` significant figures in fixed notation (``0.0123``, ``52.2``)."""
    return fmt_fixed(value, decimals_for([value], sig))


def fmt_p(p) -> str:
    """A p-value: three decimals, ``< 0.001`` below that."""
    if _isnan(p):
        return "–"
    return "< 0.001" if float(p) < 0.001 else f"{float(p):.3f}"


def fmt_ci(value, lo, hi, sig: int = 3, scale: float = 1.0,
           decimals: int | None = None) -> str:
    """An estimate and its interval: ``"0.0123 [0.0119, 0.0127]"``.

    Args:
        value, lo, hi: the estimate and the interval bounds.
        sig: significant figures of the largest of the three.
        scale: multiplies all three first (e.g. 100 for a percentage).
        decimals: fixed decimal places instead of `sig` (percentages print with one).

    Returns:
        The formatted string; the interval is left out where it is undefined (NaN).
    """
    vals = [None if _isnan(x) else float(x) * scale for x in (value, lo, hi)]
    d = decimals if decimals is not None else decimals_for([v for v in vals if v is not None],
                                                           sig)
    if vals[0] is None:
        return "–"
    if vals[1] is None or vals[2] is None:
        return fmt_fixed(vals[0], d)
    return f"{fmt_fixed(vals[0], d)} [{fmt_fixed(vals[1], d)}, {fmt_fixed(vals[2], d)}]"


_CI_RE = re.compile(r"^\s*(\S+)(?:\s*\[\s*(\S+),\s*(\S+)\s*\])?\s*$")


def parse_ci(text: str) -> tuple[float, float, float]:
    """The inverse of `fmt_ci` (for reading a table back): ``(value, lo, hi)``."""

    def num(s):
        if s is None or s in ("–", "-"):
            return math.nan
        s = s.replace("−", "-").replace("∞", "inf")
        return float(s)

    m = _CI_RE.match(str(text))
    if not m:
        raise ValueError(f"not an estimate with an interval: {text!r}")
    return num(m.group(1)), num(m.group(2)), num(m.group(3))


# --- Robustness tables -------------------------------------------------------------------

ROBUSTNESS_COLUMNS: tuple[tuple[str, str, tuple[str, ...], float, int | None], ...] = (
    # (header, kind, summary columns, scale, fixed decimals or None for significant figures)
    # "| no crash": over the crash-free rollouts; "| all": every rollout, a crash counted
    # as the summary's crash_loss (the worst outcome).
    ("n", "int", ("n",), 1.0, 0),
    ("success [%]", "ci", ("success_rate", "success_lo", "success_hi"), 100.0, 1),
    ("crash [%]", "ci", ("crash_rate", "crash_lo", "crash_hi"), 100.0, 1),
    ("RMSE mean | no crash [m]", "ci", ("rmse_mean_nocrash", "rmse_mean_nocrash_lo",
                                        "rmse_mean_nocrash_hi"), 1.0, None),
    ("RMSE p95 | no crash [m]", "num", ("rmse_p95_nocrash",), 1.0, None),
    ("RMSE CVaR95 | no crash [m]", "num", ("rmse_cvar95_nocrash",), 1.0, None),
    ("RMSE CVaR95 | all [m]", "num", ("rmse_cvar95_all",), 1.0, None),
    ("max err p95 | no crash [m]", "num", ("max_err_p95_nocrash",), 1.0, None),
    ("post-fault RMSE | no crash [m]", "num", ("pf_rmse_mean_nocrash",), 1.0, None),
    ("recovered | no crash", "count", ("n_recovered", "n_not_recovered"), 1.0, 0),
    ("recovery KM median [s]", "ci", ("recovery_km_median", "recovery_km_median_lo",
                                      "recovery_km_median_hi"), 1.0, None),
    ("effort | no crash [N²]", "num", ("effort_mean_nocrash",), 1.0, None),
    ("ΔRMSE vs base | both no crash [m]", "ci", ("d_rmse_nocrash", "d_rmse_nocrash_lo",
                                                 "d_rmse_nocrash_hi"), 1.0, None),
    ("ΔRMSE vs base | all [m]", "ci", ("d_rmse_all", "d_rmse_all_lo", "d_rmse_all_hi"),
     1.0, None),
    ("Δsuccess vs base [pp]", "ci", ("d_success", "d_success_lo", "d_success_hi"), 100.0, 1),
    ("McNemar p vs base", "p", ("d_success_p",), 1.0, None),
)
"""The robustness summary's columns: header, cell kind, `summarize` columns, scale and
decimals (None: `sig` significant figures). A printed cell is ``scale * value``; a
"count" cell prints ``k / N`` with N the sum of its two columns, a "p" cell a p-value
(`fmt_p`); "inf" in a Kaplan-Meier interval prints as ∞ (not reached)."""


def robustness_table(summary: pd.DataFrame, labels: Sequence[str] | None = None,
                     group: str = "all", names: Mapping[str, str] | None = None,
                     sig: int = 3) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The robustness summary of one group, for print and for CSV.

    Args:
        summary: the sweep's summary table (`qbjax.stats.summarize`).
        labels: controllers in row order (default: as they appear).
        group: the summary group (``"all"``: every rollout).
        names: label -> row name.
        sig: significant figures.

    Returns:
        ``(display, numeric)``: `display` has one formatted string per cell (intervals as
        ``"est [lo, hi]"``, rates in %), indexed by controller (and bin outside the "all"
        group); `numeric` has the same rows and the underlying summary columns at full
        precision (rates as fractions). Columns with nothing defined in them (e.g. the
        post-fault figures of a study without faults) are left out of both, and so are
        the differences to the baseline when there is one controller.
    """
    names = dict(names or {})
    s = summary[summary["group"] == group]
    labels = list(labels) if labels is not None else list(dict.fromkeys(s["controller"]))
    s = s[s["controller"].isin(labels)]
    order = {lab: i for i, lab in enumerate(labels)}
    s = s.iloc[np.argsort([order[c] for c in s["controller"]], kind="stable")]
    base = s["baseline"].iloc[0] if "baseline" in s.columns and len(s) else None
    specs = []
    for header, kind, cols, scale, dec in ROBUSTNESS_COLUMNS:
        if any(c not in s.columns for c in cols) or not s[cols[0]].notna().any():
            continue
        if "vs base" in header:
            if len(labels) < 2:
                continue
            header = header.replace("vs base", f"vs {names.get(base, base)}")
        specs.append((header, kind, cols, scale, dec))
    disp_rows, num_rows, index = [], [], []
    for _, r in s.iterrows():
        drow, nrow = {}, {}
        for header, kind, cols, scale, dec in specs:
            vals = [r[c] for c in cols]
            if f"vs {names.get(base, base)}" in header and r["controller"] == base:
                drow[header] = "—"
            elif kind == "p":
                drow[header] = fmt_p(vals[0])
            elif kind == "int":
                drow[header] = str(int(vals[0]))
            elif kind == "count":
                drow[header] = ("–" if _isnan(vals[0]) else
                                f"{int(vals[0])} / {int(vals[0]) + int(vals[1])}")
            elif kind == "ci":
                drow[header] = fmt_ci(*vals, sig=sig, scale=scale, decimals=dec)
            else:
                v = math.nan if _isnan(vals[0]) else float(vals[0]) * scale
                drow[header] = fmt_fixed(v, dec) if dec is not None else fmt_num(v, sig)
            nrow.update({c: r[c] for c in cols})
        disp_rows.append(drow)
        num_rows.append(nrow)
        key = names.get(r["controller"], r["controller"])
        index.append(key if group == "all" else (key, r["bin"]))
    if group == "all":
        idx = pd.Index(index, name="controller")
    else:
        idx = pd.MultiIndex.from_tuples(index, names=["controller", "bin"])
    return (pd.DataFrame(disp_rows, index=idx, columns=[h for h, *_ in specs]),
            pd.DataFrame(num_rows, index=idx))


def robustness_scales() -> dict[str, tuple[float, int | None]]:
    """Summary column -> (scale, decimals) its robustness-table cell is printed with."""
    return {c: (scale, dec) for _, _, cols, scale, dec in ROBUSTNESS_COLUMNS for c in cols}


def paired_display(paired: pd.DataFrame, group: str = "all",
                   names: Mapping[str, str] | None = None, sig: int = 3
                   ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Paired differences a − b of every two controllers (one group), for print and CSV.

    Returns:
        ``(display, numeric)``: one row per (a, b) pair; success in percentage points with
        Newcombe's interval, the exact McNemar p-value and the discordant counts "a only /
        b only" (over every scenario); the tracking metrics with BCa bootstrap intervals
        over the scenarios both flew crash-free ("| both no crash"), and the RMSE over
        every scenario with a crash as the worst outcome ("| all"); and the numeric rows
        of the paired table.
    """
    names = names or {}
    p = paired[paired["group"] == group]
    units = {"success": ("Δsuccess [pp]", 100.0),
             "rmse": ("ΔRMSE | both no crash [m]", 1.0),
             "max_err": ("Δmax err | both no crash [m]", 1.0),
             "pf_rmse": ("Δpost-fault RMSE | both no crash [m]", 1.0),
             "effort": ("Δeffort | both no crash [N²]", 1.0),
             "rmse_all": ("ΔRMSE | all [m]", 1.0)}
    rows, index = {}, []
    for _, r in p.iterrows():
        key = f"{names.get(r['a'], r['a'])} − {names.get(r['b'], r['b'])}"
        if key not in rows:
            rows[key] = {}
            index.append(key)
        head, scale = units.get(r["metric"], (f"Δ{r['metric']}", 1.0))
        rows[key][head] = fmt_ci(r["diff"], r["diff_lo"], r["diff_hi"], sig=sig, scale=scale,
                                 decimals=1 if r["metric"] == "success" else None)
        if r["metric"] == "success":
            rows[key]["McNemar p"] = fmt_p(r.get("p_value", math.nan))
            rows[key]["a only / b only"] = f"{r['a_only']} / {r['b_only']}"
        if r["metric"] == "rmse":
            rows[key]["pairs both no crash"] = str(int(r["n_pairs"]))
    disp = pd.DataFrame([rows[k] for k in index], index=pd.Index(index, name="a − b"))
    return disp, p.reset_index(drop=True)


# --- Output formats ----------------------------------------------------------------------


def format_cell(v, sig: int, number=None) -> str:
    if isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool):
        return (number or fmt)(v, sig)
    return str(v)


def _index_cells(df: pd.DataFrame, sparse: bool) -> list[list[str]]:
    """The index labels of every row; with `sparse`, a label equal to the one above is
    left blank (the thesis prints "FLC" once beside its Mean and Variance rows)."""
    out, prev = [], None
    for key in df.index:
        key = list(key) if isinstance(key, tuple) else [key]
        cells = [str(k) for k in key]
        if sparse and prev is not None:
            for i in range(len(cells) - 1):
                if cells[: i + 1] == prev[: i + 1]:
                    cells[i] = ""
        prev = [str(k) for k in key]
        out.append(cells)
    return out


def to_markdown(df: pd.DataFrame, sig: int = 4, title: str | None = None,
                sparse: bool = False, number=None) -> str:
    """A GitHub-flavoured Markdown table; the index levels become leading columns.

    Args:
        df: a numeric or display table.
        sig: significant figures of numeric cells; string cells print as they are.
        title: a bold line above the table.
        sparse: blank an index label that repeats the row above.
        number: ``number(value, sig) -> str`` for numeric cells (default `fmt`; `fmt_sig`
            avoids e-notation).
    """
    idx_names = [n or "" for n in (df.index.names or [""])]
    # A header such as "RMSE mean | no crash" keeps its bar escaped (GitHub prints "|").
    header = [h.replace("|", "\\|") for h in idx_names + [str(c) for c in df.columns]]
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(["---"] * len(idx_names) + ["---:"] * len(df.columns)) + "|")
    for keys, (_, row) in zip(_index_cells(df, sparse), df.iterrows(), strict=True):
        cells = ([k.replace("|", "\\|") for k in keys]
                 + [format_cell(v, sig, number).replace("|", "\\|") for v in row.to_numpy()])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_latex(df: pd.DataFrame, sig: int = 4, caption: str | None = None,
             label: str | None = None, sparse: bool = True, small: bool = False,
             number=None) -> str:
    """A booktabs LaTeX table (needs ``\\usepackage{booktabs}``).

    Args:
        df: a numeric or display table.
        sig: significant figures of numeric cells.
        caption, label: ``\\caption`` and ``\\label``.
        sparse: blank an index label that repeats the row above (thesis layout).
        small: set the table in ``\\small`` with narrower column gaps (wide tables).
        number: formatter of numeric cells, as in `to_markdown`.
    """
    n_idx = df.index.nlevels
    cols = "l" * n_idx + "r" * len(df.columns)
    esc = _latex_escape
    out = ["\\begin{table}[ht]", "\\centering"]
    if small:
        out += ["\\small", "\\setlength{\\tabcolsep}{4pt}"]
    if caption:
        out.append(f"\\caption{{{esc(caption)}}}")
    if label:
        out.append(f"\\label{{{label}}}")
    out += [f"\\begin{{tabular}}{{{cols}}}", "\\toprule"]
    names = [esc(n or "") for n in df.index.names]
    out.append(" & ".join(names + [esc(str(c)) for c in df.columns]) + " \\\\")
    out.append("\\midrule")
    for keys, (_, row) in zip(_index_cells(df, sparse), df.iterrows(), strict=True):
        cells = [esc(k) for k in keys] + [_latex_number(esc(format_cell(v, sig, number)))
                                          for v in row.to_numpy()]
        out.append(" & ".join(cells) + " \\\\")
    out += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(out) + "\n"


_LATEX_UNICODE = (
    ("–", "--"), ("—", "---"), ("−", "$-$"), ("²", "\\textsuperscript{2}"),
    ("±", "$\\pm$"), ("Δ", "$\\Delta$"), ("Ω", "$\\Omega$"), ("ω", "$\\omega$"),
    ("θ", "$\\theta$"), ("φ", "$\\phi$"), ("ψ", "$\\psi$"), ("∞", "$\\infty$"),
    ("ρ", "$\\rho$"), ("×", "$\\times$"), ("|", "$\\mid$"), ("₁", "$_1$"),
    ("<", "$<$"),
)


_MINUS_RE = re.compile(r"(?<![\w.{$])-(?=\d)")
_EXP_RE = re.compile(r"(-?\d(?:\.\d+)?)e([+-]\d+)")


def _latex_number(s: str) -> str:
    """Minus signs and exponents of numbers typeset as math (``$-$0.05``, ``$4.3\times
    10^{-5}$``)."""
    s = _EXP_RE.sub(lambda m: f"${m.group(1)}\\times10^{{{int(m.group(2))}}}$", s)
    return _MINUS_RE.sub("$-$", s)


def _latex_escape(s: str) -> str:
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("_", "\\_"),
                 ("#", "\\#"), ("$", "\\$")):
        s = s.replace(a, b)
    for a, b in _LATEX_UNICODE:
        s = s.replace(a, b)
    return s


def fdd_display(fdd: pd.DataFrame, names: Mapping[str, str]) -> pd.DataFrame:
    rows = []
    for _, r in fdd.iterrows():
        rows.append({
            "faulty flights": str(int(r["n_fault"])),
            "detected [%]": fmt_ci(r["detection_rate"], r["detection_lo"], r["detection_hi"],
                                     scale=100, decimals=1),
            "never detected": str(int(r["never_detected"])),
            "delay KM median [s]": fmt_ci(r["delay_km_median"], r["delay_km_median_lo"],
                                            r["delay_km_median_hi"]),
            "delay p95 | detected [s]": fmt_num(r["delay_p95_detected"]),
            "false alarms [%]": fmt_ci(r["false_alarm_rate"], r["false_alarm_lo"],
                                         r["false_alarm_hi"], scale=100, decimals=1),
            "correct rotor [%]": fmt_fixed(100 * r["isolation_rate"], 1),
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
               "recovery KM median [s]": fmt_ci(r["recovery_km_median"],
                                                  r["recovery_km_median_lo"],
                                                  r["recovery_km_median_hi"])}
        cols = ["n_recovered", "n_not_recovered", "recovery_km_median",
                "recovery_km_median_lo", "recovery_km_median_hi"]
        for t in RECOVERY_BY:
            k = f"recovery_by_{t:g}s"
            if k in r.index:
                row[f"recovered by {t:g} s [%]"] = fmt_ci(r[k], r[k + "_lo"], r[k + "_hi"],
                                                           scale=100, decimals=1)
                cols += [k, k + "_lo", k + "_hi"]
        row["crashed"] = str(int(r["n_crash"]))
        row["time to crash KM median [s]"] = fmt_ci(r["crash_km_median"],
                                                      r["crash_km_median_lo"],
                                                      r["crash_km_median_hi"])
        cols += ["n_crash", "crash_km_median", "crash_km_median_lo", "crash_km_median_hi"]
        if "n_detected" in r.index and r["n_detected"] == r["n_detected"]:
            row["detected"] = str(int(r["n_detected"]))
            row["never detected"] = str(int(r["n_never_detected"]))
            row["detection KM median [s]"] = fmt_ci(r["detect_km_median"],
                                                      r["detect_km_median_lo"],
                                                      r["detect_km_median_hi"])
            cols += ["n_detected", "n_never_detected", "detect_km_median",
                     "detect_km_median_lo", "detect_km_median_hi"]
        disp.append(row)
        num.append({c: r[c] for c in cols})
    idx = pd.Index([names.get(lab, lab) for lab in s.index], name="controller")
    return pd.DataFrame(disp, index=idx).fillna("–"), pd.DataFrame(num, index=idx)
