"""Tables in the thesis' layout (Tables 4-1..4-3, 5-1..5-3), as DataFrames, Markdown, LaTeX.

Host side: uses pandas.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import pandas as pd

from qbjax.reference import WINDOW_NAMES

AXES = ("x", "y", "z")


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


def fmt(value: float, sig: int = 4) -> str:
    """A number with `sig` significant figures, as the thesis prints them."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if value == 0:
        return "0"
    return f"{value:.{sig}g}"


def to_markdown(df: pd.DataFrame, sig: int = 4, title: str | None = None) -> str:
    """A GitHub-flavoured Markdown table; the index levels become leading columns."""
    idx_names = [n or "" for n in (df.index.names or [""])]
    header = idx_names + [str(c) for c in df.columns]
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(["---"] * len(idx_names) + ["---:"] * len(df.columns)) + "|")
    for key, row in df.iterrows():
        key = key if isinstance(key, tuple) else (key,)
        cells = [str(k) for k in key] + [
            fmt(v, sig) if isinstance(v, (int, float, np.floating, np.integer)) else str(v)
            for v in row.to_numpy()
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_latex(df: pd.DataFrame, sig: int = 4, caption: str | None = None,
             label: str | None = None) -> str:
    """A booktabs LaTeX table (needs ``\\usepackage{booktabs}``)."""
    n_idx = df.index.nlevels
    cols = "l" * n_idx + "r" * len(df.columns)
    esc = _latex_escape
    out = ["\\begin{table}[ht]", "\\centering"]
    if caption:
        out.append(f"\\caption{{{esc(caption)}}}")
    if label:
        out.append(f"\\label{{{label}}}")
    out += [f"\\begin{{tabular}}{{{cols}}}", "\\toprule"]
    names = [esc(n or "") for n in df.index.names]
    out.append(" & ".join(names + [esc(str(c)) for c in df.columns]) + " \\\\")
    out.append("\\midrule")
    for key, row in df.iterrows():
        key = key if isinstance(key, tuple) else (key,)
        cells = [esc(str(k)) for k in key] + [
            fmt(v, sig) if isinstance(v, (int, float, np.floating, np.integer)) else esc(str(v))
            for v in row.to_numpy()
        ]
        out.append(" & ".join(cells).replace("–", "--") + " \\\\")
    out += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(out) + "\n"


def _latex_escape(s: str) -> str:
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("_", "\\_"),
                 ("#", "\\#"), ("$", "\\$")):
        s = s.replace(a, b)
    return s
