"""The thesis' Chapter 4 comparison in simulation: FLC, SMC and BSC on the same square.

Beside the thesis' three, FLC-att (`qbjax.core.controllers.flc_att`, the attitude-loop variant
of the feedback linearization, eq. 4-9..4-11) flies the same cases; it stands next to FLC
in every table. Each controller flies the Chapter 4 square (altitude 0.4 m) from the
ground, with its default gains and the nominal model *without drag* (the thesis designs
and first simulates without drag; its robustness runs keep "the same controller" and add
drag, the gyroscopic term and sensor noise to the plant):

    nominal          no drag, no gyroscopic term, no noise (thesis Figs. 4-1..4-10 etc.)
    drag             plant drag 0.05 1/s on every axis (`Params` defaults)
    drag+gyro        and a gyroscopic net rotor speed Omega(t) = 100 sin(2 pi 0.5 t) rad/s
    noise            nominal plant, sensor noise, SEEDS seeds
    drag+gyro+noise  all three, SEEDS seeds (gyro phase drawn per seed, U(0, 2 pi))

Beside SMC and BSC fly their variants ``smc_ff`` and ``bsc_ff``, which track the desired
pitch and roll with their derivatives along the model (as FLC-att does) where the thesis'
laws take them as zero, and ``smc_sign``, SMC with the thesis' pure sign law (delta = 0), whose
chattering (rotor command total variation at the full control rate) is measured beside the
boundary layer's (``chattering.csv``).

Noise is `qbjax.core.scenario.default_noise()`: sigma 2 mm on position, 1 cm/s on velocity
(indoor motion capture, the Qball-X4's position source), 5 mrad on attitude and 0.02 rad/s on
rates (a filtered MEMS IMU), white at the 200 Hz control rate. The same seed gives the same
noise sequence to every controller, so per-seed differences between controllers are paired.

Omega: not given in the thesis. 100 rad/s is about a fifth of one rotor's hover speed
(~500 rad/s for a 3.5 N, 10-inch rotor), the imbalance of a brisk yaw manoeuvre; with
Jr = 3.4e-5 kg m^2 it adds at most Jr/J Omega = 0.11 1/s times the cross rate.

Writes under --out (default results/chapter4): tables in the layout of Tables 4-1..4-3
(``windows_<case>.csv`` and ``windows.md``; per window mean and variance of x, y, z for the
reference and each controller, seed-averaged for the noisy cases), ``summary.csv`` /
``summary.md`` (RMSE, max error, effort, saturation, crashes; mean and 95 % t-interval over
seeds, and paired differences between controllers), ``timing.csv`` (compile and run time per
controller) and the figures ``tracking_<case>.png`` (x, y, z against time with the reference)
and ``error_<case>.png`` (position error against time); ``config.json`` holds the resolved
settings.

``--world flight`` flies the same cases in the calibrated world (`studies/flight_world.py`,
``configs/presets/flight.yaml``): the two noisy cases get the fitted sensor noise in place of
`default_noise()` and the fitted turbulence, thrust noise and gain errors and ground effect;
the three deterministic cases stay as they are (their rough terms at zero intensity).
Default output then results/chapter4_flight.

Usage: python studies/chapter4.py [--out results/chapter4] [--seeds 20] [--world calm|flight]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pandas as pd

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from qbjax.core.controllers import get_controller  # noqa: E402
from qbjax.core.params import hover_force, nominal_params  # noqa: E402
from qbjax.core.reference import Square  # noqa: E402
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows  # noqa: E402
from qbjax.core.scenario import (  # noqa: E402
    DEFAULT_SENSOR_SIGMA,
    make_scenario,
    no_disturbance,
    stack,
)
from qbjax.report.figures import REF_STYLE, STYLE  # noqa: E402
from qbjax.report.tables import to_markdown, window_table  # noqa: E402

try:  # run as a script (studies/ on sys.path) or imported as studies.chapter4
    from flight_world import World, add_world_args, load_world  # noqa: E402
except ImportError:  # pragma: no cover
    from studies.flight_world import World, add_world_args, load_world  # noqa: E402

CONTROLLERS = ("flc", "flc_att", "smc", "bsc", "smc_ff", "bsc_ff", "smc_sign")
# the thesis' order, the FLC variant by FLC; then the variants of SMC and BSC that track the
# desired attitude's derivatives along the model (`smc_ff`, `bsc_ff`), and SMC with the
# thesis' pure sign law (delta = 0, `smc_sign`).
LABELS = {"flc_att": "FLC-att", "smc_ff": "SMC-ff", "bsc_ff": "BSC-ff",
          "smc_sign": "SMC-sign"}  # table and legend names (others: upper case)
COLORS = {"flc": "C0", "smc": "C1", "bsc": "C2", "flc_att": "C3", "smc_ff": "C4",
          "bsc_ff": "C5", "smc_sign": "C6"}  # thesis' three as before
FIGURE_CONTROLLERS = ("flc", "flc_att", "smc", "bsc", "smc_ff", "bsc_ff")
PAIRS = (("smc", "bsc"), ("bsc", "flc"), ("smc", "flc"),
         ("flc_att", "flc"), ("smc", "flc_att"), ("bsc", "flc_att"),
         ("smc_ff", "smc"), ("bsc_ff", "bsc"), ("smc_ff", "bsc_ff"), ("bsc_ff", "flc"),
         ("bsc_ff", "flc_att"), ("smc_sign", "smc"))
GYRO_AMP = 100.0  # rad/s, amplitude of Omega(t) (module docstring)
GYRO_FREQ = 0.5  # Hz
RECORD_EVERY = 10  # control periods (50 ms) between recorded samples


def label(c: str) -> str:
    """A controller's name in tables and legends."""
    return LABELS.get(c, c.upper())


def gyro(phase: float):
    """The gyroscopic disturbance Omega(t) = GYRO_AMP sin(2 pi GYRO_FREQ t + phase)."""
    return dataclasses.replace(
        no_disturbance(),
        gyro_amp=jnp.asarray(GYRO_AMP, jnp.float32),
        gyro_freq=jnp.asarray(GYRO_FREQ, jnp.float32),
        gyro_phase=jnp.asarray(phase, jnp.float32),
    )


def build_cases(seeds: int, world: World | None = None):
    """Scenario batch and the case each entry belongs to (list of names, same length).

    `world` (default: calm) sets the noisy cases' sensor noise and rough terms."""
    world = world if world is not None else load_world("calm")
    calm, noise, rough = world.calm_rough(), world.noise, world.rough
    p0 = nominal_params(drag=False)
    p1 = nominal_params(drag=True)
    # Gyro phase per seed: =U(0, 2 pi), one split for the whole draw.
    phases = np.asarray(jax.random.uniform(jax.random.key(4), (seeds,), maxval=2 * np.pi))
    scs, names = [], []
    scs.append(make_scenario(p0, rough=calm)), names.append("nominal")
    scs.append(make_scenario(p1, rough=calm)), names.append("drag")
    scs.append(make_scenario(p1, disturbance=gyro(0.0), rough=calm)), names.append("drag+gyro")
    for s in range(seeds):
        scs.append(make_scenario(p0, noise=noise, seed=s, rough=rough)), names.append("noise")
    for s in range(seeds):
        scs.append(make_scenario(p1, noise=noise, disturbance=gyro(float(phases[s])),
                                 seed=s, rough=rough))
        names.append("drag+gyro+noise")
    return stack(scs), names


def entry(c: str):
    """(registered controller, default gains) of a study label."""
    if c == "smc_sign":
        g = get_controller("smc").default_gains()
        return "smc", dataclasses.replace(g, delta=jnp.zeros_like(g.delta))
    return c, get_controller(c).default_gains()


def run(cfg: SimConfig, batch, names):
    """Fly the batch with every controller; returns outputs (NumPy) and timings."""
    nominal = nominal_params(drag=False)
    outs, timing = {}, []
    for c in CONTROLLERS:
        name, gains = entry(c)
        fn = make_rollout(cfg, name)
        t0 = time.perf_counter()
        compiled = fn.lower(gains, nominal, batch).compile()
        t1 = time.perf_counter()
        out = jax.block_until_ready(compiled(gains, nominal, batch))
        t2 = time.perf_counter()
        outs[c] = jax.tree.map(np.asarray, out)
        n = len(names)
        timing.append({"controller": c, "compile_s": t1 - t0, "run_s": t2 - t1,
                       "rollouts": n, "drone_steps_per_s": n * cfg.n_control / (t2 - t1)})
    return outs, pd.DataFrame(timing)


def t_interval(x: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t interval of the mean."""
    from scipy.stats import t as student_t

    x = np.asarray(x, np.float64)
    n = len(x)
    if n < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(student_t.ppf(0.975, n - 1) * x.std(ddof=1) / np.sqrt(n))


def summaries(outs, names, case_order):
    names = np.asarray(names)
    p = nominal_params()
    hover_effort = 4.0 * float(hover_force(p)) ** 2
    rows = []
    for case in case_order:
        idx = np.where(names == case)[0]
        for c in CONTROLLERS:
            o = outs[c]
            r = {"case": case, "controller": c, "runs": len(idx)}
            for key in ("rmse", "max_err", "effort", "sat_time"):
                m, h = t_interval(o[key][idx])
                r[key] = m
                r[key + "_ci95"] = h
            for j, ax in enumerate("xyz"):
                r[f"rmse_{ax}"] = float(np.mean(o["rmse_xyz"][idx, j]))
            # Effort above the hover share, and the command jitter: RMS change of the rotor
            # commands between recorded samples (50 ms apart) over sqrt(2), i.e. the std of
            # their fast part; the thesis' "jumpy" inputs.
            r["effort_above_hover"] = float(np.mean(o["effort"][idx])) - hover_effort
            dF = np.diff(o["record"]["F_cmd"][idx], axis=1)
            r["cmd_jitter"] = float(np.sqrt(np.mean(dF * dF) / 2.0))
            r["crashed"] = int(np.sum(o["crashed"][idx]))
            for k, v in o["ctrl"].items():
                r[k] = float(np.mean(v[idx]))
            rows.append(r)
    return pd.DataFrame(rows)


def paired(outs, names, case):
    """Per-seed RMSE differences between controllers (same noise): mean and 95 % interval."""
    idx = np.where(np.asarray(names) == case)[0]
    rows = []
    for a, b in PAIRS:
        d = outs[a]["rmse"][idx] - outs[b]["rmse"][idx]
        m, h = t_interval(d)
        rows.append({"case": case, "difference": f"{a} - {b}", "mean": m, "ci95": h,
                     "first_lower_in": int(np.sum(d < 0)), "of": len(idx)})
    return pd.DataFrame(rows)


def window_tables(cfg, outs, names, case):
    idx = np.where(np.asarray(names) == case)[0]
    ref_mean, _ = reference_rows(cfg)
    rows = {label(c): (np.nanmean(outs[c]["win_mean"][idx], axis=0),
                        np.nanmean(outs[c]["win_var"][idx], axis=0)) for c in CONTROLLERS}
    return {ax: window_table(ref_mean, rows, ax) for ax in "xyz"}


def figures(outs, names, case, out_dir: Path) -> list[Path]:
    i = names.index(case)  # first run of the case (seed 0 for the noisy ones)
    written = []
    with plt.rc_context(STYLE):
        for kind in ("tracking", "error"):
            fig, axs = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True)
            rec0 = outs[FIGURE_CONTROLLERS[0]]["record"]
            t, ref = rec0["t"][i], rec0["ref"][i]
            for j, (ax, lab) in enumerate(zip(axs, "xyz", strict=True)):
                if kind == "tracking":  # on top of the flights, which hide it otherwise
                    ax.plot(t, ref[:, j], zorder=5, **REF_STYLE)
                for c in FIGURE_CONTROLLERS:
                    pos = outs[c]["record"]["state"][i][:, 2 * j]
                    y = pos if kind == "tracking" else 1e3 * (ref[:, j] - pos)
                    ax.plot(t, y, color=COLORS[c], label=label(c), linewidth=1.0)
                ax.set_ylabel(f"{lab} [m]" if kind == "tracking" else f"e_{lab} [mm]")
            axs[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4)
            axs[-1].set_xlabel("time [s]")
            title = "Position tracking" if kind == "tracking" else "Position error (ref - actual)"
            seed = " (seed 0)" if "noise" in case else ""
            fig.suptitle(f"{title}, {case}{seed}", y=1.0)
            path = out_dir / f"{kind}_{case.replace('+', '_')}.png"
            fig.savefig(path, bbox_inches="tight")
            plt.close(fig)
            written.append(path)
    return written


def command_variation(cfg: SimConfig, batch, names, cases=("nominal", "noise")):
    """Chattering of SMC's switching laws: total variation of the rotor commands per
    second, sum_i sum_k |F_i(k+1) - F_i(k)| / T, at the full 200 Hz control rate, for the
    boundary layer (default) and the pure sign law (delta = 0), on the given cases."""
    nominal = nominal_params(drag=False)
    idx = np.concatenate([np.where(np.asarray(names) == c)[0][:5] for c in cases])
    sub = jax.tree.map(lambda v: v[idx], batch)
    full = cfg.replace(record_every=1)
    rows = []
    for c in ("smc", "smc_sign", "smc_ff"):
        name, gains = entry(c)
        rec = jax.tree.map(np.asarray, make_rollout(full, name)(gains, nominal, sub))
        F = rec["record"]["F_cmd"].astype(np.float64)
        tv = np.abs(np.diff(F, axis=1)).sum(axis=(1, 2)) / cfg.square.duration
        for case in cases:
            sel = np.asarray(names)[idx] == case
            rows.append({"controller": c, "case": case, "runs": int(sel.sum()),
                         "command_tv_N_per_s": float(tv[sel].mean()),
                         "rmse": float(rec["rmse"][sel].mean()),
                         "crashed": int(rec["crashed"][sel].sum())})
    return pd.DataFrame(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None,
                    help="default results/chapter4 (calm), results/chapter4_flight (flight)")
    ap.add_argument("--seeds", type=int, default=20)
    add_world_args(ap)
    args = ap.parse_args(argv)
    world = load_world(args.world, args.preset)
    out_dir = Path(args.out or ("results/chapter4" if args.world == "calm"
                                else f"results/chapter4_{args.world}"))
    out_dir.mkdir(parents=True, exist_ok=True)

    # noise=True everywhere: with sigma = 0 the measurement is exact, and one compiled
    # rollout per controller serves every case.
    cfg = SimConfig(square=Square(altitude=0.4), noise=True, record_every=RECORD_EVERY)
    batch, names = build_cases(args.seeds, world)
    outs, timing = run(cfg, batch, names)
    case_order = ("nominal", "drag", "drag+gyro", "noise", "drag+gyro+noise")

    resolved = {
        "sim": dataclasses.asdict(cfg),
        "seeds": args.seeds,
        "world": world.describe(),
        "cases": list(case_order),
        "gyro": {"amp_rad_s": GYRO_AMP, "freq_hz": GYRO_FREQ, "phase": "U(0, 2 pi) per seed"},
        "noise_sigma": list(DEFAULT_SENSOR_SIGMA),
        "plant_drag": float(nominal_params(drag=True).dx),
        "controller_model": "nominal_params(drag=False)",
        "gains": {c: jax.tree.map(lambda v: np.asarray(v).tolist(),
                                  dataclasses.asdict(entry(c)[1]))
                  for c in CONTROLLERS},
    }
    (out_dir / "config.json").write_text(json.dumps(resolved, indent=1, default=str))

    summ = summaries(outs, names, case_order)
    pair = pd.concat([paired(outs, names, c) for c in ("noise", "drag+gyro+noise")])
    summ.to_csv(out_dir / "summary.csv", index=False)
    pair.to_csv(out_dir / "paired.csv", index=False)
    timing.to_csv(out_dir / "timing.csv", index=False)

    md = ["# Chapter 4 comparison: summary", ""]
    show = summ[["case", "controller", "runs", "rmse", "rmse_ci95", "rmse_x", "rmse_y",
                 "rmse_z", "max_err", "max_err_ci95", "effort", "effort_above_hover",
                 "cmd_jitter", "sat_time", "crashed"]]
    md.append(to_markdown(show.set_index(["case", "controller"])))
    md += ["RMSE, max error [m]; effort = mean sum F_i^2 [N^2], effort_above_hover = effort "
           "- 4 (m g / 4)^2; cmd_jitter = std of the fast part of the rotor commands [N] "
           "(RMS change between samples 50 ms apart / sqrt 2); sat_time [s]; ci95 = "
           "half-width of the 95 % t-interval over seeds.", "",
           "## Paired RMSE differences (same noise sequence per seed) [m]", ""]
    md.append(to_markdown(pair.set_index(["case", "difference"]), sig=3))
    chat = command_variation(cfg, batch, names)
    chat.to_csv(out_dir / "chattering.csv", index=False)
    md += ["", "## Chattering: rotor command total variation [N/s]", "",
           to_markdown(chat.set_index(["controller", "case"]), sig=3),
           "sum over rotors and control periods of |F_i(k+1) - F_i(k)| over the 84 s "
           "flight, at the full 200 Hz rate; smc_sign: SMC with the thesis' pure sign law "
           "(delta = 0), smc: the boundary layer (default); noise: the first 5 seeds.", ""]
    md += ["", "## Timing (this machine)", "", to_markdown(timing.set_index("controller"))]
    (out_dir / "summary.md").write_text("\n".join(md))

    wmd = ["# Per-window mean and variance (layout of Tables 4-1..4-3)", "",
           "Positions [m], variances [m^2] over the thesis windows [s]; noisy cases "
           f"averaged over {args.seeds} seeds.", ""]
    for case in case_order:
        tabs = window_tables(cfg, outs, names, case)
        long = pd.concat({ax: df for ax, df in tabs.items()}, names=["axis"])
        long.to_csv(out_dir / f"windows_{case.replace('+', '_')}.csv")
        wmd.append(f"## {case}\n")
        for ax, df in tabs.items():
            wmd.append(to_markdown(df, title=f"position {ax}"))
    (out_dir / "windows.md").write_text("\n".join(wmd))

    for case in ("nominal", "drag+gyro+noise"):
        figures(outs, names, case, out_dir)

    print(show.to_string(index=False))
    print(pair.to_string(index=False))
    print(chat.to_string(index=False))
    print(timing.to_string(index=False))


if __name__ == "__main__":
    main()
