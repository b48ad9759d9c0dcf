"""Study configs: the YAML a user writes for `qbjax sweep`, validated on load.

A study file holds only what differs from the defaults in this module; `load_study` checks
every key, type and range and raises `ConfigError` naming the file, the field and the
reason, before anything is written. `Study.resolved()` is the complete config (every default
filled in, relative spreads turned into absolute ones, gains as values), the form saved
beside the results so that a run can be repeated exactly.

Schema (every section optional except ``controllers``)::

    name: fault15                  # study name (default: the file's stem)
    seed: 2011                     # one seed for every random factor
    rollouts: 200                  # scenarios per controller (--n overrides)
    controllers:                   # names, or mappings
      - smc                        # built-in, or your own: mylab.lqr:CONTROLLER (module:
                                   # attribute) or an entry point of `qbjax.core.controllers`
      - {name: aftc, knowledge: oracle, label: aftc_oracle, gains: gains/aftc.yaml}
    sim:                           # SimConfig and the reference square
      duration: 84.0               # flight [s]
      physics_rate: 400.0          # RK4 steps per second [Hz]
      control_rate: 200.0          # controller rate [Hz]; divides physics_rate
      altitude: 0.4                # reference altitude z* [m]
      drag: true                   # drag coefficients in the nominal model (and the truth)
      dtype: float32
      tilt_crash: 60.0             # [deg]
      touchdown_crash: 1.0         # [m/s]
      flyaway: 3.0                 # [m]
      recovery_tol: 0.05           # [m]
    params: {c: 0.033}             # nominal values that differ from qbjax.core.params.Params
    uncertainty:                   # the true plant, per Params field (or `drag`: all six)
      m: {dist: uniform, pct: 10}          # nominal * U(0.9, 1.1)
      Jx: {dist: normal, pct: 5}           # N(nominal, (5 % nominal)^2)
      Jz: {dist: truncnormal, pct: 5, clip: 2}
      c: {dist: identified}                # spread of the identified p10 (see below)
      Jr: {dist: uniform, low: 2e-5, high: 5e-5}
    noise:                         # sensors: measured = true(t - delay) + bias + sigma N(0,1)
      preset: default              # qbjax.core.scenario.DEFAULT_SENSOR_SIGMA (or none)
      scale: 1.0                   # multiplies the preset's sigmas
      delay: 0.0                   # [s], one for every channel; a number or a distribution
      position: {sigma: 0.002}     # a channel (x, xd, .., psid) or a group (position,
      z: {bias: {dist: normal, mean: 0, std: 0.005}}    # velocity, attitude, rates, all)
    disturbance:                   # qbjax.core.scenario.Disturbance fields, each a distribution
      gyro_mean: {dist: uniform, low: -50, high: 50}    # Omega [rad/s]
      wind_x: 0.0                  # wind_x/y/z, gust_x/y/z [m/s^2]; gust_freq [Hz] ...
      # A real indoor flight (qbjax.core.scenario.Rough); each term exists only when its
      # intensity is given and not fixed at 0 (then the study flies exactly the calm model):
      turb_force_sigma_x: 0.05     # turbulent force (acceleration), stationary std per axis
      turb_force_sigma_y: 0.05     #   x, y, z, earth frame [m/s^2], in [0, 10]
      turb_force_sigma_z: 0.02
      turb_force_tau: 0.5          #   its correlation time [s], in [0.01, 10] (default 0.5)
      turb_torque_sigma_theta: 0.5 # turbulent torque (angular acceleration) on pitch,
      turb_torque_sigma_phi: 0.5   #   roll, yaw [rad/s^2], in [0, 100]
      turb_torque_sigma_psi: 0.1
      turb_torque_tau: 0.1         #   [s], in [0.01, 10] (default 0.1)
      rotor_noise_sigma: 0.03      # thrust noise per rotor, relative std [-], in [0, 1]
      rotor_noise_tau: 0.05        #   [s], in [0.01, 10] (default 0.05)
      rotor_gain_std: 0.02         # per-rotor thrust-gain error 1 + N(0, std^2) [-], [0, 0.5]
      ground_effect_radius: 0.127  # rotor radius R of the ground effect [m] (0: off), [0, 1]
      ground_effect_height: 0.15   # rotor-plane height when landed [m], [0, 2] (default 0.15)
    initial: {x: {dist: uniform, low: -0.1, high: 0.1}} # initial state per channel
    fault:                         # loss of effectiveness of one rotor
      rotor: 4                     # 1..4, `random` (uniform), or a list to draw from
      magnitude: 0.15              # k in [0, 1]; a number or a distribution
      onset: 20.0                  # [s], within the flight
      shape: abrupt                # abrupt | incipient | intermittent, or a list to draw from
      ramp: 1.0                    # incipient ramp [s]
      period: 1.0                  # intermittent period [s]
      duty: 0.5                    # intermittent duty fraction
      probability: 1.0             # chance a rollout has the fault at all
    success:                       # a rollout succeeds when every stated bound holds
      crash_free: true
      max_err: 0.5                 # [m]; rmse, pf_rmse, pf_max_err, recovery_time likewise
    groups:                        # summary rows per bin of a rollouts column
      - {by: fault_k, bins: [0, 0.2, 0.4, 0.6]}
      - {by: fault_rotor}          # one row per value
      - {by: [fault_k, fault_onset], bins: [[0, 0.3, 0.6], [10, 40, 70]]}
    stats: {confidence: 0.95, bootstrap: 2000, baseline: smc}
    record: {rollouts: 20, every: 0.1}   # decimated trajectories of the first 20 scenarios
    execution: {chunk: 1000}       # rollouts per compiled call (memory bound; not hashed)
    output: results/fault15        # relative to the working directory (--out overrides)
    gains_dir: gains               # tuned gains <gains_dir>/<controller>.yaml, when present
    reference: {kind: circle, radius: 0.75, period: 25, laps: 2}   # default: the square
      # circle | figure8 (size) | waypoints (points: [[t, x, y(, z)], ...]) | csv (file,
      # smoothing): see qbjax.core.reference; altitude and duration come from sim; every
      # kind takes off and lands as the square (takeoff: [0.5, 4.5], landing, smooth)

Distributions (``dist:``), for any field that takes one; a bare number is a fixed value:
``fixed`` (value), ``uniform`` (low, high | pct), ``normal`` (mean, std | pct),
``truncnormal`` (mean, std, low, high | pct, clip), ``lognormal`` (median, sigma[, clip]),
``identified`` (scale, clip), ``choice`` (values[, weights]), ``randint`` (low, high,
inclusive). ``pct`` is relative to the nominal value and only for ``uncertainty``; ``clip``
is in standard deviations (of log for lognormal).

``identified`` uses the identified attitude parameters of Tables 3-3..3-11
(`qbjax.core.params.IDENTIFIED`): the pooled coefficient of variation cv = std / |mean| of the
twelve runs of the gain that contains the field sets a log-normal factor with the same cv,
``nominal * exp(s z)``, ``s = scale * sqrt(log(1 + cv^2))``, z standard normal truncated at
``clip`` (default 2). Mapping: Jx and l <- p2 (the pitch gain ~ l / Jx), Jy <- p6 (roll gain
~ l / Jy), Jz and c <- p10 (yaw gain ~ c / Jz). The factor is symmetric in log, so it serves
a numerator (l, c) and a denominator (J) alike. The identified spreads are large (cv 0.92,
0.65, 0.30 for p2, p6, p10): they include the run-to-run scatter of the identification.

The disturbances of a real indoor flight (``turb_*``, ``rotor_*``, ``ground_effect_*``;
`qbjax.core.scenario.Rough`): the turbulent force and torque and each rotor's thrust noise are
Ornstein-Uhlenbeck processes with the stated stationary std and correlation time, sampled
exactly at the control rate and held over its physics steps; the thrust-gain errors are
fixed per rollout; the ground effect is Cheeseman-Bennett's, capped at 4/3
(`qbjax.core.plant.ground_effect`). A term whose intensity is absent or fixed at 0 does not
exist in the rollout (the same compiled program as without it); a present one takes its
intensities as data, so they are swept (and differentiated) under one compiled rollout.

Paths: a controller's ``gains`` and ``gains_dir`` are relative to the study file; the
output folder is relative to the working directory.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from qbjax.core.params import PARAM_NAMES, Params, identified_spread
from qbjax.errors import ConfigError

CHANNELS: tuple[str, ...] = (
    "x", "xd", "y", "yd", "z", "zd", "theta", "thetad", "phi", "phid", "psi", "psid",
)
"""Rigid-body state channels, in the plant's order (what the sensors measure)."""

CHANNEL_GROUPS: dict[str, tuple[str, ...]] = {
    "position": ("x", "y", "z"),
    "velocity": ("xd", "yd", "zd"),
    "attitude": ("theta", "phi", "psi"),
    "rates": ("thetad", "phid", "psid"),
    "all": CHANNELS,
}

DRAG_FIELDS: tuple[str, ...] = ("dx", "dy", "dz", "dtheta", "dphi", "dpsi")

IDENTIFIED_MAP: dict[str, str] = {"Jx": "p2", "l": "p2", "Jy": "p6", "Jz": "p10", "c": "p10"}
"""Params field -> identified parameter whose spread `identified` uses (module docstring)."""

ROUGH_FIELDS: dict[str, tuple[float, float, float]] = {
    # field: (default, low, high) of every draw; units in the module docstring.
    "turb_force_sigma_x": (0.0, 0.0, 10.0),
    "turb_force_sigma_y": (0.0, 0.0, 10.0),
    "turb_force_sigma_z": (0.0, 0.0, 10.0),
    "turb_force_tau": (0.5, 0.01, 10.0),
    "turb_torque_sigma_theta": (0.0, 0.0, 100.0),
    "turb_torque_sigma_phi": (0.0, 0.0, 100.0),
    "turb_torque_sigma_psi": (0.0, 0.0, 100.0),
    "turb_torque_tau": (0.1, 0.01, 10.0),
    "rotor_noise_sigma": (0.0, 0.0, 1.0),
    "rotor_noise_tau": (0.05, 0.01, 10.0),
    "rotor_gain_std": (0.0, 0.0, 0.5),
    "ground_effect_radius": (0.0, 0.0, 1.0),
    "ground_effect_height": (0.15, 0.0, 2.0),
}
"""Disturbance factors of a real indoor flight (`qbjax.core.scenario.Rough`): default when not
given, and the interval every draw must lie in (intensities >= 0, correlation times in
0.01..10 s). The defaults of the correlation times and the rotor height are those of
`qbjax.core.scenario.ROUGH_DEFAULTS`."""

DISTURBANCE_FIELDS: tuple[str, ...] = (
    "gyro_mean", "gyro_amp", "gyro_freq", "gyro_phase",
    "wind_x", "wind_y", "wind_z", "gust_x", "gust_y", "gust_z", "gust_freq", "gust_phase",
    *ROUGH_FIELDS,
)
"""Scalar disturbance factors (`qbjax.core.scenario.Disturbance`, wind and gust split by axis,
then `ROUGH_FIELDS`)."""

DISCRETE_COLUMNS: tuple[str, ...] = ("fault_rotor", "fault_shape", "noise_delay")
"""Rollouts columns a group may split by value (others need bin edges)."""

FAULT_SHAPE_NAMES: tuple[str, ...] = ("abrupt", "incipient", "intermittent")
SUCCESS_METRICS: tuple[str, ...] = ("max_err", "rmse", "pf_rmse", "pf_max_err", "recovery_time")
DIST_KINDS: tuple[str, ...] = (
    "fixed", "uniform", "normal", "truncnormal", "lognormal", "identified", "choice", "randint",
)

DEFAULT_GAINS_DIR = Path(__file__).resolve().parent.parent / "configs" / "gains"
"""Where tuned gains live in a qbjax checkout: ``configs/gains/<controller>.yaml``."""


# --- Errors and small checks -----------------------------------------------------------


class _Ctx:
    """Where a value sits: the file and the dotted field, for error messages."""

    def __init__(self, file: str | None, field: str = ""):
        self.file = file
        self.field = field

    def __getitem__(self, key) -> _Ctx:
        key = str(key)
        return _Ctx(self.file, f"{self.field}.{key}" if self.field else key)

    def error(self, reason: str) -> ConfigError:
        where = self.field or "(top level)"
        return ConfigError(f"{self.file}: {where}: {reason}" if self.file else f"{where}: {reason}")


_FLOAT_RE = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _mapping(raw, ctx: _Ctx, allowed: Sequence[str] | None = None) -> dict:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise ctx.error(f"expected a mapping, got {type(raw).__name__} {raw!r}")
    for k in raw:
        if not isinstance(k, str):
            raise ctx.error(f"keys must be strings, got {k!r}")
    if allowed is not None:
        unknown = [k for k in raw if k not in allowed]
        if unknown:
            raise ctx[unknown[0]].error(f"unknown key; allowed: {', '.join(allowed)}")
    return dict(raw)


def _number(raw, ctx: _Ctx, *, integer: bool = False, lo=None, hi=None, lo_open=False,
            hi_open=False) -> float | int:
    """A number (YAML's ``1e-3`` arrives as a string; it is accepted when it parses)."""
    if isinstance(raw, str) and _FLOAT_RE.match(raw.strip()):
        raw = float(raw)
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        kind = "an integer" if integer else "a number"
        raise ctx.error(f"expected {kind}, got {type(raw).__name__} {raw!r}")
    if integer:
        if isinstance(raw, float) and not raw.is_integer():
            raise ctx.error(f"expected an integer, got {raw!r}")
        raw = int(raw)
    else:
        raw = float(raw)
        if math.isnan(raw):
            raise ctx.error("must be a number, got NaN")
    if lo is not None and (raw < lo or (lo_open and raw == lo)):
        raise ctx.error(f"must be {'>' if lo_open else '>='} {lo}, got {raw}")
    if hi is not None and (raw > hi or (hi_open and raw == hi)):
        raise ctx.error(f"must be {'<' if hi_open else '<='} {hi}, got {raw}")
    return raw


def _bool(raw, ctx: _Ctx) -> bool:
    if not isinstance(raw, bool):
        raise ctx.error(f"expected true or false, got {raw!r}")
    return raw


def _string(raw, ctx: _Ctx, choices: Sequence[str] | None = None) -> str:
    if not isinstance(raw, str):
        raise ctx.error(f"expected a string, got {type(raw).__name__} {raw!r}")
    if choices is not None and raw not in choices:
        raise ctx.error(f"must be one of {', '.join(choices)}; got {raw!r}")
    return raw


def _optional(raw, ctx: _Ctx, fn, **kw):
    return None if raw is None else fn(raw, ctx, **kw)


# --- Distributions ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Dist:
    """A scalar distribution of one random factor (absolute units, resolved).

    Attributes:
        kind: one of `DIST_KINDS` except ``identified`` (resolved to ``lognormal``).
        value: fixed value.
        low, high: bounds (uniform, truncnormal, randint inclusive).
        mean, std: normal and truncnormal location and scale.
        median, sigma, clip: lognormal ``median * exp(sigma z)``, z clipped at +-clip
            (truncated normal; None: unbounded).
        values, weights: choice among values, with optional relative weights.
    """

    kind: str
    value: float | None = None
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    median: float | None = None
    sigma: float | None = None
    clip: float | None = None
    values: tuple[float, ...] | None = None
    weights: tuple[float, ...] | None = None

    @staticmethod
    def fixed(value: float) -> Dist:
        return Dist("fixed", value=float(value))

    def support(self) -> tuple[float, float]:
        """Smallest interval holding every possible draw."""
        k = self.kind
        if k == "fixed":
            return self.value, self.value
        if k in ("uniform", "truncnormal", "randint"):
            return self.low, self.high
        if k == "normal":
            return (-math.inf, math.inf) if self.std > 0 else (self.mean, self.mean)
        if k == "lognormal":
            if self.clip is None:
                return (0.0, math.inf) if self.sigma > 0 else (self.median, self.median)
            return (self.median * math.exp(-self.sigma * self.clip),
                    self.median * math.exp(self.sigma * self.clip))
        if k == "choice":
            return min(self.values), max(self.values)
        raise AssertionError(k)

    def is_fixed_zero(self) -> bool:
        return self.support() == (0.0, 0.0)

    def to_yaml(self) -> float | dict:
        if self.kind == "fixed":
            return self.value
        out: dict[str, Any] = {"dist": self.kind}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "kind" and v is not None:
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


_DIST_KEYS: dict[str, tuple[str, ...]] = {
    "fixed": ("value",),
    "uniform": ("low", "high", "pct"),
    "normal": ("mean", "std", "pct"),
    "truncnormal": ("mean", "std", "low", "high", "pct", "clip"),
    "lognormal": ("median", "sigma", "clip"),
    "identified": ("scale", "clip"),
    "choice": ("values", "weights"),
    "randint": ("low", "high"),
}


def parse_dist(raw, ctx: _Ctx, *, nominal: float | None = None, param: str | None = None,
               integer: bool = False) -> Dist:
    """A `Dist` from a number or a ``{dist: kind, ...}`` mapping (module docstring).

    Args:
        raw: the YAML value.
        ctx: where it sits (for errors).
        nominal: the nominal value that ``pct`` is relative to (None: ``pct`` not allowed).
        param: the Params field (allows ``identified`` where `IDENTIFIED_MAP` has it).
        integer: only integer-valued distributions (fixed integer, randint, choice).
    """
    if not isinstance(raw, Mapping):
        return Dist.fixed(_number(raw, ctx, integer=integer))
    d = _mapping(raw, ctx)
    if "dist" not in d:
        raise ctx.error("a distribution needs `dist:` (one of " + ", ".join(DIST_KINDS) + ")")
    kind = _string(d.pop("dist"), ctx["dist"], DIST_KINDS)
    allowed = _DIST_KEYS[kind]
    _mapping(d, ctx, allowed)
    if integer and kind not in ("fixed", "randint", "choice"):
        raise ctx["dist"].error(f"this field takes integers: fixed, randint or choice, not {kind}")
    num = {k: _number(v, ctx[k], integer=integer and k != "weights") for k, v in d.items()
           if k not in ("values", "weights")}

    def need(*keys):
        missing = [k for k in keys if k not in num]
        if missing:
            raise ctx.error(f"{kind} needs {', '.join(keys)}; missing {', '.join(missing)}")

    def relative(pct: float) -> float:
        if nominal is None:
            raise ctx["pct"].error("pct (relative to the nominal value) is only for uncertainty")
        if pct < 0:
            raise ctx["pct"].error(f"must be >= 0, got {pct}")
        return abs(nominal) * pct / 100.0

    if kind == "fixed":
        need("value")
        return Dist.fixed(num["value"])
    if kind == "uniform":
        if "pct" in num:
            if "low" in num or "high" in num:
                raise ctx.error("give either pct or low/high, not both")
            if num["pct"] >= 100:
                raise ctx["pct"].error(f"must be < 100 (the value would reach 0), got {num['pct']}")
            h = relative(num["pct"])
            return Dist("uniform", low=nominal - h, high=nominal + h)
        need("low", "high")
        if num["high"] < num["low"]:
            raise ctx["high"].error(f"must be >= low ({num['low']}), got {num['high']}")
        return Dist("uniform", low=num["low"], high=num["high"])
    if kind == "normal":
        if "pct" in num:
            if "mean" in num or "std" in num:
                raise ctx.error("give either pct or mean/std, not both")
            return Dist("normal", mean=nominal, std=relative(num["pct"]))
        need("mean", "std")
        if num["std"] < 0:
            raise ctx["std"].error(f"must be >= 0, got {num['std']}")
        return Dist("normal", mean=num["mean"], std=num["std"])
    if kind == "truncnormal":
        if "pct" in num:
            if any(k in num for k in ("mean", "std", "low", "high")):
                raise ctx.error("give either pct (and clip) or mean/std/low/high, not both")
            clip = num.get("clip", 2.0)
            if clip <= 0:
                raise ctx["clip"].error(f"must be > 0, got {clip}")
            std = relative(num["pct"])
            return Dist("truncnormal", mean=nominal, std=std, low=nominal - clip * std,
                        high=nominal + clip * std)
        if "clip" in num:
            raise ctx["clip"].error("clip goes with pct; give low/high in absolute units")
        need("mean", "std", "low", "high")
        if num["std"] <= 0:
            raise ctx["std"].error(f"must be > 0, got {num['std']}")
        if not num["low"] <= num["mean"] <= num["high"] or num["low"] == num["high"]:
            raise ctx.error("needs low <= mean <= high with low < high")
        return Dist("truncnormal", mean=num["mean"], std=num["std"], low=num["low"],
                    high=num["high"])
    if kind in ("lognormal", "identified"):
        clip = num.get("clip", 2.0 if kind == "identified" else None)
        if clip is not None and clip <= 0:
            raise ctx["clip"].error(f"must be > 0, got {clip}")
        if kind == "lognormal":
            need("median", "sigma")
            if num["median"] <= 0:
                raise ctx["median"].error(f"must be > 0, got {num['median']}")
            if num["sigma"] < 0:
                raise ctx["sigma"].error(f"must be >= 0, got {num['sigma']}")
            return Dist("lognormal", median=num["median"], sigma=num["sigma"], clip=clip)
        if param not in IDENTIFIED_MAP:
            raise ctx["dist"].error(
                "identified spreads exist for " + ", ".join(IDENTIFIED_MAP) + " only"
            )
        scale = num.get("scale", 1.0)
        if scale < 0:
            raise ctx["scale"].error(f"must be >= 0, got {scale}")
        mean, std = identified_spread(IDENTIFIED_MAP[param])
        cv = std / abs(mean)
        return Dist("lognormal", median=nominal, sigma=scale * math.sqrt(math.log1p(cv * cv)),
                    clip=clip)
    if kind == "choice":
        if "values" not in d:
            raise ctx.error("choice needs values")
        vals = d["values"]
        if not isinstance(vals, list) or not vals:
            raise ctx["values"].error("expected a non-empty list")
        values = tuple(_number(v, ctx["values"][i], integer=integer) for i, v in enumerate(vals))
        weights = None
        if "weights" in d:
            w = d["weights"]
            if not isinstance(w, list) or len(w) != len(values):
                raise ctx["weights"].error(f"expected a list of {len(values)} numbers")
            weights = tuple(_number(v, ctx["weights"][i], lo=0.0) for i, v in enumerate(w))
            if sum(weights) <= 0:
                raise ctx["weights"].error("must not all be zero")
        return Dist("choice", values=values, weights=weights)
    if kind == "randint":
        need("low", "high")
        lo = _number(d["low"], ctx["low"], integer=True)
        hi = _number(d["high"], ctx["high"], integer=True)
        if hi < lo:
            raise ctx["high"].error(f"must be >= low ({lo}), got {hi}")
        return Dist("randint", low=lo, high=hi)
    raise AssertionError(kind)


def _within(dist: Dist, ctx: _Ctx, lo: float, hi: float, what: str) -> None:
    """Every draw of `dist` must lie in [lo, hi]."""
    s_lo, s_hi = dist.support()
    if s_lo < lo or s_hi > hi:
        raise ctx.error(f"{what} must lie in [{lo}, {hi}]; this distribution reaches "
                        f"[{s_lo:g}, {s_hi:g}]")


# --- Sections --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """One controller of the study.

    Attributes:
        label: its name in the results (unique; default: the registry name).
        name: controller name: built-in (`qbjax.core.controllers.REGISTRY`), ``module:attribute``
            or a ``qbjax.controllers`` entry point (`qbjax.core.controllers.get_controller`).
        gains: gains file (absolute after loading) or None for the default search.
    """

    label: str
    name: str
    gains: str | None = None


@dataclasses.dataclass(frozen=True)
class SimSpec:
    """Rollout settings (`qbjax.core.rollout.SimConfig`, `qbjax.core.reference.Square`)."""

    duration: float = 84.0
    physics_rate: float = 400.0
    control_rate: float = 200.0
    altitude: float = 0.4
    drag: bool = True
    dtype: str = "float32"
    integrator: str = "rk4"
    tilt_crash: float = 60.0
    touchdown_crash: float = 1.0
    flyaway: float = 3.0
    recovery_tol: float = 0.05

    @property
    def dt(self) -> float:
        return 1.0 / self.physics_rate

    @property
    def substeps(self) -> int:
        return int(round(self.physics_rate / self.control_rate))

    @property
    def dt_control(self) -> float:
        return self.substeps / self.physics_rate

    @property
    def n_control(self) -> int:
        return int(round(self.duration / self.dt_control))


@dataclasses.dataclass(frozen=True)
class ChannelNoise:
    sigma: Dist
    bias: Dist


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """Sensor model, resolved per channel (`CHANNELS`); delay in seconds."""

    channels: dict[str, ChannelNoise]
    delay: Dist

    @property
    def any_noise(self) -> bool:
        return any(c.sigma.support()[1] > 0 for c in self.channels.values())


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """Loss of effectiveness of one rotor (`qbjax.core.scenario.Fault`)."""

    rotor: tuple[int, ...]
    magnitude: Dist
    onset: Dist
    shape: tuple[str, ...] = ("abrupt",)
    ramp: Dist = Dist.fixed(1.0)
    period: Dist = Dist.fixed(1.0)
    duty: Dist = Dist.fixed(0.5)
    probability: float = 1.0


@dataclasses.dataclass(frozen=True)
class SuccessSpec:
    """Bounds a rollout must meet to count as a success (None: not checked)."""

    crash_free: bool = True
    max_err: float | None = None
    rmse: float | None = None
    pf_rmse: float | None = None
    pf_max_err: float | None = None
    recovery_time: float | None = None


@dataclasses.dataclass(frozen=True)
class GroupSpec:
    """Summary rows per bin (or value) of one or two rollouts columns."""

    by: tuple[str, ...]
    bins: tuple[tuple[float, ...] | None, ...]

    @property
    def name(self) -> str:
        return "*".join(self.by)


@dataclasses.dataclass(frozen=True)
class StatsSpec:
    confidence: float = 0.95
    bootstrap: int = 2000
    baseline: str | None = None


@dataclasses.dataclass(frozen=True)
class RecordSpec:
    rollouts: int = 0
    every: float = 0.1


@dataclasses.dataclass(frozen=True)
class ExecutionSpec:
    chunk: int = 1000


@dataclasses.dataclass(frozen=True)
class Study:
    """A validated study (see the module docstring for the YAML layout)."""

    name: str
    seed: int
    rollouts: int
    controllers: tuple[ControllerSpec, ...]
    sim: SimSpec
    params: dict[str, float]
    uncertainty: dict[str, Dist]
    noise: NoiseSpec
    disturbance: dict[str, Dist]
    initial: dict[str, Dist]
    fault: FaultSpec | None
    success: SuccessSpec
    groups: tuple[GroupSpec, ...]
    stats: StatsSpec
    record: RecordSpec
    execution: ExecutionSpec
    output: str
    gains_dir: str
    source: str | None = None
    reference: Any = None  # a qbjax.core.reference trajectory; None: the thesis square

    def replace(self, **changes) -> Study:
        return dataclasses.replace(self, **changes)

    def nominal(self) -> Params:
        """The controllers' model: `Params` with the study's overrides (drag per sim.drag)."""
        p = Params().replace(**self.params)
        return p if self.sim.drag else p.without_drag()

    def gains_path(self, spec: ControllerSpec) -> Path | None:
        """The gains file `spec` flies: its own, else ``<gains_dir>/<name>.yaml`` if present."""
        if spec.gains is not None:
            return Path(spec.gains)
        p = Path(self.gains_dir) / f"{spec.name}.yaml"
        return p if p.is_file() else None

    def resolved(self) -> dict[str, Any]:
        """The complete config as plain data (every default, absolute distributions)."""
        return study_to_dict(self)

    def trajectory(self):
        """The reference the rollouts fly (`qbjax.core.reference`), at the sim's altitude and
        duration."""
        from qbjax.core.reference import Square

        if self.reference is None:
            return Square(altitude=self.sim.altitude, duration=self.sim.duration)
        return dataclasses.replace(self.reference, altitude=self.sim.altitude,
                                   duration=self.sim.duration)


# --- Gains files -----------------------------------------------------------------------


def _gain_fields(obj) -> list[str] | None:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [f.name for f in dataclasses.fields(obj)]
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return list(obj._fields)
    return None


def gains_to_data(gains) -> dict[str, Any]:
    """A gains pytree as ``{field: list of numbers}`` (nested gains as nested mappings)."""
    out = {}
    for name in _gain_fields(gains) or []:
        v = getattr(gains, name)
        out[name] = gains_to_data(v) if _gain_fields(v) is not None else np.asarray(v).tolist()
    return out


def gains_from_data(default, data: Mapping[str, Any], ctx: _Ctx):
    """`default` with the fields `data` gives replaced (same shapes; unknown fields error)."""
    import jax.numpy as jnp

    names = _gain_fields(default)
    data = _mapping(data, ctx, names)
    vals = {}
    for name in names:
        d = getattr(default, name)
        if name not in data:
            vals[name] = d
        elif _gain_fields(d) is not None:
            vals[name] = gains_from_data(d, data[name], ctx[name])
        else:
            ref = np.asarray(d)
            try:
                v = np.asarray(data[name], dtype=np.float64)
            except (TypeError, ValueError):
                raise ctx[name].error(f"expected numbers, got {data[name]!r}") from None
            if v.shape != ref.shape:
                raise ctx[name].error(f"shape {v.shape}, expected {ref.shape}")
            if not np.all(np.isfinite(v)):
                raise ctx[name].error("must be finite")
            vals[name] = jnp.asarray(v, ref.dtype)
    return type(default)(**vals)


def load_gains(controller: str, path: str | os.PathLike | None = None, *,
               gains_dir: str | os.PathLike | None = None):
    """The gains a controller flies with.

    Args:
        controller: registry name.
        path: a gains YAML file: a mapping of the gains dataclass' field names to (nested)
            lists of numbers, plus optional ``meta:`` (free-form). Fields it omits keep the
            controller's defaults. None: ``<gains_dir>/<controller>.yaml`` if it exists,
            else ``default_gains()``.
        gains_dir: where tuned gains are looked up (default `DEFAULT_GAINS_DIR`).

    Returns:
        The gains pytree.
    """
    from qbjax.core.controllers import get_controller

    ctrl = get_controller(controller)
    default = ctrl.default_gains()
    if path is None:
        folder = Path(gains_dir if gains_dir is not None else DEFAULT_GAINS_DIR)
        cand = folder / f"{controller}.yaml"
        if not cand.is_file():
            return default
        path = cand
    data = _read_yaml(Path(path))
    ctx = _Ctx(str(path))
    data = _mapping(data, ctx)
    meta = data.pop("meta", None)
    if meta is not None:
        meta = _mapping(meta, ctx["meta"])
        if "controller" in meta and meta["controller"] != controller:
            raise ctx["meta.controller"].error(
                f"these gains are for {meta['controller']!r}, not {controller!r}"
            )
    return gains_from_data(default, data, ctx)


def save_gains(controller: str, gains, path: str | os.PathLike,
               meta: Mapping[str, Any] | None = None) -> Path:
    """Write `gains` in the layout `load_gains` reads (atomically); returns the path."""
    data: dict[str, Any] = {"meta": {"controller": controller, **dict(meta or {})}}
    data.update(gains_to_data(gains))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(yaml.safe_dump(_plain(data), sort_keys=False, default_flow_style=None))
    os.replace(tmp, path)
    return path


# --- Loading ---------------------------------------------------------------------------


def _read_yaml(path: Path):
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{path}: malformed YAML: {where}{problem}") from None


def parse_overrides(sets) -> dict[str, Any]:
    """``--set key.path=value`` strings (or a mapping) as ``{dotted key: value}``.

    Values are parsed as YAML (``0.3`` a number, ``[1, 2]`` a list, ``{dist: uniform, ...}``
    a mapping, ``null`` None, anything else a string).
    """
    if sets is None:
        return {}
    if isinstance(sets, Mapping):
        items = list(sets.items())
    else:
        items = []
        for text in sets:
            key, eq, value = str(text).partition("=")
            if not eq or not key.strip():
                raise ConfigError(f"--set {text}: expected key.path=value, e.g. seed=7 or "
                                  "fault.magnitude=0.3")
            try:
                items.append((key.strip(), yaml.safe_load(value)))
            except yaml.YAMLError as exc:
                raise ConfigError(f"--set {key.strip()}: value is not YAML: {exc}") from None
    out = {}
    for key, value in items:
        if not isinstance(key, str) or not key or any(not p for p in key.split(".")):
            raise ConfigError(f"--set {key!r}: expected a dotted key such as sim.duration")
        out[key] = value
    return out


def apply_overrides(raw: Mapping[str, Any] | None, overrides: Mapping[str, Any]) -> dict:
    """A deep copy of the plain config `raw` with each dotted key set to its value.

    Missing mappings on the way are created; a list is indexed by an integer part
    (``controllers.0.gains``). Validation is left to the parser, so an override is
    checked exactly as the same value in the file.
    """
    data = copy.deepcopy(dict(raw or {}))
    for key, value in overrides.items():
        parts = key.split(".")
        node: Any = data
        for i, part in enumerate(parts[:-1]):
            where = ".".join(parts[: i + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    parent = where.rpartition(".")[0] or "the top level"
                    raise ConfigError(f"--set {key}: {parent} is a list of {len(node)}; "
                                      "index it by 0..n-1")
                nxt = node[int(part)]
                if isinstance(nxt, str) and parts[i + 1] in ("name", "label", "gains"):
                    nxt = node[int(part)] = {"name": nxt}  # `- smc` as {name: smc}
            elif isinstance(node, Mapping):
                if node.get(part) is None:
                    node[part] = {}
                nxt = node[part]
            else:
                raise ConfigError(f"--set {key}: {'.'.join(parts[:i])} is "
                                  f"{type(node).__name__} {node!r}, not a mapping")
            node = nxt
        last = parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise ConfigError(f"--set {key}: index {last!r} of a list of {len(node)}")
            node[int(last)] = value
        elif isinstance(node, Mapping):
            node[last] = value
        else:
            raise ConfigError(f"--set {key}: {'.'.join(parts[:-1])} is "
                              f"{type(node).__name__} {node!r}, not a mapping")
    return data


def _blame_override(exc: ConfigError, overrides: Mapping[str, Any], file) -> ConfigError:
    """An error about an overridden field, reworded to name the ``--set`` that caused it."""
    msg = str(exc)
    body = msg[len(f"{file}: "):] if file and msg.startswith(f"{file}: ") else msg
    for key in sorted(overrides, key=len, reverse=True):
        if body == key or body.startswith(key + ":") or body.startswith(key + "."):
            return ConfigError(f"--set {key}={overrides[key]!r}: {body}")
    return exc


TOP_KEYS = (
    "name", "seed", "rollouts", "controllers", "sim", "params", "uncertainty", "noise",
    "disturbance", "initial", "fault", "success", "groups", "stats", "record", "execution",
    "output", "gains_dir", "reference",
)


def load_study(path: str | os.PathLike, *, rollouts: int | None = None,
               output: str | os.PathLike | None = None, check_registry: bool = True,
               overrides=None) -> Study:
    """Read and validate a study file.

    Args:
        path: the YAML file.
        rollouts: override ``rollouts`` (the CLI's ``--n``).
        output: override ``output`` (the CLI's ``--out``).
        check_registry: require every controller to be registered (False lets a study that
            names controllers not yet installed be checked for everything else).
        overrides: ``--set`` values: ``["fault.magnitude=0.3", ...]`` or a mapping of
            dotted keys to values, applied to the file's data before it is validated.

    Raises:
        ConfigError: naming the file, the field and the reason.
    """
    path = Path(path)
    raw = _read_yaml(path)
    if raw is None:
        raw = {}
    return parse_study(raw, file=str(path), base=path.parent.resolve(), default_name=path.stem,
                       rollouts=rollouts, output=output, check_registry=check_registry,
                       overrides=overrides)


def parse_study(raw: Mapping[str, Any], *, file: str | None = None, base: Path | None = None,
                default_name: str = "study", rollouts: int | None = None,
                output: str | os.PathLike | None = None, check_registry: bool = True,
                overrides=None) -> Study:
    """Validate a study given as plain data (what `load_study` reads from YAML).

    `overrides` as in `load_study`; an error in an overridden field names its ``--set``.
    """
    ov = parse_overrides(overrides)
    if ov:
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{file}: expected a mapping at the top level")
        try:
            return parse_study(apply_overrides(raw, ov), file=file, base=base,
                               default_name=default_name, rollouts=rollouts, output=output,
                               check_registry=check_registry)
        except ConfigError as exc:
            raise _blame_override(exc, ov, file) from None
    ctx = _Ctx(file)
    base = Path(base) if base is not None else Path.cwd()
    d = _mapping(raw, ctx, TOP_KEYS)
    if "controllers" not in d:
        raise ctx["controllers"].error("required: the controllers to fly")

    name = _string(d.get("name", default_name), ctx["name"])
    if not re.match(r"^[A-Za-z0-9_.-]+$", name):
        raise ctx["name"].error("letters, digits, '_', '-' and '.' only")
    seed = _number(d.get("seed", 0), ctx["seed"], integer=True, lo=0, hi=2**31 - 1)
    n = _number(d.get("rollouts", 100), ctx["rollouts"], integer=True, lo=1)
    if rollouts is not None:
        n = _number(rollouts, _Ctx(None, "--n"), integer=True, lo=1)

    sim = _parse_sim(d.get("sim"), ctx["sim"])
    params = _parse_params(d.get("params"), ctx["params"])
    nominal = Params().replace(**params)
    if not sim.drag:
        nominal = nominal.without_drag()
    gains_dir = d.get("gains_dir")
    if gains_dir is None:
        gains_dir_path = base / "gains" if (base / "gains").is_dir() else DEFAULT_GAINS_DIR
    else:
        gains_dir_path = base / _string(gains_dir, ctx["gains_dir"])
    controllers = _parse_controllers(d["controllers"], ctx["controllers"], base, check_registry)
    uncertainty = _parse_uncertainty(d.get("uncertainty"), ctx["uncertainty"], nominal)
    noise = _parse_noise(d.get("noise"), ctx["noise"], sim)
    disturbance = {}
    for k, v in _mapping(d.get("disturbance"), ctx["disturbance"], DISTURBANCE_FIELDS).items():
        disturbance[k] = parse_dist(v, ctx["disturbance"][k])
        if k in ("gyro_amp", "gyro_freq", "gust_freq"):
            _within(disturbance[k], ctx["disturbance"][k], 0.0, math.inf, k)
        if k in ROUGH_FIELDS:
            _, lo, hi = ROUGH_FIELDS[k]
            what = ("the correlation time [s]" if k.endswith("_tau") else
                    "the rotor height [m]" if k == "ground_effect_height" else
                    f"{k} (an intensity, >= 0)")
            _within(disturbance[k], ctx["disturbance"][k], lo, hi, what)
    initial = {k: parse_dist(v, ctx["initial"][k])
               for k, v in _mapping(d.get("initial"), ctx["initial"], CHANNELS).items()}
    fault = _parse_fault(d.get("fault"), ctx["fault"], sim)
    success = _parse_success(d.get("success"), ctx["success"])
    stats = _parse_stats(d.get("stats"), ctx["stats"], controllers)
    record = _parse_record(d.get("record"), ctx["record"], sim, n)
    execution = _parse_execution(d.get("execution"), ctx["execution"])
    reference = parse_reference(d.get("reference"), ctx["reference"], base, sim)
    out = output if output is not None else d.get("output", f"results/{name}")
    out = _string(str(out) if isinstance(out, os.PathLike) else out, ctx["output"])
    study = Study(
        name=name, seed=seed, rollouts=n, controllers=controllers, sim=sim, params=params,
        uncertainty=uncertainty, noise=noise, disturbance=disturbance, initial=initial,
        fault=fault, success=success, groups=(), stats=stats, record=record,
        execution=execution, output=out, gains_dir=str(gains_dir_path), source=file,
        reference=reference,
    )
    groups = _parse_groups(d.get("groups"), ctx["groups"], factor_columns(study))
    return study.replace(groups=groups)


def _parse_sim(raw, ctx: _Ctx) -> SimSpec:
    d = _mapping(raw, ctx, [f.name for f in dataclasses.fields(SimSpec)])
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(SimSpec):
        if f.name not in d:
            continue
        c = ctx[f.name]
        v = d[f.name]
        if f.name == "drag":
            kw[f.name] = _bool(v, c)
        elif f.name == "dtype":
            kw[f.name] = _string(v, c, ("float32", "float64"))
        elif f.name == "integrator":
            kw[f.name] = _string(v, c, ("rk4", "euler"))
        elif f.name == "tilt_crash":
            kw[f.name] = _number(v, c, lo=0.0, hi=90.0, lo_open=True)
        elif f.name == "altitude":
            kw[f.name] = _number(v, c, lo=0.0, hi=10.0, lo_open=True)
        else:
            kw[f.name] = _number(v, c, lo=0.0, lo_open=True)
    sim = SimSpec(**kw)
    ratio = sim.physics_rate / sim.control_rate
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ctx["control_rate"].error(
            f"must divide physics_rate ({sim.physics_rate} Hz) a whole number of times"
        )
    nc = sim.duration / sim.dt_control
    if abs(nc - round(nc)) > 1e-6:
        raise ctx["duration"].error(
            f"{sim.duration} s is not a whole number of control periods ({sim.dt_control} s)"
        )
    return sim


REFERENCE_KEYS: dict[str, tuple[str, ...]] = {
    "square": (),
    "circle": ("radius", "period", "laps", "start", "ramp", "takeoff", "landing", "smooth"),
    "figure8": ("size", "period", "laps", "start", "ramp", "takeoff", "landing", "smooth"),
    "waypoints": ("points", "takeoff", "landing", "smooth"),
    "csv": ("file", "smoothing", "sha256"),
}
"""Keys of each ``reference.kind`` (`qbjax.core.trajectories.TRAJECTORIES`); altitude and duration
come from ``sim``."""


def parse_reference(raw, ctx: _Ctx, base: Path, sim: SimSpec):
    """The ``reference:`` section as a `qbjax.core.reference` trajectory (None: the square).

    A bare kind (``reference: circle``) takes that kind's defaults.
    """
    from qbjax.core import trajectories as refmod

    if raw is None:
        return None
    if isinstance(raw, str):
        raw = {"kind": raw}
    d = _mapping(raw, ctx)
    if "kind" not in d:
        raise ctx["kind"].error(f"required: one of {', '.join(REFERENCE_KEYS)}")
    kind = _string(d.pop("kind"), ctx["kind"], tuple(REFERENCE_KEYS))
    _mapping(d, ctx, REFERENCE_KEYS[kind])
    if kind == "square":
        return None
    kw: dict[str, Any] = {}
    for k, v in d.items():
        c = ctx[k]
        if k in ("takeoff", "landing"):
            if not isinstance(v, list) or len(v) != 2:
                raise c.error("expected [start, end] in seconds")
            kw[k] = tuple(_number(x, c[i], lo=0.0) for i, x in enumerate(v))
        elif k == "points":
            if not isinstance(v, list) or not v:
                raise c.error("expected a list of [t, x, y] or [t, x, y, z] waypoints")
            pts = []
            for i, p in enumerate(v):
                if not isinstance(p, list) or len(p) not in (3, 4):
                    raise c[i].error(f"expected [t, x, y] or [t, x, y, z], got {p!r}")
                q = [_number(x, c[i][j]) for j, x in enumerate(p)]
                pts.append(tuple(q) if len(q) == 4 else (*q, math.nan))
            kw[k] = tuple(pts)
        elif k in ("file", "sha256"):
            kw[k] = _string(v, c)
        else:
            kw[k] = _number(v, c, lo=0.0, lo_open=k != "smoothing")
    try:
        if kind == "csv":
            if "file" not in kw:
                raise ctx["file"].error("required: the CSV file (t, x, y, z[, psi])")
            path = base / kw["file"]
            try:
                traj = refmod.CsvTrajectory.from_csv(path, kw.get("smoothing", 0.0),
                                                     duration=sim.duration,
                                                     altitude=sim.altitude)
            except ConfigError as exc:
                raise ctx["file"].error(str(exc)) from None
            if "sha256" in kw and kw["sha256"] != traj.sha256:
                raise ctx["sha256"].error(f"{path} changed since this config was resolved "
                                          f"(content hash {traj.sha256[:12]}..., expected "
                                          f"{kw['sha256'][:12]}...)")
            return traj
        cls = refmod.TRAJECTORIES[kind]
        return cls(altitude=sim.altitude, duration=sim.duration, **kw)
    except ConfigError as exc:
        msg = str(exc)
        if msg.startswith("reference") and ctx.field != "reference":
            msg = ctx.field + msg[len("reference"):]  # e.g. --reference on the CLI
        if ctx.file and not msg.startswith(str(ctx.file)):
            msg = f"{ctx.file}: {msg}"
        raise ConfigError(msg) from None


def _parse_params(raw, ctx: _Ctx) -> dict[str, float]:
    d = _mapping(raw, ctx, PARAM_NAMES)
    out = {}
    for k, v in d.items():
        out[k] = _number(v, ctx[k], lo=0.0, lo_open=k in ("m", "Jx", "Jy", "Jz", "l", "Ka",
                                                         "omega_act", "F_max", "g"))
    return out


def _parse_controllers(raw, ctx: _Ctx, base: Path, check_registry: bool):
    from qbjax.core.controllers import REGISTRY
    from qbjax.core.controllers import default_label as controller_label

    if isinstance(raw, str):
        raw = [raw]
    if not isinstance(raw, list) or not raw:
        raise ctx.error("expected a non-empty list of controller names or mappings")
    specs = []
    for i, entry in enumerate(raw):
        c = ctx[i]
        if isinstance(entry, str):
            entry = {"name": entry}
        e = _mapping(entry, c, ("name", "label", "knowledge", "gains"))
        if "name" not in e:
            raise c.error("needs name")
        name = _string(e["name"], c["name"])
        if "knowledge" in e:
            k = _string(e["knowledge"], c["knowledge"], ("fdd", "oracle"))
            if name not in ("aftc", "aftc_oracle"):
                raise c["knowledge"].error(
                    f"only the aftc has a fault-knowledge source, not {name}"
                )
            name = "aftc_oracle" if k == "oracle" else "aftc"
        default_label = name
        if check_registry and name not in REGISTRY:
            # module:attribute or an entry point: imported and checked now, so that a typo
            # is an error naming this field before anything flies.
            try:
                default_label = controller_label(name)
            except ConfigError as exc:
                msg = str(exc).removeprefix("controller: ")
                if msg.startswith("unknown "):
                    msg = "unknown controller " + msg.removeprefix("unknown ")
                raise c["name"].error(msg) from None
        elif ":" in name:
            default_label = re.sub(r"[^A-Za-z0-9_.-]", "_", name.rpartition(":")[2])
        label = _string(e.get("label", default_label), c["label"])
        if not re.match(r"^[A-Za-z0-9_.-]+$", label):
            raise c["label"].error("letters, digits, '_', '-' and '.' only")
        gains = None
        if "gains" in e:
            gp = base / _string(e["gains"], c["gains"])
            if not gp.is_file():
                raise c["gains"].error(f"no such file: {gp}")
            gains = str(gp)
        specs.append(ControllerSpec(label=label, name=name, gains=gains))
    labels = [s.label for s in specs]
    dup = {x for x in labels if labels.count(x) > 1}
    if dup:
        raise ctx.error(f"controller labels must be unique; repeated: {', '.join(sorted(dup))}"
                        " (give each a `label`)")
    return tuple(specs)


_POSITIVE = ("m", "Jx", "Jy", "Jz", "l", "omega_act", "F_max", "Ka", "g")


# Params fields the plant never reads: the controllers command rotor forces F directly
# (F = Ka * PWM is never formed), so sampling one would silently change nothing.
NOT_IN_MODEL: dict[str, str] = {
    "Ka": "the plant takes rotor forces, not PWM (F = Ka * PWM is never formed), so an "
          "uncertain Ka would change nothing; sample F_max (thrust limit) or omega_act "
          "(rotor bandwidth) instead",
}


def _parse_uncertainty(raw, ctx: _Ctx, nominal: Params) -> dict[str, Dist]:
    d = _mapping(raw, ctx, (*PARAM_NAMES, "drag"))
    for k in d:
        if k in NOT_IN_MODEL:
            raise ctx[k].error(f"not an uncertain parameter: {NOT_IN_MODEL[k]}")
    out: dict[str, Dist] = {}
    for k, v in d.items():
        fields = DRAG_FIELDS if k == "drag" else (k,)
        for f in fields:
            if k == "drag" and f in d:
                raise ctx[f].error("given both on its own and through `drag`")
            dist = parse_dist(v, ctx[k], nominal=float(getattr(nominal, f)), param=f)
            lo, _ = dist.support()
            if f in _POSITIVE and lo <= 0 and dist.kind != "normal":
                raise ctx[k].error(f"{f} must stay > 0; this distribution reaches {lo:g}")
            if f not in _POSITIVE and lo < 0 and dist.kind != "normal":
                raise ctx[k].error(f"{f} must stay >= 0; this distribution reaches {lo:g}")
            out[f] = dist
    return out


def _parse_noise(raw, ctx: _Ctx, sim: SimSpec) -> NoiseSpec:
    from qbjax.core.scenario import DEFAULT_SENSOR_SIGMA

    keys = ("preset", "scale", "delay", *CHANNEL_GROUPS, *CHANNELS)
    d = _mapping(raw, ctx, keys)
    preset = _string(d.get("preset", "none"), ctx["preset"], ("default", "none"))
    scale = _number(d.get("scale", 1.0), ctx["scale"], lo=0.0)
    if "scale" in d and preset == "none":
        raise ctx["scale"].error("scale multiplies a preset; set preset: default")
    sig = {c: Dist.fixed(DEFAULT_SENSOR_SIGMA[i] * scale if preset == "default" else 0.0)
           for i, c in enumerate(CHANNELS)}
    bias = {c: Dist.fixed(0.0) for c in CHANNELS}
    # Groups first, then single channels, so that a channel overrides its group.
    ordered = [k for k in d if k in CHANNEL_GROUPS] + [k for k in d if k in CHANNELS]
    for k in ordered:
        c = ctx[k]
        e = _mapping(d[k], c, ("sigma", "bias"))
        chans = CHANNEL_GROUPS.get(k, (k,))
        if "sigma" in e:
            s = parse_dist(e["sigma"], c["sigma"])
            _within(s, c["sigma"], 0.0, math.inf, "sigma (a standard deviation)")
            sig.update({ch: s for ch in chans})
        if "bias" in e:
            b = parse_dist(e["bias"], c["bias"])
            bias.update({ch: b for ch in chans})
    delay = parse_dist(d.get("delay", 0.0), ctx["delay"])
    lo, hi = delay.support()
    if lo < 0 or not math.isfinite(hi):
        raise ctx["delay"].error(f"delay must lie in [0, inf) and be bounded; "
                                 f"this distribution reaches [{lo:g}, {hi:g}]")
    if hi > 1.0:
        raise ctx["delay"].error(f"at most 1 s of sensor delay, got up to {hi:g} s")
    del sim
    return NoiseSpec({c: ChannelNoise(sig[c], bias[c]) for c in CHANNELS}, delay)


def _parse_fault(raw, ctx: _Ctx, sim: SimSpec) -> FaultSpec | None:
    if raw is None or raw is False:
        return None
    d = _mapping(raw, ctx, ("rotor", "magnitude", "onset", "shape", "ramp", "period", "duty",
                            "probability"))
    for k in ("rotor", "magnitude", "onset"):
        if k not in d:
            raise ctx[k].error("required for a fault")
    r = d["rotor"]
    if r == "random":
        rotor = (1, 2, 3, 4)
    elif isinstance(r, list) and r:
        rotor = tuple(_number(v, ctx["rotor"][i], integer=True, lo=1, hi=4)
                      for i, v in enumerate(r))
    elif isinstance(r, list):
        raise ctx["rotor"].error("expected 1..4, `random`, or a non-empty list")
    else:
        if isinstance(r, str) and not _FLOAT_RE.match(r):
            raise ctx["rotor"].error(f"expected 1..4, `random`, or a list; got {r!r}")
        rotor = (_number(r, ctx["rotor"], integer=True, lo=1, hi=4),)
    mag = parse_dist(d["magnitude"], ctx["magnitude"])
    _within(mag, ctx["magnitude"], 0.0, 1.0, "the loss of effectiveness k")
    onset = parse_dist(d["onset"], ctx["onset"])
    _within(onset, ctx["onset"], 0.0, sim.duration, "the onset (within the flight)")
    s = d.get("shape", "abrupt")
    if isinstance(s, list):
        if not s:
            raise ctx["shape"].error("expected a shape or a non-empty list of shapes")
        shape = tuple(_string(v, ctx["shape"][i], FAULT_SHAPE_NAMES) for i, v in enumerate(s))
    else:
        shape = (_string(s, ctx["shape"], FAULT_SHAPE_NAMES),)
    kw: dict[str, Any] = {}
    for k in ("ramp", "period"):
        if k in d:
            kw[k] = parse_dist(d[k], ctx[k])
            lo, hi = kw[k].support()
            if lo <= 0 or not math.isfinite(hi):
                raise ctx[k].error(f"{k} must be > 0 and bounded; reaches [{lo:g}, {hi:g}]")
    if "duty" in d:
        kw["duty"] = parse_dist(d["duty"], ctx["duty"])
        _within(kw["duty"], ctx["duty"], 0.0, 1.0, "the duty fraction")
    p = _number(d.get("probability", 1.0), ctx["probability"], lo=0.0, hi=1.0)
    return FaultSpec(rotor=rotor, magnitude=mag, onset=onset, shape=shape, probability=p, **kw)


def _parse_success(raw, ctx: _Ctx) -> SuccessSpec:
    d = _mapping(raw, ctx, ("crash_free", *SUCCESS_METRICS))
    kw: dict[str, Any] = {}
    if "crash_free" in d:
        kw["crash_free"] = _bool(d["crash_free"], ctx["crash_free"])
    for k in SUCCESS_METRICS:
        if k in d:
            kw[k] = _optional(d[k], ctx[k], _number, lo=0.0, lo_open=True)
    return SuccessSpec(**kw)


def _parse_stats(raw, ctx: _Ctx, controllers) -> StatsSpec:
    d = _mapping(raw, ctx, ("confidence", "bootstrap", "baseline"))
    conf = _number(d.get("confidence", 0.95), ctx["confidence"], lo=0.0, hi=1.0, lo_open=True,
                   hi_open=True)
    boot = _number(d.get("bootstrap", 2000), ctx["bootstrap"], integer=True, lo=100)
    labels = [c.label for c in controllers]
    base = d.get("baseline")
    if base is not None:
        base = _string(base, ctx["baseline"], labels)
    return StatsSpec(confidence=conf, bootstrap=boot, baseline=base)


def _parse_record(raw, ctx: _Ctx, sim: SimSpec, n: int) -> RecordSpec:
    d = _mapping(raw, ctx, ("rollouts", "every"))
    # By default every rollout up to 1,000 is recorded: error envelopes drawn from a few
    # tens of traces put their 5-95 % band on two or three flights.
    r = _number(d.get("rollouts", 1000), ctx["rollouts"], integer=True, lo=0, hi=1000)
    every = _number(d.get("every", 0.1), ctx["every"], lo=0.0, lo_open=True)
    k = every / sim.dt_control
    if abs(k - round(k)) > 1e-6:
        raise ctx["every"].error(
            f"must be a whole number of control periods ({sim.dt_control:g} s), got {every}"
        )
    if sim.n_control % int(round(k)):
        raise ctx["every"].error(f"{every} s does not divide the {sim.duration} s flight")
    return RecordSpec(rollouts=min(r, n), every=every)


def _parse_execution(raw, ctx: _Ctx) -> ExecutionSpec:
    d = _mapping(raw, ctx, ("chunk",))
    return ExecutionSpec(chunk=_number(d.get("chunk", 1000), ctx["chunk"], integer=True, lo=1))


def _parse_groups(raw, ctx: _Ctx, columns: Sequence[str]) -> tuple[GroupSpec, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ctx.error("expected a list of {by: column, bins: [...]} entries")
    out = []
    for i, entry in enumerate(raw):
        c = ctx[i]
        e = _mapping(entry, c, ("by", "bins"))
        if "by" not in e:
            raise c["by"].error("required: the rollouts column(s) to group by")
        by = e["by"]
        by = [by] if isinstance(by, str) else by
        if not isinstance(by, list) or not 1 <= len(by) <= 2:
            raise c["by"].error("expected a column name or a list of two")
        by = [_string(b, c["by"], columns) for b in by]
        bins = e.get("bins")
        if len(by) == 1:
            bins = [bins]
        elif bins is None:
            bins = [None, None]
        elif not isinstance(bins, list) or len(bins) != 2:
            raise c["bins"].error("two columns take a list of two bin-edge lists (or null)")
        parsed = []
        for j, b in enumerate(bins):
            cb = c["bins"] if len(by) == 1 else c["bins"][j]
            if b is None:
                if by[j] not in DISCRETE_COLUMNS:
                    raise cb.error(f"{by[j]} takes bin edges (one row per value only for "
                                   f"{', '.join(DISCRETE_COLUMNS)})")
                parsed.append(None)
                continue
            if not isinstance(b, list) or len(b) < 2:
                raise cb.error("expected a list of at least two bin edges")
            edges = tuple(_number(v, cb[k]) for k, v in enumerate(b))
            if any(b2 <= b1 for b1, b2 in zip(edges, edges[1:], strict=False)):
                raise cb.error("bin edges must increase")
            parsed.append(edges)
        out.append(GroupSpec(by=tuple(by), bins=tuple(parsed)))
    return tuple(out)


def factor_columns(study: Study) -> list[str]:
    """The rollouts columns that describe a sampled scenario (what `groups` may use)."""
    cols = [f"p_{n}" for n in PARAM_NAMES]
    cols += [f"noise_sigma_{c}" for c in CHANNELS] + [f"noise_bias_{c}" for c in CHANNELS]
    cols += ["noise_delay"]
    cols += [f"dist_{f}" for f in DISTURBANCE_FIELDS]
    cols += [f"init_{c}" for c in CHANNELS]
    cols += ["fault_rotor", "fault_k", "fault_onset", "fault_shape", "fault_ramp",
             "fault_period", "fault_duty"]
    del study
    return cols


# --- Resolved form and hashes ----------------------------------------------------------


def _plain(x):
    """Plain YAML/JSON data: tuples to lists, numpy scalars to Python numbers."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and math.isinf(x):
        return x
    return x


def study_to_dict(study: Study, *, gains_paths: Mapping[str, str] | None = None) -> dict:
    """The resolved config (loadable by `parse_study`, giving the same study).

    Args:
        study: the study.
        gains_paths: label -> gains file to write into each controller entry (the results
            folder's copies); None keeps the study's own.
    """
    ctrl = []
    for c in study.controllers:
        e: dict[str, Any] = {"name": c.name, "label": c.label}
        g = (gains_paths or {}).get(c.label, c.gains)
        if g is not None:
            e["gains"] = str(g)
        ctrl.append(e)
    noise: dict[str, Any] = {"delay": study.noise.delay.to_yaml()}
    for ch, cn in study.noise.channels.items():
        noise[ch] = {"sigma": cn.sigma.to_yaml(), "bias": cn.bias.to_yaml()}
    fault = None
    if study.fault is not None:
        f = study.fault
        fault = {
            "rotor": list(f.rotor), "magnitude": f.magnitude.to_yaml(),
            "onset": f.onset.to_yaml(), "shape": list(f.shape), "ramp": f.ramp.to_yaml(),
            "period": f.period.to_yaml(), "duty": f.duty.to_yaml(),
            "probability": f.probability,
        }
    groups = []
    for g in study.groups:
        if len(g.by) == 1:
            groups.append({"by": g.by[0], "bins": None if g.bins[0] is None else list(g.bins[0])})
        else:
            groups.append({"by": list(g.by),
                           "bins": [None if b is None else list(b) for b in g.bins]})
    out = {
        "name": study.name,
        "seed": study.seed,
        "rollouts": study.rollouts,
        "controllers": ctrl,
        "sim": dataclasses.asdict(study.sim),
        "params": dict(study.params),
        "uncertainty": {k: v.to_yaml() for k, v in study.uncertainty.items()},
        "noise": noise,
        "disturbance": {k: v.to_yaml() for k, v in study.disturbance.items()},
        "initial": {k: v.to_yaml() for k, v in study.initial.items()},
        "fault": fault,
        "success": dataclasses.asdict(study.success),
        "groups": groups,
        "stats": dataclasses.asdict(study.stats),
        "record": dataclasses.asdict(study.record),
        "execution": dataclasses.asdict(study.execution),
        "output": study.output,
        "gains_dir": study.gains_dir,
    }
    if study.reference is not None:  # absent for the square: its hashes stay as they were
        out["reference"] = study.reference.as_dict()
    return _plain(out)


SCENARIO_KEYS = ("seed", "rollouts", "sim", "params", "uncertainty", "noise", "disturbance",
                 "initial", "fault")
"""Resolved keys the flown rollouts depend on (with the controllers and their gains).

Success criteria, groups and statistics only change the summary, and the recorded
trajectories are parts of their own (named by what they record): a rerun with those
changed reuses every flown chunk."""


def _digest(data) -> str:
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def study_hashes(study: Study, gains: Mapping[str, Any]) -> dict[str, str]:
    """Hashes of the study: ``scenario`` (what the parts depend on) and ``config`` (all
    but execution settings and paths).

    Args:
        study: the study.
        gains: label -> gains pytree actually flown (values enter the hash, not paths).
    """
    r = study_to_dict(study)
    ctrl = [{"label": c.label, "name": c.name, "gains": gains_to_data(gains[c.label])}
            for c in study.controllers]
    scen = {k: r[k] for k in SCENARIO_KEYS}
    if "reference" in r:
        scen["reference"] = r["reference"]
    scen["controllers"] = ctrl
    full = copy.deepcopy(r)
    for k in ("execution", "output", "gains_dir", "name"):
        full.pop(k)
    full["controllers"] = ctrl
    return {"scenario": _digest(scen), "config": _digest(full)}


def dump_yaml(data, path: str | os.PathLike) -> None:
    """Write plain data as YAML atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(yaml.safe_dump(_plain(data), sort_keys=False, default_flow_style=None))
    os.replace(tmp, path)
