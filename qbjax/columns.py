"""Units and meanings of the columns of a sweep's rollouts table.

`qbjax columns` prints them, `docs/columns.md` is generated from them, and `qbjax.sweep`
writes them into the Parquet file's schema metadata (``df.attrs["columns"]``, a JSON string
of `describe`, which pandas keeps in the schema and reads back).
"""

from __future__ import annotations

import fnmatch

_CHANNEL_UNITS = {"x": "m", "y": "m", "z": "m", "xd": "m/s", "yd": "m/s", "zd": "m/s",
                  "theta": "rad", "phi": "rad", "psi": "rad", "thetad": "rad/s",
                  "phid": "rad/s", "psid": "rad/s"}
_PARAM_UNITS = {"m": ("kg", "mass"), "Jx": ("kg m^2", "pitch inertia"),
                "Jy": ("kg m^2", "roll inertia"), "Jz": ("kg m^2", "yaw inertia"),
                "l": ("m", "arm length"), "Ka": ("N", "actuator gain per unit PWM"),
                "omega_act": ("rad/s", "rotor (actuator) bandwidth"),
                "c": ("m", "yaw torque per unit rotor force"),
                "Jr": ("kg m^2", "rotor inertia"), "F_max": ("N", "thrust limit per rotor"),
                "g": ("m/s^2", "gravity")}
_DIST_UNITS = {"gyro_mean": "rad/s", "gyro_amp": "rad/s", "gyro_freq": "Hz",
               "gyro_phase": "rad", "gust_freq": "Hz", "gust_phase": "rad"}


def rollouts_columns() -> list[tuple[str, str, str]]:
    """(column or pattern, unit, meaning) of the rollouts table, in table order."""
    from qbjax.config import CHANNELS, DISTURBANCE_FIELDS, PARAM_NAMES
    from qbjax.reference import WINDOW_NAMES

    rows = [("controller", "", "the controller's label in the study"),
            ("rollout", "", "scenario index; equal indices are the same scenario for every "
                            "controller (common random numbers)")]
    for p in PARAM_NAMES:
        per = "mass" if p in ("dx", "dy", "dz") else "inertia"
        unit, what = _PARAM_UNITS.get(p, ("1/s", f"drag per unit {per}"))
        rows.append((f"p_{p}", unit, f"true plant: {what} (sampled)"))
    for c in CHANNELS:
        rows.append((f"noise_sigma_{c}", _CHANNEL_UNITS[c], f"sensor noise std of {c}"))
    for c in CHANNELS:
        rows.append((f"noise_bias_{c}", _CHANNEL_UNITS[c], f"sensor bias of {c}"))
    rows.append(("noise_delay", "s", "sensor delay"))
    for f in DISTURBANCE_FIELDS:
        rows.append((f"dist_{f}", _DIST_UNITS.get(f, "m/s^2"),
                     "gyroscopic rotor speed Omega term" if f.startswith("gyro") else
                     "wind / gust acceleration term (earth frame)"))
    for c in CHANNELS:
        rows.append((f"init_{c}", _CHANNEL_UNITS[c], f"initial {c}"))
    rows += [
        ("fault_rotor", "", "faulty rotor 1..4 (0: no fault)"),
        ("fault_k", "1", "loss of effectiveness k of that rotor (0: healthy, 1: lost)"),
        ("fault_onset", "s", "fault onset (inf: no fault)"),
        ("fault_shape", "", "abrupt, incipient or intermittent"),
        ("fault_ramp", "s", "incipient fault's ramp time"),
        ("fault_period", "s", "intermittent fault's period"),
        ("fault_duty", "1", "intermittent fault's duty fraction"),
        ("crashed", "bool", "the flight ended in a crash (then frozen; metrics up to it)"),
        ("crash_time", "s", "time of the crash (inf: none)"),
        ("crash_cause", "", "none, tilt, touchdown, flyaway or nonfinite"),
        ("flight_time", "s", "time flown before any crash"),
        ("rmse", "m", "RMS position error |ref - pos| over the flight"),
        ("rmse_x, rmse_y, rmse_z", "m", "RMS error of each axis"),
        ("max_err", "m", "largest position error"),
        ("max_tilt", "rad", "largest |pitch| or |roll|"),
        ("rate_rms", "rad/s", "RMS pitch and roll rate"),
        ("has_fault", "bool", "a fault occurred during the flight"),
        ("pf_rmse", "m", "RMS position error after the fault onset (NaN: no fault)"),
        ("pf_z_rmse", "m", "RMS altitude error after the fault onset"),
        ("pf_max_err", "m", "largest position error after the fault onset"),
        ("recovery_time", "s", "from the onset until the error last exceeded sim.recovery_tol "
                               "(NaN: no fault or crashed)"),
        ("effort", "N^2", "mean over the flight of the sum of squared rotor forces"),
        ("sat_time", "s", "time with some rotor at a thrust limit"),
    ]
    wins = ", ".join(w.replace("-", "_") for w in WINDOW_NAMES)
    rows += [
        ("win_mean_<window>_<axis>", "m", f"mean position in a thesis window ({wins}; "
         "axis x, y, z); NaN where not flown, and on references other than the square "
         "except overall"),
        ("win_var_<window>_<axis>", "m^2", "variance of the position in that window"),
        ("ctrl_<name>", "", "a controller's own diagnostics (e.g. FDD detection times [s]; "
         "vectors get _1.. suffixes); missing for controllers without them"),
        ("success", "bool", "the study's success criteria all hold"),
    ]
    return rows


def _pattern(name: str) -> list[str]:
    return [p.strip().replace("<window>", "*").replace("<axis>", "*").replace("<name>", "*")
            for p in name.split(",")]


def undocumented(columns) -> list[str]:
    """The columns `rollouts_columns` does not describe."""
    pats = [p for name, _, _ in rollouts_columns() for p in _pattern(name)]
    return [c for c in columns if not any(fnmatch.fnmatchcase(c, p) for p in pats)]


def markdown() -> str:
    lines = ["# Columns of `rollouts.parquet`", "",
             "One row per (controller, rollout); generated by `qbjax columns --format md`.",
             "", "| column | unit | meaning |", "|---|---|---|"]
    for name, unit, what in rollouts_columns():
        lines.append(f"| `{name}` | {unit} | {what} |")
    return "\n".join(lines) + "\n"


def describe(columns) -> dict[str, dict[str, str]]:
    """``{column: {"unit": .., "meaning": ..}}`` for each of `columns` that is documented."""
    table = [(p, unit, what) for name, unit, what in rollouts_columns() for p in _pattern(name)]
    out = {}
    for c in columns:
        for p, unit, what in table:
            if fnmatch.fnmatchcase(c, p):
                out[c] = {"unit": unit, "meaning": what}
                break
    return out
