"""The thesis' Chapter 5 scenario in simulation: SMC, PFTC, AFTC-oracle and AFTC-FDD.

A 15 % loss of effectiveness of rotor 4 at t = 20 s (§5.2.1) on the Chapter 5 square
(altitude 0.5 m), flown from the ground by

    smc          the SMC of Chapter 4 (eq. 4-24), no fault tolerance
    pftc         the passive fault-tolerant SMC (§5.2.1, eq. 5-1..5-3)
    aftc_oracle  the active one (§5.2.2), told the fault's size and time, as in the thesis
    aftc         the active one with the fault found by the FDD (`qbjax.core.controllers.fdd`)

with their default gains. Plant and controller model are `nominal_params()` (drag 0.05 1/s
on every axis, known to the controllers). Conditions, SEEDS seeds each (the same noise
sequence per seed for every controller, so per-seed differences are paired):

    healthy      no fault, sensor noise (what fault tolerance costs; FDD false alarms)
    fault        the thesis' fault, sensor noise
    fault+dist   the fault and extra disturbance: the true mass and inertias off the model
                 by U(-10, 10) %, a gyroscopic Omega(t) = 100 sin(2 pi 0.5 t + phase) rad/s
                 and a wind of U(-0.2, 0.2) m/s^2 per horizontal axis plus a 0.3 m/s^2,
                 0.2 Hz gust in a random direction (thesis §5.3.3: "if there is extra
                 disturbance other than the faults, passive fault-tolerant control is more
                 vulnerable")

Noise is `qbjax.core.scenario.default_noise()` (2 mm, 1 cm/s, 5 mrad, 0.02 rad/s).

Writes under --out (default results/chapter5): ``windows.md`` / ``windows_<case>.csv``
(Tables 5-1..5-3 layout: per-window mean and variance of x, y, z, seed-averaged),
``summary.csv`` / ``summary.md`` (RMSE, RMSE and z-RMSE after the fault, peak deviation after
the fault, recovery time to 5 cm, effort, saturation, crashes, FDD detection, delay,
isolation and estimate; mean and 95 % t-interval over seeds), ``paired.csv`` (per-seed
differences between controllers), the figure set of seed 0 of the fault case
(``path3d``, ``tracking``, ``attitude``, ``inputs``, ``forces`` with the onset marked, and
``fault_zoom``: errors and roll over 18-30 s), ``pftc_design.csv`` (the PFTC loop-shape
candidates of `qbjax.core.controllers.pftc`), ``fdd_uncertainty.csv`` (the FDD over the first
--uncertain sampled flights of configs/fault15.yaml, with and without their fault: the
true plant off the model by up to 10 % in mass and inertias, 20 % in rotor bandwidth, the
identified spread of the yaw gain, random gyroscopic disturbance) and ``config.json``.

``--world flight`` flies the three cases in the calibrated world (`studies/flight_world.py`,
``configs/presets/flight.yaml``): the fitted sensor noise in place of `default_noise()` and
the fitted turbulence, thrust noise and gain errors and ground effect on every flight; the
FDD check then samples configs/fault15_flight.yaml and the default output is
results/chapter5_flight. The PFTC candidates (a design step) stay in the calm world.

Usage: python studies/chapter5.py [--out results/chapter5] [--seeds 20] [--skip-design]
                                  [--uncertain 40] [--study configs/fault15.yaml]
                                  [--world calm|flight]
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

from qbjax.core.controllers import (  # noqa: E402
    fdd,  # noqa: E402
    get_controller,
    pftc,
)
from qbjax.core.params import Params, nominal_params  # noqa: E402
from qbjax.core.reference import Square  # noqa: E402
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows  # noqa: E402
from qbjax.core.scenario import (  # noqa: E402
    DEFAULT_SENSOR_SIGMA,
    default_noise,
    make_scenario,
    no_disturbance,
    rotor_fault,
    stack,
)
from qbjax.report.figures import STYLE, flight_figures  # noqa: E402
from qbjax.report.tables import fmt_sig, to_markdown, window_table  # noqa: E402

try:  # run as a script (studies/ on sys.path) or imported as studies.chapter5
    from flight_world import World, add_world_args, load_world  # noqa: E402
except ImportError:  # pragma: no cover
    from studies.flight_world import World, add_world_args, load_world  # noqa: E402

CONTROLLERS = ("smc", "pftc", "aftc_oracle", "aftc")
LABELS = {"smc": "SMC", "pftc": "PFTC", "aftc_oracle": "AFTC-oracle", "aftc": "AFTC-FDD"}
FAULT = {"rotor": 4, "k": 0.15, "onset": 20.0}
CASES = ("healthy", "fault", "fault+dist")
RECORD_EVERY = 10  # control periods (50 ms) between recorded samples
GYRO_AMP, GYRO_FREQ = 100.0, 0.5  # rad/s, Hz (as Chapter 4's robustness runs)
WIND_MEAN, GUST_AMP, GUST_FREQ = 0.2, 0.3, 0.2  # m/s^2, m/s^2, Hz
PARAM_SPREAD = 0.10  # mass and inertias: U(-10, 10) %


def disturbed(key, nominal: Params, seed: int):
    """The fault+dist scenario of one seed (module docstring); one key split per factor."""
    k_par, k_phase, k_wind, k_gdir, k_gphase = jax.random.split(jax.random.fold_in(key, seed), 5)
    # Mass and inertias: =U(-10, 10) % each.
    f = 1.0 + PARAM_SPREAD * jax.random.uniform(k_par, (4,), minval=-1.0, maxval=1.0)
    p = nominal.replace(m=nominal.m * f[0], Jx=nominal.Jx * f[1], Jy=nominal.Jy * f[2],
                        Jz=nominal.Jz * f[3])
    # Gyro phase: =U(0, 2 pi). Wind: =U(-0.2, 0.2) m/s^2 on x and y. Gust direction and
    # phase: =U(0, 2 pi).
    gdir = jax.random.uniform(k_gdir, (), maxval=2 * np.pi)
    wind = jnp.concatenate([jax.random.uniform(k_wind, (2,), minval=-WIND_MEAN,
                                               maxval=WIND_MEAN), jnp.zeros(1)])
    gust = GUST_AMP * jnp.array([jnp.cos(gdir), jnp.sin(gdir), 0.0])
    dist = dataclasses.replace(
        no_disturbance(),
        gyro_amp=jnp.asarray(GYRO_AMP, jnp.float32),
        gyro_freq=jnp.asarray(GYRO_FREQ, jnp.float32),
        gyro_phase=jax.random.uniform(k_phase, (), maxval=2 * np.pi),
        wind_mean=wind.astype(jnp.float32),
        gust_amp=gust.astype(jnp.float32),
        gust_freq=jnp.asarray(GUST_FREQ, jnp.float32),
        gust_phase=jax.random.uniform(k_gphase, (), maxval=2 * np.pi),
    )
    return p, dist


def build_cases(seeds: int, world: World | None = None):
    """Scenario batch and case names; `world` (default: calm) sets every flight's sensor
    noise and rough terms."""
    world = world if world is not None else load_world("calm")
    noise, rough = world.noise, world.rough
    nominal = nominal_params()
    fault = rotor_fault(FAULT["rotor"], FAULT["k"], FAULT["onset"])
    key = jax.random.key(5)
    scs, names = [], []
    for s in range(seeds):
        scs.append(make_scenario(nominal, noise=noise, seed=s, rough=rough))
        names.append("healthy")
    for s in range(seeds):
        scs.append(make_scenario(nominal, noise=noise, seed=s, fault=fault, rough=rough))
        names.append("fault")
    for s in range(seeds):
        p, dist = disturbed(key, nominal, s)
        scs.append(make_scenario(p, noise=noise, seed=s, fault=fault, disturbance=dist,
                                 rough=rough))
        names.append("fault+dist")
    return stack(scs), names


def run(cfg: SimConfig, batch):
    nominal = nominal_params()
    outs, timing = {}, []
    for c in CONTROLLERS:
        gains = get_controller(c).default_gains()
        t0 = time.perf_counter()
        out = jax.block_until_ready(make_rollout(cfg, c)(gains, nominal, batch))
        timing.append({"controller": c, "seconds": time.perf_counter() - t0})
        rep = fdd.detection_report(out["ctrl"], batch.fault) if "fdd_time" in out["ctrl"] else {}
        outs[c] = jax.tree.map(np.asarray, {**out, "fdd": rep})
    return outs, pd.DataFrame(timing)


def t_interval(x) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t interval (NaNs dropped)."""
    from scipy.stats import t as student_t

    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return float("nan"), float("nan")
    if n < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(student_t.ppf(0.975, n - 1) * x.std(ddof=1) / np.sqrt(n))


METRICS = ("rmse", "pf_rmse", "pf_z_rmse", "pf_max_err", "recovery_time", "effort", "sat_time")


def summaries(outs, names):
    names = np.asarray(names)
    rows = []
    for case in CASES:
        idx = np.where(names == case)[0]
        for c in CONTROLLERS:
            o = outs[c]
            r = {"case": case, "controller": LABELS[c], "runs": len(idx),
                 "crashed": int(np.sum(o["crashed"][idx]))}
            for key in METRICS:
                r[key], r[key + "_ci95"] = t_interval(o[key][idx])
            r["pf_max_err_worst"] = float(np.nanmax(o["pf_max_err"][idx])) if case != "healthy" \
                else float("nan")
            if o["fdd"]:
                c_ = o["ctrl"]
                det = c_["fdd_detected"][idx]
                r["fdd_detected"] = int(np.sum(det))
                r["fdd_false_alarms"] = int(np.sum(o["fdd"]["false_alarm"][idx]))
                r["fdd_correct"] = int(np.sum(o["fdd"]["correct"][idx]
                                              & (c_["fdd_rotor"][idx] == FAULT["rotor"])))
                d = o["fdd"]["delay"][idx]
                r["fdd_delay_median"] = float(np.nanmedian(d)) if np.any(np.isfinite(d)) \
                    else float("nan")
                r["fdd_delay_max"] = float(np.nanmax(d)) if np.any(np.isfinite(d)) \
                    else float("nan")
                r["fdd_k_final"], r["fdd_k_final_ci95"] = t_interval(c_["fdd_k"][idx])
            rows.append(r)
    return pd.DataFrame(rows)


def paired(outs, names):
    """Per-seed differences (same noise and disturbance) of the post-fault metrics."""
    names = np.asarray(names)
    rows = []
    for case in ("fault", "fault+dist"):
        idx = np.where(names == case)[0]
        for a, b in (("aftc_oracle", "pftc"), ("aftc", "pftc"), ("pftc", "smc"),
                     ("aftc", "aftc_oracle")):
            for key in ("pf_rmse", "pf_max_err"):
                d = outs[a][key][idx] - outs[b][key][idx]
                m, h = t_interval(d)
                rows.append({"case": case, "difference": f"{LABELS[a]} - {LABELS[b]}",
                             "metric": key, "mean": m, "ci95": h,
                             "first_lower_in": int(np.sum(d < 0)), "of": len(idx)})
    return pd.DataFrame(rows)


def window_tables(cfg, outs, names, case):
    idx = np.where(np.asarray(names) == case)[0]
    ref_mean, _ = reference_rows(cfg)
    rows = {LABELS[c]: (np.nanmean(outs[c]["win_mean"][idx], axis=0),
                        np.nanmean(outs[c]["win_var"][idx], axis=0)) for c in CONTROLLERS}
    return {ax: window_table(ref_mean, rows, ax) for ax in "xyz"}


def zoom_figure(outs, i: int, path: Path):
    """Position error and roll of each controller around the fault (seed 0)."""
    with plt.rc_context(STYLE):
        fig, axs = plt.subplots(4, 1, figsize=(7.5, 7.5), sharex=True)
        t = outs[CONTROLLERS[0]]["record"]["t"][i]
        sel = (t >= 18.0) & (t <= 30.0)
        for k, c in enumerate(CONTROLLERS):
            rec = outs[c]["record"]
            e = rec["ref"][i] - rec["state"][i][:, [0, 2, 4]]
            for j in range(3):
                axs[j].plot(t[sel], 1e3 * e[sel, j], color=f"C{k}", label=LABELS[c])
            axs[3].plot(t[sel], np.degrees(rec["state"][i][sel, 8]), color=f"C{k}")
        for j, lab in enumerate(("e_x [mm]", "e_y [mm]", "e_z [mm]", "roll φ [deg]")):
            axs[j].axvline(FAULT["onset"], color="tab:red", linestyle=":", linewidth=1.0)
            axs[j].set_ylabel(lab)
        det = outs["aftc"]["ctrl"]["fdd_time"][i]
        if np.isfinite(det):
            for ax in axs:
                ax.axvline(det, color="C3", linestyle="--", linewidth=0.8)
        axs[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4)
        axs[-1].set_xlabel("time [s]")
        fig.suptitle(f"Around the fault: {int(100 * FAULT['k'])} % loss of rotor "
                     f"{FAULT['rotor']} at {FAULT['onset']:g} s (dotted); AFTC-FDD detection "
                     "(dashed); seed 0", y=1.0)
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)


def forces_figure(outs, i: int, path: Path):
    """F1..F4 of each controller: commanded over the whole flight; 19-24 s delivered (after
    the loss, thick) and commanded (thin). Seed 0 of the fault case.

    After the onset every controller commands more of rotor 4 (SMC and PFTC through their
    integrals, AFTC by (1 - k)^-1 at once) so that it delivers its share again.
    """
    with plt.rc_context(STYLE):
        fig, axs = plt.subplots(4, 2, figsize=(9, 7.5), sharex="col",
                                gridspec_kw={"width_ratios": [2.2, 1]})
        for k, c in enumerate(CONTROLLERS):
            rec = outs[c]["record"]
            t = rec["t"][i]
            zoom = (t >= 19.0) & (t <= 24.0)
            for j in range(4):
                axs[j, 0].plot(t, rec["F_cmd"][i][:, j], color=f"C{k}", linewidth=0.8,
                               label=LABELS[c])
                axs[j, 1].plot(t[zoom], rec["F"][i][zoom, j], color=f"C{k}", linewidth=1.0)
                axs[j, 1].plot(t[zoom], rec["F_cmd"][i][zoom, j], color=f"C{k}", linewidth=0.6,
                               alpha=0.6)
        for j in range(4):
            axs[j, 0].set_ylabel(f"F{j + 1} [N]")
            for ax in axs[j]:
                ax.axvline(FAULT["onset"], color="tab:red", linestyle=":", linewidth=1.0)
            axs[j, 0].set_ylim(2.8, 4.8)
            axs[j, 1].set_ylim(2.8, 4.8)
        axs[0, 0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), ncol=4)
        axs[-1, 0].set_xlabel("time [s]")
        axs[-1, 1].set_xlabel("time [s]")
        axs[0, 1].set_title("19-24 s: delivered (thick), commanded (thin)", fontsize=9)
        fig.suptitle("Rotor forces: commanded, whole flight (left); fault onset dotted; "
                     "seed 0", y=1.0)
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)


def pftc_design(out_dir: Path) -> pd.DataFrame:
    """The PFTC loop-shape candidates (`qbjax.core.controllers.pftc`, step 2), flown on 7 cases."""
    cfg = SimConfig(square=Square(altitude=0.5))
    nominal = nominal_params()
    cases = [(4, 0.0), (4, 0.15), (4, 0.25), (4, 0.35), (4, 0.45), (1, 0.15), (1, 0.3)]
    batch = stack([make_scenario(nominal, noise=default_noise(), seed=i,
                                 fault=rotor_fault(r, k, 20.0))
                   for i, (r, k) in enumerate(cases)])
    smc = get_controller("smc").default_gains()
    b = np.array(pftc.channel_input_gain(nominal))
    smc_shape = tuple(
        (float(smc.lam[i]), float(smc.kp[i]), float(b[i] * smc.ks[i] / smc.delta[i]))
        for i in range(6))
    default = (pftc.LOOP_XY, pftc.LOOP_XY, pftc.LOOP_Z, pftc.LOOP_ATT, pftc.LOOP_ATT,
               pftc.LOOP_YAW)

    def with_att(shape, att):
        return shape[:3] + (att, att) + shape[5:]

    candidates = {
        "SMC's loop shape": smc_shape,
        "attitude (8, 12, 8)": with_att(smc_shape, (8.0, 12.0, 8.0)),
        "attitude (8, 16, 8)": with_att(smc_shape, (8.0, 16.0, 8.0)),
        "attitude (8, 24, 8)": with_att(smc_shape, (8.0, 24.0, 8.0)),
        "attitude (8, 16, 12)": with_att(smc_shape, (8.0, 16.0, 12.0)),
        "attitude (8, 20, 10)": with_att(smc_shape, (8.0, 20.0, 10.0)),
        "default": default,
    }
    auth = np.array(pftc.fault_authority(nominal, pftc.DESIGN_LOSS))
    run_ = make_rollout(cfg, "pftc")
    rows = []
    for name, shape in candidates.items():
        lam, kp, K = (np.array(col) for col in zip(*shape, strict=True))
        g = pftc.PFTCGains(lam=jnp.asarray(lam, jnp.float32), kp=jnp.asarray(kp, jnp.float32),
                           kps=jnp.asarray(K / b, jnp.float32),
                           delta=jnp.asarray(auth / K, jnp.float32))
        out = jax.tree.map(np.asarray, run_(g, nominal, batch))
        for j, (r, k) in enumerate(cases):
            rows.append({"candidate": name, "rotor": r, "k": k, "crashed": bool(out["crashed"][j]),
                         "rmse": float(out["rmse"][j]), "max_err": float(out["max_err"][j]),
                         "shape (lam, kp, K) x y z theta phi psi": str(shape)})
    df = pd.DataFrame(rows)
    df.to_csv(out_dir / "pftc_design.csv", index=False)
    return df


def fdd_under_uncertainty(out_dir: Path, n: int, study_path: str) -> pd.DataFrame:
    """The FDD in the study `study_path` (configs/fault15.yaml: parameter uncertainty, noise,
    gyroscopic disturbance), its first n sampled flights with their fault and without."""
    from qbjax.core.scenario import no_fault
    from qbjax.study import load_study
    from qbjax.study.sampling import sample_scenarios

    study = load_study(study_path)
    faulty, _ = sample_scenarios(study, np.arange(n))
    healthy = faulty.replace(fault=jax.tree.map(lambda v: jnp.broadcast_to(v, (n, *v.shape)),
                                                no_fault()))
    cfg = SimConfig(square=Square(altitude=0.5))
    run_ = make_rollout(cfg, "aftc")
    rows = []
    for case, batch in (("fault-free", healthy), ("fault", faulty)):
        out = jax.tree.map(np.asarray, run_(get_controller("aftc").default_gains(),
                                            nominal_params(), batch))
        c = out["ctrl"]
        d = c["fdd_delay"]
        rows.append({"study": study_path, "case": case, "flights": n,
                     "crashed": int(np.sum(out["crashed"])),
                     "detected": int(np.sum(c["fdd_detected"])),
                     "false_alarms": int(np.sum(c["fdd_false_alarm"])),
                     "correct": int(np.sum(c["fdd_correct"])),
                     "delay_median": float(np.nanmedian(d)) if np.any(np.isfinite(d)) else None,
                     "delay_max": float(np.nanmax(d)) if np.any(np.isfinite(d)) else None,
                     "k_min": float(np.nanmin(c["fdd_k"])) if np.any(np.isfinite(c["fdd_k"]))
                     else None,
                     "k_max": float(np.nanmax(c["fdd_k"])) if np.any(np.isfinite(c["fdd_k"]))
                     else None})
    df = pd.DataFrame(rows)
    df.to_csv(out_dir / "fdd_uncertainty.csv", index=False)
    return df


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None,
                    help="default results/chapter5 (calm), results/chapter5_flight (flight)")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--skip-design", action="store_true", help="skip the PFTC candidates")
    ap.add_argument("--uncertain", type=int, default=40,
                    help="flights of the FDD check under the uncertainty study (0: skip)")
    ap.add_argument("--study", default=None,
                    help="the uncertainty study of that check (default configs/fault15.yaml; "
                    "configs/fault15_flight.yaml with --world flight)")
    add_world_args(ap)
    args = ap.parse_args(argv)
    world = load_world(args.world, args.preset)
    if args.study is None:
        args.study = ("configs/fault15.yaml" if args.world == "calm"
                      else f"configs/fault15_{args.world}.yaml")
    out_dir = Path(args.out or ("results/chapter5" if args.world == "calm"
                                else f"results/chapter5_{args.world}"))
    out_dir.mkdir(parents=True, exist_ok=True)

    cfg = SimConfig(square=Square(altitude=0.5), noise=True, record_every=RECORD_EVERY)
    batch, names = build_cases(args.seeds, world)
    outs, timing = run(cfg, batch)

    resolved = {
        "sim": dataclasses.asdict(cfg), "seeds": args.seeds, "cases": list(CASES),
        "world": world.describe(),
        "fault": FAULT, "noise_sigma": list(DEFAULT_SENSOR_SIGMA),
        "fault+dist": {"param_spread": PARAM_SPREAD, "gyro_amp_rad_s": GYRO_AMP,
                       "gyro_freq_hz": GYRO_FREQ, "wind_mean_max": WIND_MEAN,
                       "gust_amp": GUST_AMP, "gust_freq_hz": GUST_FREQ},
        "model": "nominal_params() (drag known)",
        "gains": {c: jax.tree.map(lambda v: np.asarray(v).tolist(),
                                  dataclasses.asdict(get_controller(c).default_gains()))
                  for c in CONTROLLERS},
    }
    (out_dir / "config.json").write_text(json.dumps(resolved, indent=1, default=str))

    summ = summaries(outs, names)
    pair = paired(outs, names)
    summ.to_csv(out_dir / "summary.csv", index=False)
    pair.to_csv(out_dir / "paired.csv", index=False)

    md = ["# Chapter 5 scenario: summary", "",
          f"{int(100 * FAULT['k'])} % loss of rotor {FAULT['rotor']} at {FAULT['onset']:g} s, "
          f"0.5 m square, "
          + ("default sensor noise" if args.world == "calm" else
             f"the calibrated world ({Path(args.preset).name})")
          + f", {args.seeds} seeds per case.", ""]
    cols = ["case", "controller", "crashed", "rmse", "pf_rmse", "pf_rmse_ci95", "pf_z_rmse",
            "pf_max_err", "pf_max_err_ci95", "pf_max_err_worst", "recovery_time", "effort",
            "sat_time"]
    md.append(to_markdown(summ[cols].set_index(["case", "controller"]), sig=3, number=fmt_sig))
    md += ["rmse over the flight, pf_* after the onset [m]; pf_max_err the peak deviation "
           "after the onset (mean, ci95, worst seed); recovery_time [s] until the error stays "
           "under 5 cm (64 s: never, i.e. not before the landing ends the record); effort = "
           "mean sum F_i^2 [N^2]; sat_time [s] with a rotor at a limit. ci95: half-width of "
           "the 95 % t-interval over seeds.", "", "## FDD (AFTC-FDD)", ""]
    fcols = ["case", "controller", "fdd_detected", "fdd_false_alarms", "fdd_correct",
             "fdd_delay_median", "fdd_delay_max", "fdd_k_final", "fdd_k_final_ci95"]
    fsum = summ[summ.controller == "AFTC-FDD"][fcols]
    md.append(to_markdown(fsum.set_index(["case", "controller"]), sig=3, number=fmt_sig))
    md += ["Counts over the seeds; delay after the onset [s]; fdd_k_final: estimated loss of "
           "the isolated rotor at the end of the flight (true 0.15).", "",
           "## Paired differences (same seed) [m]", ""]
    md.append(to_markdown(pair.set_index(["case", "difference", "metric"]), sig=3,
                          number=fmt_sig))
    md += ["", "## Timing (this machine, compile included)", "",
           to_markdown(timing.set_index("controller"), sig=3)]
    (out_dir / "summary.md").write_text("\n".join(md))

    wmd = ["# Per-window mean and variance (layout of Tables 5-1..5-3)", "",
           f"Positions [m], variances [m^2] over the thesis windows [s], averaged over "
           f"{args.seeds} seeds.", ""]
    for case in CASES:
        tabs = window_tables(cfg, outs, names, case)
        long = pd.concat(dict(tabs.items()), names=["axis"])
        long.to_csv(out_dir / f"windows_{case.replace('+', '_')}.csv")
        wmd.append(f"## {case}\n")
        for ax, df in tabs.items():
            n = {"x": "5-1", "y": "5-2", "z": "5-3"}[ax]
            wmd.append(to_markdown(df, title=f"Table {n}: position {ax}", number=fmt_sig))
    (out_dir / "windows.md").write_text("\n".join(wmd))

    i = names.index("fault")  # seed 0 of the fault case
    records = {LABELS[c]: {k: v[i] for k, v in outs[c]["record"].items()} for c in CONTROLLERS}
    flight_figures(records, out_dir, fault_onset=FAULT["onset"])
    forces_figure(outs, i, out_dir / "forces.png")  # replaces the generic, crowded one
    zoom_figure(outs, i, out_dir / "fault_zoom.png")

    if args.uncertain:
        print(fdd_under_uncertainty(out_dir, args.uncertain, args.study).to_string(index=False))
    if not args.skip_design:
        design = pftc_design(out_dir)
        piv = design.pivot_table(index="candidate", columns=["rotor", "k"], values="max_err")
        print(piv.round(3).to_string())

    print(summ[cols].to_string(index=False))
    print(fsum.to_string(index=False))
    print(pair.to_string(index=False))
    print(timing.to_string(index=False))


if __name__ == "__main__":
    main()
