"""Physics-step convergence study: how far the closed-loop square moves when dt is halved.

The control period stays 5 ms (200 Hz, zero-order hold); the RK4 physics step is 5, 2.5,
1.25 and 0.625 ms (1, 2, 4, 8 substeps). Each trajectory is compared with the finest one
(max position difference, sampled every 50 ms), in float64 so the numbers show the
integrator and not rounding: over the airborne part (until 83 s, before touchdown) and over
the whole flight. Touchdown is an event the step resolves only to first order (the ground
projection acts at the first step below z = 0), so it dominates the whole-flight figure.
Flights: SMC on the nominal square, and the same with drag, sensor noise (the same noise
at every step: it is drawn per control period) and a 15 % loss of rotor 4 at 20 s.

Usage: python studies/convergence.py [--out results/convergence]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from qbjax.core.controllers import get_controller  # noqa: E402
from qbjax.core.params import nominal_params  # noqa: E402
from qbjax.core.rollout import SimConfig, rollout_one  # noqa: E402
from qbjax.core.scenario import default_noise, make_scenario, rotor_fault  # noqa: E402

STEPS = ((0.005, 1), (0.0025, 2), (0.00125, 4), (0.000625, 8))


def flights():
    p0 = nominal_params(drag=False).astype(jnp.float64)
    p1 = nominal_params(drag=True).astype(jnp.float64)
    return {
        "nominal": (p0, make_scenario(p0, dtype=jnp.float64)),
        "noise+drag+fault": (p1, make_scenario(p1, dtype=jnp.float64, seed=3,
                                               noise=default_noise(dtype=jnp.float64),
                                               fault=rotor_fault(4, 0.15, 20.0,
                                                                 dtype=jnp.float64))),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/convergence")
    args = ap.parse_args(argv)
    ctrl = get_controller("smc")
    gains = jax.tree.map(lambda v: v.astype(jnp.float64), ctrl.default_gains())
    rows = []
    for name, (p, sc) in flights().items():
        trajs = {}
        for dt, sub in STEPS:
            cfg = SimConfig(dt=dt, substeps=sub, record_every=10, dtype="float64",
                            noise=bool(np.any(np.asarray(sc.noise.sigma) > 0)))
            out = rollout_one(cfg, "smc", gains, p, sc)
            trajs[dt] = (np.asarray(out["record"]["state"])[:, [0, 2, 4]], float(out["rmse"]))
        finest = trajs[STEPS[-1][0]][0]
        airborne = np.arange(len(finest)) * 0.05 < 83.0
        for dt, _ in STEPS[:-1]:
            d = np.abs(trajs[dt][0] - finest).max(axis=1)
            rows.append((name, dt, d[airborne].max(), d.max(), trajs[dt][1]))
            print(f"{name:18s} dt = {dt * 1e3:6.3f} ms: max |Δpos| vs 0.625 ms: airborne "
                  f"{d[airborne].max():.2e} m, whole flight {d.max():.2e} m; "
                  f"RMSE {trajs[dt][1]:.6f} m")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Physics-step convergence (SMC, 5 ms control period, float64)", "",
        "Max position difference against the 0.625 ms solution: airborne (t < 83 s) and",
        "over the whole 84 s flight (touchdown included).", "",
        "| flight | dt [ms] | airborne max \\|Δpos\\| [m] | whole flight [m] | RMSE [m] |",
        "|---|---:|---:|---:|---:|",
    ]
    lines += [f"| {n} | {dt * 1e3:g} | {a:.1e} | {w:.1e} | {r:.6f} |" for n, dt, a, w, r in rows]
    (out / "convergence.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'convergence.md'}")


if __name__ == "__main__":
    main()
