"""How much do the conclusions depend on the yaw coefficient c (torque per unit force)?

The thesis gives no c. qbjax takes c = 0.02 m = mean of p10 Jz / Ka over the identified yaw
gains (Tables 3-9..3-11: IC means 42.2, 65.3, 79.5 per PWM; Jz = 0.04, Ka = 120): the IC
means alone give 0.014-0.026 m, the single runs 0.0125-0.030 m. The same reading of the
pitch gain p2 is inconsistent with the model: p2 should be l Ka / Jx = 800 per PWM and was
identified as 1.2-4.1, so the identified gains are not on the model's PWM scale; scaled as
p2 is, p10 would give c ~ 6 m, which no propeller has. c is therefore a modelling choice,
swept here over C_VALUES, with plant and controller model taking the same c and every
controller keeping its default gains (designed at c = 0.02).

Chapter 4: FLC, SMC, BSC on the 0.4 m square with plant drag and default noise (--seeds
seeds, 40 s: take-off, hover, two corners), RMSE. Chapter 5: SMC, PFTC, AFTC-oracle,
AFTC-FDD on the 0.5 m square, default noise, 15 % loss of rotor 4 at 20 s (30 s flights),
post-fault RMSE. Writes results/model/yaw_coefficient.csv and .md.

Usage: python studies/yaw_coefficient.py [--seeds 6] [--out results/model]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from qbjax.core.controllers import get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import default_noise, make_scenario, rotor_fault, stack

C_VALUES = (0.0125, 0.014, 0.02, 0.0265, 0.033)
CH4 = ("flc", "smc", "bsc")
CH5 = ("smc", "pftc", "aftc_oracle", "aftc")


def fly(cfg, controllers, params_of, seeds, fault=None, metric="rmse", drag=True):
    """Every c and seed in one batch (c is a traced parameter: one compile per controller).
    The controllers' model is the plant's nominal with the same c."""
    scs, keys = [], []
    for c in C_VALUES:
        for s in range(seeds):
            scs.append(make_scenario(params_of(c), noise=default_noise(), seed=s, fault=fault))
            keys.append(c)
    batch = stack(scs)
    rows = []
    for name in controllers:
        # The model differs per c: fly each c's slice with its own nominal.
        out = []
        for j, c in enumerate(C_VALUES):
            part = jax.tree.map(lambda v, j=j: v[j * seeds:(j + 1) * seeds], batch)
            o = make_rollout(cfg, name)(get_controller(name).default_gains(), params_of(c),
                                        part)
            out.append({k: np.asarray(o[k]) for k in (metric, "crashed")})
            rows.append({"controller": name, "c": c, metric: float(out[-1][metric].mean()),
                         f"{metric}_sd": float(out[-1][metric].std(ddof=1)),
                         "crashed": int(out[-1]["crashed"].sum()), "seeds": seeds,
                         "values": out[-1][metric].tolist()})
    return pd.DataFrame(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--out", default="results/model")
    args = ap.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cfg4 = SimConfig(square=Square(altitude=0.4, duration=40.0))
    ch4 = fly(cfg4, CH4, lambda c: nominal_params().replace(c=c), args.seeds)
    ch4["chapter"] = 4
    cfg5 = SimConfig(square=Square(altitude=0.5, duration=30.0))
    ch5 = fly(cfg5, CH5, lambda c: nominal_params().replace(c=c), args.seeds,
              fault=rotor_fault(4, 0.15, 20.0), metric="pf_rmse")
    ch5["chapter"] = 5
    df = pd.concat([ch4, ch5], ignore_index=True)
    df.drop(columns="values").to_csv(out_dir / "yaw_coefficient.csv", index=False)

    def pivot(d, metric):
        t = d.pivot(index="controller", columns="c", values=metric) * 1e3
        head = "| controller | " + " | ".join(f"c = {c:g}" for c in t.columns) + " |"
        lines = [head, "|---|" + "---:|" * len(t.columns)]
        for name, r in t.iterrows():
            lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in r) + " |")
        return "\n".join(lines)

    def ranking(d, metric):
        out = []
        for c in C_VALUES:
            s = d[d.c == c].sort_values(metric)
            out.append(f"c = {c:g}: " + " < ".join(s.controller))
        return out

    md = ["# Sensitivity of the conclusions to the yaw coefficient c", "",
          f"`python studies/yaw_coefficient.py --seeds {args.seeds}` (module docstring: where "
          "c = 0.02 m comes from and why it is a modelling choice). Plant and controller "
          "model share c; default gains; default noise; mean over seeds.", "",
          "## Chapter 4: RMSE [mm], drag and noise, 40 s", "", pivot(ch4, "rmse"), "",
          *[f"- {r}" for r in ranking(ch4, "rmse")], "",
          "## Chapter 5: post-fault RMSE [mm], 15 % loss of rotor 4 at 20 s, 30 s", "",
          pivot(ch5, "pf_rmse"), "", *[f"- {r}" for r in ranking(ch5, "pf_rmse")], "",
          f"Crashes: {int(df.crashed.sum())}. Wall time {time.perf_counter() - t0:.0f} s on a "
          "loaded 2-core CPU."]
    (out_dir / "yaw_coefficient.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
