"""The held-out test: candidates' gains on the study's own first rollouts, compared paired.

The test set is what a sweep of the study flies (its rollouts 0 .. n - 1, its own seed),
disjoint from the training and validation streams; every candidate flies the same
scenarios with the true control laws on the full flight, so differences are paired.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
import pandas as pd

from qbjax.tune.config import TuneConfig, stream
from qbjax.tune.objective import Problem, evaluate


def heldout_scenarios(tc: TuneConfig, n: int | None = None):
    """The held-out test set: the study's own rollouts 0 .. n - 1 (what a sweep flies)."""
    return stream(tc.study, tc.study.seed)(0, n or tc.test_rollouts)


def heldout_table(tc: TuneConfig, problem: Problem, candidates: Mapping[str, Any],
                  scenarios=None, chunk: int = 100) -> pd.DataFrame:
    """Per-rollout metrics of each candidate's gains on the held-out test set (true laws).

    Args:
        tc: the tuning config.
        problem: its problem (for the evaluation config and the objective).
        candidates: label -> gains pytree (e.g. "default", "tuned", "baseline").
        scenarios: the test batch (`heldout_scenarios` if None).
        chunk: rollouts per compiled call.

    Returns:
        One row per (candidate, scenario): rmse, max_err, effort, crashed, cost, ...
    """
    sc = heldout_scenarios(tc) if scenarios is None else scenarios
    n = int(sc.init.shape[0])
    rows = []
    for label, gains in candidates.items():
        parts = []
        for s in range(0, n, chunk):
            sub = jax.tree.map(lambda v, s=s: v[s:s + chunk], sc)
            parts.append(evaluate(problem, gains, sub))
        res = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        df = pd.DataFrame({
            "controller": tc.controller, "gains": label, "scenario": np.arange(n),
            "rmse": res["rmse"].astype(np.float64), "max_err": res["max_err"].astype(float),
            "max_tilt": res["max_tilt"].astype(float), "rate_rms": res["rate_rms"].astype(float),
            "effort": res["effort"].astype(float), "crashed": res["crashed"].astype(bool),
            "crash_time": res["crash_time"].astype(float),
            "flight_time": res["flight_time"].astype(float),
            "pf_rmse": res["pf_rmse"].astype(float), "cost": res["cost"].astype(float),
        })
        rows.append(df)
    return pd.concat(rows, ignore_index=True)


def compare(heldout: pd.DataFrame, a: str = "default", b: str = "tuned", *,
            confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0) -> dict:
    """Paired comparison of two candidates on the same held-out scenarios.

    RMSE statistics follow `qbjax.stats`: means over crash-free rollouts, each with a
    bootstrap interval; the difference b - a over the scenarios both flew crash-free, with a
    paired bootstrap interval (scenarios resampled together). Crash rates carry Wilson
    intervals; their paired difference a bootstrap interval over all scenarios.
    """
    from qbjax.stats import paired_bootstrap, wilson_interval

    A = heldout[heldout["gains"] == a].sort_values("scenario")
    B = heldout[heldout["gains"] == b].sort_values("scenario")
    if not np.array_equal(A["scenario"].to_numpy(), B["scenario"].to_numpy()):
        raise ValueError("the two candidates must fly the same scenarios")
    n = len(A)
    ra, rb = A["rmse"].to_numpy(), B["rmse"].to_numpy()
    ca, cb = A["crashed"].to_numpy(), B["crashed"].to_numpy()
    oka, okb = ~ca, ~cb
    both = oka & okb
    costa, costb = A["cost"].to_numpy(), B["cost"].to_numpy()
    ci = paired_bootstrap({
        "rmse_a": (ra, oka.astype(float)), "rmse_b": (rb, okb.astype(float)),
        "d_rmse": (rb - ra, both.astype(float)),
        "d_crash": (cb.astype(float) - ca.astype(float), np.ones(n)),
        "cost_a": (costa, np.ones(n)), "cost_b": (costb, np.ones(n)),
        "d_cost": (costb - costa, np.ones(n)),
    }, confidence=confidence, n_resamples=n_resamples, rng=seed)
    wa, wb = wilson_interval(int(ca.sum()), n, confidence), wilson_interval(int(cb.sum()), n,
                                                                           confidence)
    mean = lambda x, w: float(np.sum(x * w) / np.sum(w)) if np.sum(w) else math.nan  # noqa: E731
    return {
        "n": n, "a": a, "b": b,
        "rmse_a": mean(ra, oka), "rmse_a_lo": ci["rmse_a"][0], "rmse_a_hi": ci["rmse_a"][1],
        "rmse_b": mean(rb, okb), "rmse_b_lo": ci["rmse_b"][0], "rmse_b_hi": ci["rmse_b"][1],
        "d_rmse": mean(rb - ra, both), "d_rmse_lo": ci["d_rmse"][0],
        "d_rmse_hi": ci["d_rmse"][1], "n_both_crash_free": int(both.sum()),
        "crash_a": float(ca.mean()), "crash_a_lo": wa[0], "crash_a_hi": wa[1],
        "crash_b": float(cb.mean()), "crash_b_lo": wb[0], "crash_b_hi": wb[1],
        "d_crash": float(cb.mean() - ca.mean()), "d_crash_lo": ci["d_crash"][0],
        "d_crash_hi": ci["d_crash"][1],
        "cost_a": float(costa.mean()), "cost_b": float(costb.mean()),
        "d_cost": float((costb - costa).mean()), "d_cost_lo": ci["d_cost"][0],
        "d_cost_hi": ci["d_cost"][1],
        "b_better_rmse": float(np.mean(rb[both] < ra[both])) if both.any() else math.nan,
    }


def rollouts_to_reach(history: pd.DataFrame, target: float) -> float:
    """Training rollouts after which the validated loss first reaches `target` (NaN: never)."""
    v = history.dropna(subset=["val_loss"])
    hit = v[v["val_loss"] <= target]
    return float(hit["rollouts"].iloc[0]) if len(hit) else math.nan
