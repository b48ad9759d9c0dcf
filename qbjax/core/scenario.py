"""What one rollout flies: true parameters, sensors, faults and disturbances, as pytrees.

A batch of scenarios is the same pytree with a leading batch axis on every leaf; the rollout
vmaps over it. Faults and noise are data, not code, so magnitude, rotor and timing can be
swept under one compiled function.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.params import Params
from qbjax.core.plant import N_RIGID

ABRUPT, INCIPIENT, INTERMITTENT = 0, 1, 2
EDGE_TOL = 1e-4  # s: resolution of an intermittent fault's edges (control period: 5 ms)
FAULT_SHAPES = {"abrupt": ABRUPT, "incipient": INCIPIENT, "intermittent": INTERMITTENT}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Fault:
    """Loss of effectiveness of the rotors: delivered force (1 - k_i(t)) F_i.

    Attributes:
        k: (4,) loss of each rotor once fully developed, 0 healthy .. 1 lost.
        onset: time the fault begins [s]; +inf for none.
        shape: 0 abrupt (step), 1 incipient (linear ramp over `ramp`), 2 intermittent
            (present for a fraction `duty` of every `period`, starting at onset).
        ramp: ramp duration of an incipient fault [s].
        period: period of an intermittent fault [s].
        duty: fraction of each period an intermittent fault is present, in [0, 1].
    """

    k: jax.Array
    onset: jax.Array
    shape: jax.Array
    ramp: jax.Array
    period: jax.Array
    duty: jax.Array


def no_fault(dtype=jnp.float32) -> Fault:
    return Fault(
        k=jnp.zeros(4, dtype),
        onset=jnp.asarray(jnp.inf, dtype),
        shape=jnp.asarray(ABRUPT, jnp.int32),
        ramp=jnp.asarray(1.0, dtype),
        period=jnp.asarray(1.0, dtype),
        duty=jnp.asarray(0.5, dtype),
    )


def _check_fault_args(shape: str, ramp: float, period: float, duty: float) -> int:
    if shape not in FAULT_SHAPES:
        raise ValueError(f"shape must be one of {sorted(FAULT_SHAPES)}, got {shape!r}")
    if not ramp > 0.0:
        raise ValueError(f"ramp must be > 0 s, got {ramp}")
    if not period > 0.0:
        raise ValueError(f"period must be > 0 s, got {period}")
    if not 0.0 <= duty <= 1.0:
        raise ValueError(f"duty must be in [0, 1], got {duty}")
    return FAULT_SHAPES[shape]


def make_fault(k, onset: float, shape: str = "abrupt", ramp: float = 1.0, period: float = 1.0,
          duty: float = 0.5, dtype=jnp.float32) -> Fault:
    """A loss of effectiveness of any rotors, all with the same onset and shape.

    Args:
        k: (4,) loss of rotors 1..4 once fully developed, each in [0, 1].
        onset: time the fault begins [s].
        shape: "abrupt" (a step at onset), "incipient" (a linear ramp from 0 at onset to k
            at onset + ramp) or "intermittent" (k during the first `duty` fraction of every
            `period` after onset, 0 in the rest).
        ramp: ramp duration of an incipient fault [s], > 0.
        period: period of an intermittent fault [s], > 0.
        duty: fraction of each period an intermittent fault is present, in [0, 1].
        dtype: float dtype of the leaves.

    Example:
        >>> f = make_fault([0.0, 0.0, 0.1, 0.15], onset=20.0)     # rotors 3 and 4 at 20 s
    """
    code = _check_fault_args(shape, ramp, period, duty)
    k = jnp.asarray(k, dtype)
    if k.shape != (4,):
        raise ValueError(f"k must have shape (4,), got {k.shape}")
    if not isinstance(k, jax.core.Tracer) and not bool(jnp.all((k >= 0.0) & (k <= 1.0))):
        raise ValueError(f"every loss must be in [0, 1], got {k.tolist()}")
    return Fault(
        k=k,
        onset=jnp.asarray(onset, dtype),
        shape=jnp.asarray(code, jnp.int32),
        ramp=jnp.asarray(ramp, dtype),
        period=jnp.asarray(period, dtype),
        duty=jnp.asarray(duty, dtype),
    )


def rotor_fault(rotor: int, k: float, onset: float, shape: str = "abrupt", ramp: float = 1.0,
                period: float = 1.0, duty: float = 0.5, dtype=jnp.float32) -> Fault:
    """A loss `k` of one rotor (1-based, as in the thesis: rotor 4 is index 3).

    The other arguments are those of `make_fault`.
    """
    if not 1 <= rotor <= 4:
        raise ValueError(f"rotor must be 1..4, got {rotor}")
    ks = [0.0] * 4
    ks[rotor - 1] = k
    return make_fault(ks, onset, shape, ramp, period, duty, dtype)


def fault_profile(fault: Fault, t) -> jnp.ndarray:
    """How much of the fault is present at time t, in [0, 1].

    Scalar for one fault; with batched leaves (e.g. onset (B,)) the batch shape. Abrupt: 1
    from the onset on. Incipient: ``clip((t - onset) / ramp, 0, 1)``. Intermittent: 1 while
    ``((t - onset) mod period) < duty * period``, else 0, with the edges resolved to
    `EDGE_TOL`. Before the onset: 0.
    """
    t = jnp.asarray(t)
    dtype = jnp.result_type(t.dtype, fault.k.dtype)
    since = t - fault.onset
    on = since >= 0.0
    ramp = jnp.clip(since / jnp.maximum(fault.ramp, 1e-9), 0.0, 1.0)
    # Intermittent edges are resolved to EDGE_TOL: an edge that falls on a control instant
    # (onset 20 s, period 2 s) is then decided the same way by every compiled form of this
    # arithmetic, instead of by the last bit of since / period.
    period = jnp.maximum(fault.period, 1e-9)
    cycles = jnp.floor((jnp.maximum(since, 0.0) + EDGE_TOL) / period)
    phase = jnp.maximum(since, 0.0) - cycles * period  # in [-EDGE_TOL, period - EDGE_TOL)
    inter = phase < fault.duty * period - EDGE_TOL
    level = jnp.where(
        fault.shape == INCIPIENT, ramp, jnp.where(fault.shape == INTERMITTENT, inter, 1.0)
    )
    return jnp.where(on, level, 0.0).astype(dtype)


def effectiveness(fault: Fault, t) -> jnp.ndarray:
    """(4,) effectiveness 1 - k_i * profile(t) of each rotor at time t (1 healthy, 0 lost)."""
    return 1.0 - fault.k * fault_profile(fault, t)


class FaultKnowledge(NamedTuple):
    """What an oracle controller is told of the fault at one instant (thesis §5.2.2).

    Attributes:
        known: whether the fault is known: from its onset on, if it has a loss.
        loss: (4,) each rotor's current loss k_i(t) (0 before the onset).
    """

    known: jax.Array
    loss: jax.Array


def fault_knowledge(fault: Fault, t) -> FaultKnowledge:
    """The `FaultKnowledge` of one rollout's true `fault` at time t.

    The thesis' AFTC switches at the known time with the known magnitude; an intermittent
    or incipient fault is told as it is at t, so the oracle compensates the current loss.
    """
    known = (t >= fault.onset) & jnp.any(fault.k > 0)
    return FaultKnowledge(known, fault.k * fault_profile(fault, jnp.asarray(t, fault.k.dtype)))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Noise:
    """Sensor model: measured = true(t - delay) + bias + sigma * N(0, 1), per channel.

    Attributes:
        sigma: (12,) noise standard deviation of each rigid-body state [m, m/s, rad, rad/s].
        bias: (12,) constant measurement bias, same units.
        delay: measurement delay in control periods (int, at most the rollout's max_delay).
    """

    sigma: jax.Array
    bias: jax.Array
    delay: jax.Array

    def replace(self, **changes) -> Noise:
        return dataclasses.replace(self, **changes)


DEFAULT_SENSOR_SIGMA: tuple[float, ...] = (
    2e-3, 1e-2, 2e-3, 1e-2, 2e-3, 1e-2, 5e-3, 2e-2, 5e-3, 2e-2, 5e-3, 2e-2,
)
"""Default sensor noise sigma per channel (x, xd, y, yd, z, zd, theta, ... psid).

2 mm on position and 1 cm/s on velocity are the order of an indoor motion-capture system
(the Qball-X4's position source); 5 mrad (0.3 deg) on attitude and 0.02 rad/s on rates are
those of a MEMS IMU after the usual complementary filtering.
"""


CHANNELS: tuple[str, ...] = (
    "x", "xd", "y", "yd", "z", "zd", "theta", "thetad", "phi", "phid", "psi", "psid",
)
"""Rigid-body state channels in the plant's order: what the sensors measure (`Noise`) and
the initial state; a study file names them."""

CHANNEL_GROUPS: dict[str, tuple[str, ...]] = {
    "position": ("x", "y", "z"),
    "velocity": ("xd", "yd", "zd"),
    "attitude": ("theta", "phi", "psi"),
    "rates": ("thetad", "phid", "psid"),
    "all": CHANNELS,
}
"""Named groups of `CHANNELS` (a study's noise section sets a group at once)."""

FAULT_SHAPE_NAMES: tuple[str, ...] = tuple(FAULT_SHAPES)
"""The fault shapes by name, in the order of their codes (`Fault.shape`)."""

DISTURBANCE_FIELDS: tuple[str, ...] = (
    "gyro_mean", "gyro_amp", "gyro_freq", "gyro_phase",
    "wind_x", "wind_y", "wind_z", "gust_x", "gust_y", "gust_z", "gust_freq", "gust_phase",
    "turb_force_sigma_x", "turb_force_sigma_y", "turb_force_sigma_z", "turb_force_tau",
    "turb_torque_sigma_theta", "turb_torque_sigma_phi", "turb_torque_sigma_psi",
    "turb_torque_tau", "rotor_noise_sigma", "rotor_noise_tau", "rotor_gain_std",
    "ground_effect_radius", "ground_effect_height",
)
"""The scalar disturbance factors by name: `Disturbance` with wind and gust split by axis,
then the terms of a real indoor flight (`Rough`: turbulent force and torque per axis, rotor
thrust noise, thrust-gain error, ground effect). Study files and the ``dist_*`` columns
use these names."""


def default_noise(scale: float = 1.0, dtype=jnp.float32) -> Noise:
    """`DEFAULT_SENSOR_SIGMA` times `scale`, no bias, no delay."""
    sigma = jnp.asarray(DEFAULT_SENSOR_SIGMA, dtype) * scale
    return Noise(sigma, jnp.zeros(N_RIGID, dtype), jnp.asarray(0, jnp.int32))


def no_noise(dtype=jnp.float32) -> Noise:
    return Noise(jnp.zeros(N_RIGID, dtype), jnp.zeros(N_RIGID, dtype), jnp.asarray(0, jnp.int32))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Disturbance:
    """Gyroscopic and wind disturbances.

    Attributes:
        gyro_mean: mean net rotor speed Omega = Omega1 + Omega2 - Omega3 - Omega4 [rad/s]
            of the gyroscopic term (thesis §4.1.2: "added randomly").
        gyro_amp: amplitude of its sinusoidal variation [rad/s].
        gyro_freq: frequency of that variation [Hz].
        gyro_phase: phase of that variation [rad].
        wind_mean: (3,) steady wind acceleration on the vehicle [m/s^2], earth frame.
        gust_amp: (3,) amplitude of a sinusoidal gust [m/s^2].
        gust_freq: gust frequency [Hz].
        gust_phase: gust phase [rad].
    """

    gyro_mean: jax.Array
    gyro_amp: jax.Array
    gyro_freq: jax.Array
    gyro_phase: jax.Array
    wind_mean: jax.Array
    gust_amp: jax.Array
    gust_freq: jax.Array
    gust_phase: jax.Array


def no_disturbance(dtype=jnp.float32) -> Disturbance:
    z = jnp.zeros((), dtype)
    return Disturbance(z, z, z, z, jnp.zeros(3, dtype), jnp.zeros(3, dtype), z, z)


def gyro_speed(d: Disturbance, t: jnp.ndarray) -> jnp.ndarray:
    return d.gyro_mean + d.gyro_amp * jnp.sin(2.0 * jnp.pi * d.gyro_freq * t + d.gyro_phase)


def wind_accel(d: Disturbance, t: jnp.ndarray) -> jnp.ndarray:
    return d.wind_mean + d.gust_amp * jnp.sin(2.0 * jnp.pi * d.gust_freq * t + d.gust_phase)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OU:
    """A stationary Ornstein-Uhlenbeck process per axis (coloured noise).

    The rollout samples it at the control instants t_k = k dt_c, exactly (no Euler-Maruyama
    drift): x_0 = sigma n_0 and x_{k+1} = a x_k + sigma sqrt(1 - a^2) n_{k+1}, with
    a = exp(-dt_c / tau) and n_k independent standard normals, so that every x_k has
    variance sigma^2 and corr(x_k, x_{k+j}) = a^|j| = exp(-|j| dt_c / tau). The value is
    held over the physics substeps of the control period (zero-order hold, as the rotor
    commands are).

    Attributes:
        sigma: (n,) stationary standard deviation of each axis (units of the quantity), or
            () for one shared by every axis.
        tau: correlation time [s], one for every axis.
    """

    sigma: jax.Array
    tau: jax.Array

    def replace(self, **changes) -> OU:
        return dataclasses.replace(self, **changes)


def ou_coefficients(tau, dt) -> tuple[jax.Array, jax.Array]:
    """(a, sqrt(1 - a^2)) of the exact OU step over dt: a = exp(-dt / tau).

    ``1 - a^2`` is ``-expm1(-2 dt / tau)``: accurate for tau >> dt, where a is within a few
    float32 steps of 1.
    """
    r = jnp.asarray(dt) / tau
    return jnp.exp(-r), jnp.sqrt(-jnp.expm1(-2.0 * r))


def ou_step(x, n, coef):
    """The exact OU step of a unit process: ``a x + sqrt(1 - a^2) n`` (coef from
    `ou_coefficients`)."""
    return coef[0] * x + coef[1] * n


def thrust_factor(sigma, x):
    """Multiplicative rotor thrust noise ``max(1 + sigma x, 0)`` (a rotor cannot pull)."""
    return jnp.maximum(1.0 + sigma * x, 0.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GroundEffect:
    """Cheeseman-Bennett ground effect (`qbjax.core.plant.ground_effect`).

    Attributes:
        radius: rotor radius R [m]; 0 gives no effect.
        height: height of the rotor plane above the ground when the vehicle has landed
            (z = 0) [m].
    """

    radius: jax.Array
    height: jax.Array

    def replace(self, **changes) -> GroundEffect:
        return dataclasses.replace(self, **changes)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rough:
    """The disturbances of a real indoor flight that the calm model lacks.

    Each term is optional: None means the term does not exist, and the rollout is then
    built without it (the program of a study without the term is exactly the one it had
    before the term existed). A present term with zero intensity flies the same numbers
    as an absent one, but its leaves are traced, so they can be swept, or differentiated
    (calibration), under one compiled rollout.

    Attributes:
        force: turbulent force as an acceleration on x, y, z, earth frame [m/s^2]; sigma
            (3,) [m/s^2], tau [s].
        torque: turbulent torque as an angular acceleration on pitch, roll, yaw (theta,
            phi, psi) [rad/s^2]; sigma (3,) [rad/s^2], tau [s].
        rotor: multiplicative thrust noise, independent per rotor: rotor i delivers
            ``max(1 + sigma x_i(t), 0)`` times its force, x_i a unit OU process; sigma ()
            relative [-], tau [s].
        rotor_gain_std: () standard deviation of the per-rotor thrust-gain error: rotor i
            delivers ``max(1 + rotor_gain_std n_i, 0)`` times its force over the whole
            flight, n_i standard normal, drawn per rollout from the scenario's key.
        ground: ground effect on every rotor's thrust.
    """

    force: OU | None = None
    torque: OU | None = None
    rotor: OU | None = None
    rotor_gain_std: jax.Array | None = None
    ground: GroundEffect | None = None

    def replace(self, **changes) -> Rough:
        return dataclasses.replace(self, **changes)


ROUGH_DEFAULTS: dict[str, float] = {
    "force_tau": 0.5, "torque_tau": 0.1, "rotor_tau": 0.05, "ground_height": 0.15,
}
"""Defaults of `make_rough`'s correlation times [s] and rotor height [m] (not in the thesis).

0.5 s is the order of the slow room-air and wall-reflected downwash a hovering vehicle
meets indoors; 0.1 s that of wake interaction torques; 0.05 s that of motor and blade
thrust fluctuations, faster than the rotor lag (1/15 s). 0.15 m is the order of the rotor
plane's height in the Qball-X4's cage when it sits on the ground."""


def make_rough(*, force_sigma=None, force_tau=None, torque_sigma=None, torque_tau=None,
               rotor_sigma=None, rotor_tau=None, rotor_gain_std=None, ground_radius=None,
               ground_height=None, dtype=jnp.float32) -> Rough:
    """A `Rough` with the terms whose intensity is given (None: the term is absent).

    Args:
        force_sigma: (3,) or scalar stationary std of the turbulent force [m/s^2].
        force_tau: its correlation time [s] (default `ROUGH_DEFAULTS`).
        torque_sigma: (3,) or scalar std of the turbulent angular acceleration on pitch,
            roll and yaw [rad/s^2].
        torque_tau: its correlation time [s].
        rotor_sigma: relative std of each rotor's thrust noise [-].
        rotor_tau: its correlation time [s].
        rotor_gain_std: std of the per-rotor thrust-gain error [-].
        ground_radius: rotor radius of the ground effect [m].
        ground_height: rotor-plane height when landed [m].
        dtype: float dtype of the leaves.

    Example:
        >>> r = make_rough(force_sigma=[0.05, 0.05, 0.02], rotor_sigma=0.03, ground_radius=0.127)
    """
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    tau = lambda v, name: a(ROUGH_DEFAULTS[name] if v is None else v)  # noqa: E731

    def vec(v, n):
        return jnp.broadcast_to(a(v), (n,)) if jnp.ndim(v) == 0 else a(v)

    return Rough(
        force=None if force_sigma is None else OU(vec(force_sigma, 3), tau(force_tau, "force_tau")),
        torque=None if torque_sigma is None else OU(vec(torque_sigma, 3),
                                                    tau(torque_tau, "torque_tau")),
        rotor=None if rotor_sigma is None else OU(a(rotor_sigma), tau(rotor_tau, "rotor_tau")),
        rotor_gain_std=None if rotor_gain_std is None else a(rotor_gain_std),
        ground=None if ground_radius is None else GroundEffect(
            a(ground_radius), tau(ground_height, "ground_height")),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """Everything one rollout flies.

    Attributes:
        params: the true (sampled) plant parameters.
        fault: actuator faults.
        noise: sensor model.
        disturbance: gyroscopic and wind disturbances.
        init: (12,) initial rigid-body state; zeros = resting on the ground at the origin.
        key: PRNG key data (2,) uint32 of the sensor noise; the rollout derives the
            streams of `rough` from it too (separate streams, see `qbjax.core.rng`).
        rough: turbulence, rotor noise and gain errors, ground effect; None (or None
            terms) for none.
    """

    params: Params
    fault: Fault
    noise: Noise
    disturbance: Disturbance
    init: jax.Array
    key: jax.Array
    rough: Rough | None = None

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)


def make_scenario(params: Params | None = None, *, fault: Fault | None = None,
                  noise: Noise | None = None, disturbance: Disturbance | None = None,
                  init=None, seed: int = 0, rough: Rough | None = None,
                  dtype=jnp.float32) -> Scenario:
    """One scenario, healthy, noiseless and undisturbed unless told otherwise."""
    params = (params if params is not None else Params()).astype(dtype)
    return Scenario(
        params=params,
        fault=fault if fault is not None else no_fault(dtype),
        noise=noise if noise is not None else no_noise(dtype),
        disturbance=disturbance if disturbance is not None else no_disturbance(dtype),
        init=jnp.zeros(N_RIGID, dtype) if init is None else jnp.asarray(init, dtype),
        key=jax.random.key_data(jax.random.key(seed)),
        rough=rough,
    )


def stack(scenarios: list[Scenario]) -> Scenario:
    """A batch from a list of scenarios (leading axis on every leaf)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)


def index(batch: Scenario, i) -> Scenario:
    """Scenario i of a batch."""
    return jax.tree.map(lambda x: x[i], batch)
