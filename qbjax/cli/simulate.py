"""`qbjax simulate`: one flight (the thesis square by default), its figure set and table."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core.controllers import get_controller, names
from qbjax.core.params import nominal_params
from qbjax.core.reference import WINDOW_NAMES, Square
from qbjax.core.rollout import CRASH_CAUSES, SimConfig, reference_rows, rollout_one
from qbjax.core.scenario import Disturbance, default_noise, make_scenario, no_noise, rotor_fault
from qbjax.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="fly one thesis square and write its figures and per-window table",
        description="Fly one thesis square with one controller; write the thesis' figure "
        "set (3-D path, x/y/z tracking, attitude, u1..u4, F1..F4) and the per-window table "
        "of Tables 4-1..4-3.",
    )
    p.add_argument("--controller", "-c", default="smc", help=f"one of: {', '.join(names())}")
    p.add_argument("--altitude", type=float, default=0.4, help="reference altitude z* [m]")
    p.add_argument("--noise", type=float, default=0.0,
                   help="sensor noise as a multiple of the default sigmas (0: none)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--drag", action=argparse.BooleanOptionalAction, default=False,
                   help="drag in the plant (the controller knows it too)")
    p.add_argument("--gyro", type=float, default=0.0,
                   help="amplitude of the random gyroscopic speed Omega [rad/s]")
    p.add_argument("--fault", default=None, metavar="ROTOR:K:ONSET",
                   help="loss of effectiveness, e.g. 4:0.15:20 (rotor 4 loses 15%% at 20 s)")
    p.add_argument("--disturbance", action="append", default=[], metavar="KEY=VALUE",
                   help="a real flight's disturbance, as in a study's `disturbance:` "
                   "(turb_force_sigma_x=0.05, rotor_noise_sigma=0.03, "
                   "ground_effect_radius=0.127, ...); repeatable")
    p.add_argument("--gains", default=None, help="gains YAML file (default: tuned if present)")
    p.add_argument("--duration", type=float, default=84.0, help="flight duration [s]")
    p.add_argument("--reference", default="square", metavar="KIND|YAML|FILE.csv",
                   help="trajectory: square, circle, figure8, a YAML mapping such as "
                   "'{kind: circle, radius: 1.0, period: 20}' or "
                   "'{kind: waypoints, points: [[10, 1, 0], [20, 1, 1]]}' (the keys of a "
                   "study's reference section), or a CSV file of t,x,y,z[,psi]")
    p.add_argument("--format", default="png", help="figure formats, comma separated")
    p.add_argument("--out", default=None, help="output folder (default results/simulate/CTRL)")
    p.set_defaults(func=run)


def _parse_fault(text: str):
    try:
        rotor, k, onset = text.split(":")
        rotor, k, onset = int(rotor), float(k), float(onset)
    except ValueError:
        raise ConfigError(
            f"--fault: expected ROTOR:K:ONSET such as 4:0.15:20, got {text!r}"
        ) from None
    if not 1 <= rotor <= 4:
        raise ConfigError(f"--fault: rotor must be 1..4, got {rotor}")
    if not 0.0 <= k <= 1.0:
        raise ConfigError(f"--fault: k must be in [0, 1], got {k}")
    return rotor_fault(rotor, k, onset)


def _reference(args):
    """The trajectory `--reference` names, validated as a study's reference section."""
    if args.duration <= 0:
        raise ConfigError(f"--duration: must be > 0, got {args.duration}")
    text = args.reference
    if text == "square":
        return Square(altitude=args.altitude, duration=args.duration)
    import yaml

    from qbjax.study import Sim, Where, parse_reference, validate

    if text.lower().endswith(".csv"):
        raw = {"kind": "csv", "file": text}
    else:
        try:
            raw = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--reference: not YAML: {exc}") from None
    sim = validate(Sim, {"altitude": args.altitude, "duration": args.duration})
    traj = parse_reference(raw, Where(None, "--reference"), Path.cwd(), sim)
    return traj if traj is not None else Square(altitude=args.altitude, duration=args.duration)


def _parse_rough(items: list[str]):
    """`qbjax.core.scenario.Rough` from ``--disturbance KEY=VALUE`` items (None: none given).

    The keys and bounds are the study's (`qbjax.study.ROUGH_FIELDS`); as in a study, a
    term exists only when its intensity is given and not 0.
    """
    from qbjax.core.scenario import make_rough
    from qbjax.study import ROUGH_FIELDS

    vals: dict[str, float] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in ROUGH_FIELDS:
            raise ConfigError(f"--disturbance: expected KEY=VALUE with KEY one of "
                              f"{', '.join(ROUGH_FIELDS)}; got {item!r}")
        try:
            v = float(text)
        except ValueError:
            raise ConfigError(f"--disturbance: {key}: expected a number, got {text!r}") from None
        _, lo, hi = ROUGH_FIELDS[key]
        if not lo <= v <= hi:
            raise ConfigError(f"--disturbance: {key}: must lie in [{lo}, {hi}], got {v}")
        vals[key] = v
    if not any(v for k, v in vals.items() if not k.endswith(("_tau", "_height"))):
        return None
    d = {k: vals.get(k, default) for k, (default, _, _) in ROUGH_FIELDS.items()}
    force = [d[f"turb_force_sigma_{a}"] for a in "xyz"]
    torque = [d[f"turb_torque_sigma_{a}"] for a in ("theta", "phi", "psi")]
    return make_rough(
        force_sigma=force if any(force) else None, force_tau=d["turb_force_tau"],
        torque_sigma=torque if any(torque) else None, torque_tau=d["turb_torque_tau"],
        rotor_sigma=d["rotor_noise_sigma"] or None, rotor_tau=d["rotor_noise_tau"],
        rotor_gain_std=d["rotor_gain_std"] or None,
        ground_radius=d["ground_effect_radius"] or None,
        ground_height=d["ground_effect_height"],
    )


def _load_gains(controller: str, path: str | None):
    try:
        from qbjax.study import load_gains
    except ImportError:  # gains files need the config module; defaults otherwise
        if path:
            raise ConfigError("--gains: gains files need qbjax.study") from None
        return get_controller(controller).default_gains()
    return load_gains(controller, path)


def run(args) -> int:
    from qbjax.core.controllers import default_label

    ctrl = get_controller(args.controller)
    args.label = default_label(args.controller)  # module:attribute -> the controller's name
    if args.altitude <= 0:
        raise ConfigError(f"--altitude: must be > 0, got {args.altitude}")
    if args.noise < 0:
        raise ConfigError(f"--noise: must be >= 0, got {args.noise}")
    if args.gyro < 0:
        raise ConfigError(f"--gyro: must be >= 0, got {args.gyro}")
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip())
    if not set(formats) <= {"png", "pdf", "svg"}:
        raise ConfigError(f"--format: choose from png, pdf, svg; got {args.format!r}")
    fault = _parse_fault(args.fault) if args.fault else None
    rough = _parse_rough(args.disturbance)

    square = _reference(args)
    cfg = SimConfig(square=square, noise=args.noise > 0, record_every=2)
    p = nominal_params(drag=args.drag)
    dist = None
    if args.gyro:
        z = jnp.zeros(())
        dist = Disturbance(z, jnp.asarray(args.gyro), jnp.asarray(0.5), z, jnp.zeros(3),
                           jnp.zeros(3), z, z)
    sc = make_scenario(
        p, fault=fault, disturbance=dist, seed=args.seed, rough=rough,
        noise=default_noise(args.noise) if args.noise > 0 else no_noise(),
    )
    gains = _load_gains(args.controller, args.gains)

    t0 = time.perf_counter()
    out = jax.tree.map(np.asarray, rollout_one(cfg, args.controller, gains, p, sc))
    wall = time.perf_counter() - t0

    out_dir = Path(args.out) if args.out else Path("results") / "simulate" / args.label
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    # Written beside the target and moved in whole: an error leaves no half-written folder.
    tmp = Path(tempfile.mkdtemp(prefix=".simulate-", dir=out_dir.parent))
    try:
        _write(tmp, args, cfg, out, wall, formats, fault)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    status = "CRASHED" if out["crashed"] else "ok"
    print(f"{ctrl.name}: {status}; RMSE {out['rmse']:.4f} m, max error {out['max_err']:.4f} m, "
          f"effort {out['effort']:.2f} N^2 ({wall:.1f} s incl. compile)")
    print(f"wrote {out_dir}/")
    return 0


def _write(folder: Path, args, cfg, out, wall, formats, fault) -> None:
    from qbjax.report.figures import flight_figures
    from qbjax.report.tables import AXES, to_markdown, window_table

    ref_mean, _ = reference_rows(cfg)
    onset = float(fault.onset) if fault is not None else None
    flight_figures({args.label.upper(): out["record"]}, folder, onset, formats)

    where = ("the thesis square" if cfg.square.kind == "square"
             else f"a {cfg.square.kind} reference (thesis windows: square only)")
    md = [f"# {args.label.upper()} on {where} (z* = {args.altitude} m)", ""]
    rows = {args.label.upper(): (out["win_mean"], out["win_var"])}
    csv_frames = []
    for axis in AXES:
        df = window_table(ref_mean, rows, axis)
        md.append(to_markdown(df, title=f"Position {axis} [m]; variance [m²]"))
        csv_frames.append(df.assign(axis=axis).set_index("axis", append=True))
    import pandas as pd

    pd.concat(csv_frames).to_csv(folder / "windows.csv")
    (folder / "windows.md").write_text("\n".join(md))

    scalars = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v)
        for k, v in (
            (k, float(np.asarray(out[k]))) for k in (
                "rmse", "max_err", "effort", "sat_time", "flight_time", "crash_time",
                "pf_rmse", "pf_z_rmse", "pf_max_err", "recovery_time",
            )
        )
    }
    scalars["crashed"] = bool(out["crashed"])
    scalars["crash_cause"] = CRASH_CAUSES[int(out["crash_cause"])]
    scalars["rmse_xyz"] = [float(v) for v in out["rmse_xyz"]]
    scalars["controller_diagnostics"] = {k: float(np.asarray(v)) for k, v in out["ctrl"].items()}
    scalars["windows"] = list(WINDOW_NAMES)
    meta = {
        "controller": args.controller, "altitude": args.altitude, "noise": args.noise,
        "seed": args.seed, "drag": args.drag, "gyro": args.gyro, "fault": args.fault,
        "disturbance": args.disturbance,
        "duration": args.duration, "dt": cfg.dt, "substeps": cfg.substeps,
        "reference": args.reference,
        "wall_time_s": wall,
    }
    (folder / "metrics.json").write_text(json.dumps({"run": meta, "metrics": scalars}, indent=2))

    rec = out["record"]
    traj = np.column_stack([rec["t"], rec["state"], rec["ref"], rec["U"], rec["F_cmd"], rec["F"]])
    cols = (["t", "x", "xd", "y", "yd", "z", "zd", "theta", "thetad", "phi", "phid", "psi",
             "psid", "x_ref", "y_ref", "z_ref", "u1", "u2", "u3", "u4"]
            + [f"F{i}_cmd" for i in range(1, 5)] + [f"F{i}" for i in range(1, 5)])
    np.savetxt(folder / "trajectory.csv", traj, delimiter=",", header=",".join(cols),
               comments="", fmt="%.6g")
