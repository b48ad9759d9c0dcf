"""Study files: the YAML a user writes for `qbjax sweep`, validated on load.

A study file holds only what differs from the defaults of its schema
(`qbjax.study.schema`, pydantic models; ``qbjax schema`` writes its JSON Schema for
editors); `load_study` checks every key, type and range and raises `ConfigError` naming
the file, the field and the reason (``study.yaml: fault.onset: ...``; an unknown key with a
"did you mean"), before anything is written. `Study.resolved()` is the complete config
(every default filled in, relative spreads turned into absolute ones), the form saved beside
the results so that a run can be repeated exactly.

The package: `base` (the validation kit every config file uses), `distribution` (random
factors), `schema` (the sections), `study` (resolution, the resolved `Study`, hashes),
`gains` (gains files), `sampling` (the scenarios a study draws).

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
inclusive); see `qbjax.study.distribution`.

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

from qbjax.core.scenario import CHANNEL_GROUPS, CHANNELS, DISTURBANCE_FIELDS, FAULT_SHAPE_NAMES
from qbjax.study.base import (
    Bool,
    Finite,
    Integer,
    Invalid,
    Number,
    Schema,
    Section,
    String,
    Where,
    apply_overrides,
    blame_override,
    config_error,
    count,
    did_you_mean,
    finite,
    integer,
    load_yaml,
    parse_overrides,
    parse_yaml,
    section,
    validate,
)
from qbjax.study.distribution import (
    DIST_KINDS,
    IDENTIFIED_MAP,
    Distribution,
    DistributionInput,
)
from qbjax.study.gains import (
    DEFAULT_GAINS_DIR,
    gains_from_data,
    gains_to_data,
    load_gains,
    save_gains,
)
from qbjax.study.reference import parse_reference
from qbjax.study.schema import (
    DISCRETE_COLUMNS,
    DRAG_FIELDS,
    FACTOR_COLUMNS,
    MAX_ROLLOUTS,
    NOT_IN_MODEL,
    ROUGH_FIELDS,
    SUCCESS_METRICS,
    Execution,
    Record,
    Sim,
    Stats,
    StudyFile,
    Success,
)
from qbjax.study.study import (
    SCENARIO_KEYS,
    ChannelNoise,
    ControllerSpec,
    FaultSpec,
    GroupSpec,
    NoiseSpec,
    Study,
    digest,
    factor_columns,
    load_study,
    parse_study,
    parse_uncertainty,
    resolve_study,
    study_hashes,
    study_to_dict,
)

__all__ = [
    "CHANNELS", "CHANNEL_GROUPS", "DEFAULT_GAINS_DIR", "DISCRETE_COLUMNS", "DISTURBANCE_FIELDS",
    "DIST_KINDS", "DRAG_FIELDS", "FACTOR_COLUMNS", "FAULT_SHAPE_NAMES", "IDENTIFIED_MAP",
    "MAX_ROLLOUTS", "NOT_IN_MODEL", "ROUGH_FIELDS", "SCENARIO_KEYS", "SUCCESS_METRICS",
    "Bool", "ChannelNoise", "ControllerSpec", "Distribution", "DistributionInput", "Execution",
    "FaultSpec", "Finite", "GroupSpec", "Integer", "Invalid", "NoiseSpec", "Number", "Record",
    "Schema", "Section", "Sim", "Stats", "String", "Study", "StudyFile", "Success", "Where",
    "apply_overrides", "blame_override", "config_error", "count", "did_you_mean", "digest",
    "factor_columns", "finite", "gains_from_data", "gains_to_data", "integer", "load_gains",
    "load_study", "load_yaml", "parse_overrides", "parse_reference", "parse_study",
    "parse_uncertainty", "parse_yaml", "resolve_study", "save_gains", "section",
    "study_hashes", "study_to_dict", "validate",
]
