"""Does AFTC's fault compensation matter? Paired flights under fault15's uncertainty.

The thesis' Chapter 5 claim is that the active controller tracks better than the passive
one after the fault. Against PFTC, the oracle AFTC (`aftc_oracle`) differs in two ways: the
compensation ``F = (I - K)^-1 Gamma^-1 U`` (eq. 5-13..5-19) and the nominal SMC it flies
before the fault. Flying the same oracle AFTC with its compensation switched off
(``k_max = 0``: the allocation then inverts a healthy mixer, K = 0) isolates the first.

Scenarios: the first --n sampled flights of configs/fault15.yaml (its parameter
uncertainty, sensor noise, gyroscopic disturbance, 15 % loss of rotor 4 at 20 s), flown
for 30 s (the fault at 20 s, then 10 s of the first leg of the square: the post-fault
transient is over by then, see results/chapter5/) by

    pftc          PFTC, default gains
    aftc_oracle   AFTC told the fault, default gains
    aftc_nocomp   the same with k_max = 0 (no compensation)
    aftc          AFTC with its own FDD, default gains

all with the study's nominal model. Metric: the position RMSE after the onset (pf_rmse).
Writes results/chapter5/aftc_compensation.csv (one row per scenario) and
aftc_compensation.md (the distribution of each paired difference), from which
tests/test_aftc_closed_loop.py takes its margins.

Usage: python studies/aftc_compensation.py [--n 200] [--out results/chapter5]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from qbjax.core.controllers import get_controller
from qbjax.core.reference import Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.study import load_study
from qbjax.study.sampling import sample_scenarios

STUDY = "configs/fault15.yaml"
DURATION = 30.0
VARIANTS = ("pftc", "aftc_oracle", "aftc_nocomp", "aftc")
DIFFS = (("pftc", "aftc_oracle"), ("aftc_nocomp", "aftc_oracle"), ("aftc", "aftc_oracle"))


def sim_config() -> SimConfig:
    """The 30 s flight of the study (and of the test)."""
    return SimConfig(square=Square(altitude=0.5, duration=DURATION))


def variant(name: str):
    """(registered controller, gains) of a variant."""
    if name == "aftc_nocomp":
        g = get_controller("aftc_oracle").default_gains()
        return "aftc_oracle", dataclasses.replace(g, k_max=jnp.zeros_like(g.k_max))
    return name, get_controller(name).default_gains()


def fly(indices, names=VARIANTS, study_path: str = STUDY) -> dict[str, dict[str, np.ndarray]]:
    """Fly fault15's scenarios `indices` with each variant; per-rollout outputs."""
    study = load_study(study_path)
    scs, _ = sample_scenarios(study, np.asarray(indices))
    nominal = study.nominal()
    cfg = sim_config()
    out = {}
    for n in names:
        ctrl, g = variant(n)
        out[n] = jax.tree.map(np.asarray, make_rollout(cfg, ctrl)(g, nominal, scs))
    return out


def describe(d: np.ndarray) -> dict[str, float]:
    n = len(d)
    return {"n": n, "mean": float(d.mean()), "std": float(d.std(ddof=1)),
            "min": float(d.min()), "q01": float(np.quantile(d, 0.01)),
            "q05": float(np.quantile(d, 0.05)), "median": float(np.median(d)),
            "q95": float(np.quantile(d, 0.95)), "max": float(d.max()),
            "positive": int(np.sum(d > 0))}


def _markdown(df: pd.DataFrame) -> str:
    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    rows = [" | ".join(map(str, df.columns)), " | ".join("---" for _ in df.columns)]
    rows += [" | ".join(cell(v) for v in r) for r in df.itertuples(index=False)]
    return "\n".join(f"| {r} |" for r in rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--out", default="results/chapter5")
    args = ap.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    outs = fly(np.arange(args.n))
    wall = time.perf_counter() - t0

    rows = {"rollout": np.arange(args.n)}
    for n in VARIANTS:
        rows[f"{n}_pf_rmse"] = outs[n]["pf_rmse"]
        rows[f"{n}_crashed"] = outs[n]["crashed"]
    c = outs["aftc"]["ctrl"]
    rows["fdd_delay"] = c["fdd_delay"]
    rows["fdd_rotor"] = c["fdd_rotor"]
    rows["fdd_false_alarm"] = c["fdd_false_alarm"]
    df = pd.DataFrame(rows)
    df.to_csv(out_dir / "aftc_compensation.csv", index=False)

    stats = []
    for a, b in DIFFS:
        d = outs[a]["pf_rmse"].astype(np.float64) - outs[b]["pf_rmse"].astype(np.float64)
        stats.append({"difference": f"{a} - {b}", **describe(1e3 * d)})
        r = outs[a]["pf_rmse"].astype(np.float64) / outs[b]["pf_rmse"].astype(np.float64)
        stats.append({"difference": f"{a} / {b}", **describe(r)})
    st = pd.DataFrame(stats)
    lev = pd.DataFrame([{"variant": n, **describe(1e3 * outs[n]["pf_rmse"].astype(np.float64)),
                         "crashes": int(outs[n]["crashed"].sum())} for n in VARIANTS])
    md = ["# AFTC's compensation in closed loop (paired, fault15 scenarios)", "",
          f"`python studies/aftc_compensation.py --n {args.n}`: the first {args.n} sampled "
          f"flights of `{STUDY}` (parameter uncertainty, default sensor noise, random "
          f"gyroscopic disturbance, 15 % loss of rotor 4 at 20 s), flown {DURATION:g} s; "
          "post-fault position RMSE (20-30 s). `aftc_nocomp` is the oracle AFTC with "
          "`k_max = 0` (its allocation compensates nothing). Default gains. "
          f"Wall time {wall:.0f} s on a loaded 2-core CPU, compile included.", "",
          "## Post-fault RMSE per variant [mm]", "", _markdown(lev), "",
          "## Paired differences (same scenario): [mm] and ratios", "",
          _markdown(st), "",
          f"FDD: {int(np.sum(np.isfinite(c['fdd_delay'])))} of {args.n} detected after the "
          f"onset, {int(np.sum(c['fdd_false_alarm']))} false alarms, isolated rotor 4 in "
          f"{int(np.sum(c['fdd_rotor'] == 4))}; delay median "
          f"{1e3 * np.nanmedian(c['fdd_delay']):.0f} ms, max "
          f"{1e3 * np.nanmax(c['fdd_delay']):.0f} ms.", ""]
    (out_dir / "aftc_compensation.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
