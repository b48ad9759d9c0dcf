"""Tables: number formatting, the thesis layout, robustness tables, Markdown and LaTeX."""

import math
import re

import numpy as np
import pandas as pd
import pytest

from qbjax.core.reference import WINDOW_NAMES
from qbjax.report import tables as T
from qbjax.stats import paired_table, summarize


def parse_markdown(text: str) -> tuple[list[str], list[list[str]]]:
    """Header and body cells of the first Markdown table in `text`."""
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    cells = [[c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", ln)[1:-1]]
             for ln in lines]
    return cells[0], cells[2:]


# --- Number formatting -------------------------------------------------------------------


@pytest.mark.parametrize("value, lo, hi, kw, text", [
    (0.0123, 0.0119, 0.0127, {}, "0.0123 [0.0119, 0.0127]"),
    (0.41666, 0.19326, 0.68049, {"scale": 100, "decimals": 1}, "41.7 [19.3, 68.0]"),
    (1.0, 0.566, 1.0, {"scale": 100, "decimals": 1}, "100.0 [56.6, 100.0]"),
    (0.0748, -0.0573, 0.1657, {}, "0.075 [-0.057, 0.166]"),
    (52.2218, math.nan, math.nan, {}, "52.2"),
    (math.nan, 1.0, 2.0, {}, "–"),
    (1234.5, 1200.0, 1300.0, {}, "1234 [1200, 1300]"),
])
def test_fmt_ci_examples(value, lo, hi, kw, text):
    assert T.fmt_ci(value, lo, hi, **kw) == text


def test_fmt_ci_round_trips_at_the_printed_precision():
    rng = np.random.default_rng(1)
    for _ in range(500):
        v = rng.normal() * 10.0 ** rng.integers(-5, 4)
        lo, hi = v - abs(rng.normal()) * abs(v), v + abs(rng.normal()) * abs(v)
        text = T.fmt_ci(v, lo, hi, sig=3)
        d = T.decimals_for([v, lo, hi], 3)
        got = T.parse_ci(text)
        for a, b in zip(got, (v, lo, hi), strict=True):
            assert abs(a - b) <= 0.5 * 10.0**-d * (1 + 1e-9), (text, v, lo, hi)
        # The largest of the three carries `sig` significant figures (or more).
        big = max(abs(v), abs(lo), abs(hi))
        assert big * 10.0**d >= 10.0 ** (3 - 1) - 0.5 or d == 8


@pytest.mark.parametrize("value, text", [
    (0.0000428, "0.0000428"), (-0.7581, "-0.7581"), (1.5, "1.5"), (0.000131, "0.000131"),
    (0.5375, "0.5375"), (0.0, "0"), (math.nan, "–"), (1.972e-9, "1.972e-09"),
    (-0.000295, "-0.000295"), (123456.7, "123457"),
])
def test_fmt_sig_prints_like_the_thesis(value, text):
    assert T.fmt_sig(value) == text


def test_fmt_keeps_its_behaviour():
    assert T.fmt(0.123456) == "0.1235"
    assert T.fmt(float("nan")) == "–"
    assert T.fmt(0) == "0"


# --- Thesis layout -----------------------------------------------------------------------


def synthetic_rollouts(n=30, labels=("smc", "bsc"), seed=0) -> pd.DataFrame:
    """A rollouts table with the columns the tables read (values made up, reproducible)."""
    rng = np.random.default_rng(seed)
    frames = []
    k = rng.uniform(0, 0.5, n)
    for j, lab in enumerate(labels):
        d = {"controller": lab, "rollout": np.arange(n), "fault_k": k}
        rmse = 0.01 * (1 + j) + 0.02 * k + 0.002 * rng.random(n)
        d["rmse"] = rmse
        d["max_err"] = 3 * rmse
        d["crashed"] = k > 0.45 - 0.05 * j
        d["success"] = ~d["crashed"] & (d["max_err"] < 0.06)
        for m in ("pf_rmse", "pf_max_err", "recovery_time", "effort", "sat_time"):
            d[m] = rng.random(n)
        for w in T.WINDOW_COLUMNS:
            for ax in T.AXES:
                d[f"win_mean_{w}_{ax}"] = rng.normal(size=n)
                d[f"win_var_{w}_{ax}"] = rng.random(n)
        frames.append(pd.DataFrame(d))
    df = pd.concat(frames, ignore_index=True)
    df.loc[df["rollout"] == 0, "win_mean_60_75_x"] = np.nan  # a window one flight never flew
    return df


def test_monte_carlo_rows_average_crash_free_rollouts():
    df = synthetic_rollouts()
    rows, n = T.monte_carlo_window_rows(df, ["smc", "bsc"], {"smc": "SMC"})
    assert set(rows) == {"SMC", "bsc"}
    d = df[(df["controller"] == "smc") & ~df["crashed"]]
    assert n["SMC"] == len(d)
    mean, var = rows["SMC"]
    assert mean.shape == var.shape == (len(WINDOW_NAMES), 3)
    assert mean[1, 2] == pytest.approx(d["win_mean_15_30_z"].mean(), rel=1e-12)
    assert var[5, 0] == pytest.approx(d["win_var_overall_x"].mean(), rel=1e-12)
    # A NaN window is averaged over the rollouts that flew it.
    assert mean[4, 0] == pytest.approx(d["win_mean_60_75_x"].dropna().mean(), rel=1e-12)


def test_window_table_markdown_round_trips_at_four_figures():
    df = synthetic_rollouts()
    rows, _ = T.monte_carlo_window_rows(df, ["smc", "bsc"])
    ref = np.linspace(-1.5, 1.5, 18).reshape(6, 3)
    table = T.window_table(ref, rows, "y")
    assert list(table.columns) == list(WINDOW_NAMES)
    assert table.index.tolist()[:3] == [("Ref", "Mean"), ("smc", "Mean"), ("smc", "Variance")]
    header, body = parse_markdown(T.to_markdown(table, number=T.fmt_sig, sparse=True))
    assert header[2:] == list(WINDOW_NAMES)
    name = ""
    for cells, (key, values) in zip(body, table.iterrows(), strict=True):
        name = cells[0] or name  # sparse: a repeated row name is blank
        assert (name, cells[1]) == key
        for text, v in zip(cells[2:], values.to_numpy(), strict=True):
            assert float(text) == pytest.approx(v, rel=5e-4, abs=1e-12)


def test_latex_is_booktabs_and_escaped():
    df = pd.DataFrame({"RMSE [m]": [1.972e-05, -0.5], "rate [%]": ["41.7 [19.3, 68.0]", "–"]},
                      index=pd.Index(["a_b", "c&d"], name="controller"))
    tex = T.to_latex(df, caption="Δ over 5 % of m²", label="tab:x", number=T.fmt)
    for s in ("\\toprule", "\\midrule", "\\bottomrule", "\\caption{$\\Delta$ over 5 \\% of "
              "m\\textsuperscript{2}}", "\\label{tab:x}", "a\\_b", "c\\&d",
              "$1.972\\times10^{-5}$", "$-$0.5", "rate [\\%]", " -- "):
        assert s in tex, s
    assert "\\begin{tabular}{lrr}" in tex


# --- Robustness tables -------------------------------------------------------------------


@pytest.fixture(scope="module")
def summary():
    df = synthetic_rollouts(n=40)
    return summarize(df, ["smc", "bsc"], n_resamples=300, seed=1), df


def test_robustness_table_prints_the_summary_at_its_precision(summary):
    s, _ = summary
    disp, num = T.robustness_table(s, ["smc", "bsc"], names={"smc": "SMC", "bsc": "BSC"})
    assert list(disp.index) == ["SMC", "BSC"]
    h = "ΔRMSE vs SMC | both no crash [m]"
    assert h in disp.columns and disp.loc["SMC", h] == "—"
    assert "RMSE mean | no crash [m]" in disp.columns and "RMSE CVaR95 | all [m]" in disp.columns
    scales = T.robustness_scales()
    header, body = parse_markdown(T.to_markdown(disp))
    spec = {h: cols for h, _, cols, _, _ in T.ROBUSTNESS_COLUMNS}
    row_of = {"SMC": s[(s["group"] == "all") & (s["controller"] == "smc")].iloc[0],
              "BSC": s[(s["group"] == "all") & (s["controller"] == "bsc")].iloc[0]}
    checked = 0
    for cells in body:
        r = row_of[cells[0]]
        for h, text in zip(header[1:], cells[1:], strict=True):
            if text == "—":
                continue
            cols = spec[h.replace("vs SMC", "vs base")]
            if h.startswith("McNemar"):  # a p-value cell: three decimals or "< 0.001"
                p = r[cols[0]]
                assert text == ("< 0.001" if p < 0.001 else f"{p:.3f}")
                continue
            if h.startswith("recovered"):  # k / N
                assert text == f"{int(r[cols[0]])} / {int(r[cols[0]] + r[cols[1]])}"
                continue
            parsed = T.parse_ci(text)
            scale, dec = scales[cols[0]]
            d = dec if dec is not None else T.decimals_for(
                [r[c] * scale for c in cols if not pd.isna(r[c])], 3)
            for p, c in zip(parsed, cols, strict=False):
                if not pd.isna(r[c]):
                    assert abs(p - r[c] * scale) <= 0.5 * 10.0**-d + 1e-12, (h, text, r[c])
                    checked += 1
            # And the numeric twin holds the summary's value exactly.
            assert num.loc[cells[0], cols[0]] == r[cols[0]]
    assert checked > 20


def test_robustness_table_drops_undefined_columns(summary):
    s, _ = summary
    s = s.copy()
    s["pf_rmse_mean_nocrash"] = np.nan
    disp, num = T.robustness_table(s, ["smc"])
    assert "post-fault RMSE | no crash [m]" not in disp.columns
    assert "pf_rmse_mean_nocrash" not in num.columns
    assert not any(c.startswith("Δ") for c in disp.columns)  # one controller: no baseline


def test_paired_display_matches_the_paired_table(summary):
    _, df = summary
    p = paired_table(df, ["smc", "bsc"], n_resamples=300, seed=1)
    disp, num = T.paired_display(p, names={"smc": "SMC", "bsc": "BSC"})
    assert list(disp.index) == ["SMC − BSC"]
    r = p[(p["group"] == "all") & (p["metric"] == "rmse")].iloc[0]
    v, lo, hi = T.parse_ci(disp.loc["SMC − BSC", "ΔRMSE | both no crash [m]"])
    d = T.decimals_for([r["diff"], r["diff_lo"], r["diff_hi"]], 3)
    assert abs(v - r["diff"]) <= 0.5 * 10.0**-d and abs(hi - r["diff_hi"]) <= 0.5 * 10.0**-d
    sr = p[(p["group"] == "all") & (p["metric"] == "success")].iloc[0]
    assert disp.loc["SMC − BSC", "a only / b only"] == f"{sr['a_only']} / {sr['b_only']}"
    assert len(num) == len(p[p["group"] == "all"])
