"""Robustness statistics against independent references (SciPy, brute force, by hand)."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from qbjax.config import GroupSpec
from qbjax.stats import (
    bootstrap_ci,
    cvar,
    paired_bootstrap,
    paired_table,
    summarize,
    wilson_interval,
)


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (9, 10), (10, 10), (37, 200), (500, 1000),
                                 (3, 7)])
@pytest.mark.parametrize("conf", [0.95, 0.9])
def test_wilson_matches_scipy(k, n, conf):
    ref = sps.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
    lo, hi = wilson_interval(k, n, conf)
    assert lo == pytest.approx(ref.low, abs=1e-12)
    assert hi == pytest.approx(ref.high, abs=1e-12)


def test_wilson_by_hand():
    # 9 of 10 at 95 %: centre (0.9 + z^2/20)/(1 + z^2/10), z = 1.959964 (Wilson 1927).
    z = 1.959963984540054
    c = (0.9 + z * z / 20) / (1 + z * z / 10)
    h = z * math.sqrt(0.09 / 10 + z * z / 400) / (1 + z * z / 10)
    assert wilson_interval(9, 10) == pytest.approx((c - h, c + h), abs=1e-12)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


@pytest.mark.parametrize("stat", [np.mean, np.median])
def test_bootstrap_percentile_matches_scipy(stat):
    # A skewed small sample, where the interval methods differ: for the mean, the basic
    # and BCa intervals sit 6-16 % of the width away from the percentile one.
    x = np.random.default_rng(7).lognormal(0.0, 1.2, size=60)
    ref = sps.bootstrap((x,), stat, method="percentile", n_resamples=20000,
                        rng=np.random.default_rng(1)).confidence_interval
    lo, hi = bootstrap_ci(x, stat, n_resamples=20000, rng=2)
    width = ref.high - ref.low
    # Different resamples: the endpoints agree to Monte Carlo error (under 2 % of the
    # width at 20,000 resamples, seen over several seeds).
    assert abs(lo - ref.low) < 0.03 * width
    assert abs(hi - ref.high) < 0.03 * width


def test_bootstrap_is_reproducible_and_covers_the_estimate():
    x = np.random.default_rng(3).normal(1.0, 2.0, size=50)
    a = bootstrap_ci(x, rng=5)
    assert a == bootstrap_ci(x, rng=5)
    assert a[0] < x.mean() < a[1]
    # Normal theory: the percentile interval of a mean is close to mean +- 1.96 s / sqrt(n).
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)
    assert (a[1] - a[0]) / 2 == pytest.approx(half, rel=0.15)


def test_paired_bootstrap_equals_bootstrap_of_the_mean_with_unit_weights():
    x = np.random.default_rng(4).normal(size=120)
    ref = bootstrap_ci(x, np.mean, n_resamples=3000, rng=11)
    got = paired_bootstrap({"x": (x, np.ones_like(x))}, n_resamples=3000, rng=11)["x"]
    assert got == pytest.approx(ref, abs=1e-12)


def test_paired_bootstrap_weights_select_units():
    rng = np.random.default_rng(5)
    x = rng.normal(size=200)
    w = (rng.random(200) < 0.5).astype(float)
    x_nan = np.where(w > 0, x, np.nan)  # ignored values may be NaN
    got = paired_bootstrap({"a": (x_nan, w)}, n_resamples=4000, rng=3)["a"]
    sub = x[w > 0]
    ref = sps.bootstrap((sub,), np.mean, method="percentile", n_resamples=4000,
                        rng=np.random.default_rng(0)).confidence_interval
    # Resampling all units with their weights is a ratio estimator: its interval is close to,
    # not identical with, resampling the selected units alone.
    assert got[0] == pytest.approx(ref.low, abs=0.1 * (ref.high - ref.low))
    assert got[1] == pytest.approx(ref.high, abs=0.1 * (ref.high - ref.low))


def test_cvar_is_the_tail_mean_when_the_tail_is_whole():
    x = np.random.default_rng(0).permutation(np.arange(1.0, 201.0))
    assert cvar(x, 0.95) == pytest.approx(np.sort(x)[-10:].mean())
    assert cvar([1.0, 2.0, 3.0, 4.0], 0.5) == pytest.approx(3.5)


def test_cvar_matches_the_rockafellar_uryasev_minimum():
    # CVaR_a = min_c c + E[(X - c)+] / (1 - a); for a sample the minimum is at a sample point.
    x = np.random.default_rng(2).gamma(2.0, size=137)
    for a in (0.9, 0.95, 0.99):
        brute = min(c + np.maximum(x - c, 0).mean() / (1 - a) for c in x)
        assert cvar(x, a) == pytest.approx(brute, rel=1e-12)
    assert math.isnan(cvar([np.nan]))


def _table(n=40, seed=0):
    """Two controllers flying the same n scenarios; b is a + 0.01 m everywhere."""
    rng = np.random.default_rng(seed)
    rmse = rng.uniform(0.02, 0.05, n)
    crashed_a = rng.random(n) < 0.1
    k = rng.uniform(0, 0.6, n)
    rows = []
    for c, shift, crashed in (("a", 0.0, crashed_a), ("b", 0.01, np.zeros(n, bool))):
        rows.append(pd.DataFrame({
            "controller": c, "rollout": np.arange(n), "fault_k": k, "rmse": rmse + shift,
            "max_err": 2 * rmse + shift, "pf_rmse": rmse, "pf_max_err": rmse,
            "recovery_time": np.full(n, 1.0), "effort": np.full(n, 50.0), "sat_time": 0.0,
            "crashed": crashed, "success": ~crashed, "ctrl_delay": np.full(n, 0.1),
        }))
    # A flag only controller a reports (as an FDD's detection): NA for b.
    rows[0]["ctrl_detected"] = pd.array(np.arange(n) % 4 == 0, dtype="boolean")
    return pd.concat(rows, ignore_index=True), crashed_a


def test_summary_counts_intervals_and_paired_differences():
    df, crashed_a = _table()
    s = summarize(df, ["a", "b"], n_resamples=500, seed=1,
                  groups=(GroupSpec(by=("fault_k",), bins=((0.0, 0.3, 0.6),)),))
    a = s[(s.controller == "a") & (s.group == "all")].iloc[0]
    b = s[(s.controller == "b") & (s.group == "all")].iloc[0]
    k = int((~crashed_a).sum())
    assert a.n == 40 and a.n_success == k
    assert (a.success_lo, a.success_hi) == pytest.approx(wilson_interval(k, 40))
    assert a.rmse_mean == pytest.approx(df[(df.controller == "a") & ~df.crashed].rmse.mean())
    assert a.rmse_mean_lo < a.rmse_mean < a.rmse_mean_hi
    assert a.ctrl_delay_median == pytest.approx(0.1)
    assert a.ctrl_detected_rate == pytest.approx(0.25) and math.isnan(b.ctrl_detected_rate)
    # b minus baseline a over the scenarios both flew crash-free: exactly +0.01 m.
    assert b.d_rmse == pytest.approx(0.01)
    assert b.d_rmse_lo == pytest.approx(0.01) and b.d_rmse_hi == pytest.approx(0.01)
    assert b.d_success == pytest.approx(crashed_a.mean())
    bins = s[s.group == "fault_k"]
    assert set(bins.bin) == {"fault_k=[0, 0.3)", "fault_k=[0.3, 0.6]"}
    assert bins[bins.controller == "a"].n.sum() == 40
    p = paired_table(df, ["a", "b"], n_resamples=500, seed=1)
    ps = p[(p.group == "all") & (p.metric == "success")].iloc[0]
    assert (ps.a_only, ps.b_only) == (0, int(crashed_a.sum()))
    pr = p[(p.group == "all") & (p.metric == "rmse")].iloc[0]
    assert pr["diff"] == pytest.approx(-0.01) and pr.n_pairs == k
