"""The scenarios of a study, drawn with `jax.random`: one stream per factor, per rollout.

Rollout ``i`` of a study flies the scenario drawn from ``key_i = fold_in(key(seed), i)``,
and each random factor ``f`` (a parameter, a sensor channel's bias, the fault's onset ...)
draws from its own stream ``fold_in(key_i, id(f))``, ``id`` a fixed hash of the factor's
name. A draw therefore depends only on (seed, i, factor): not on the chunk a rollout falls
in, the device it runs on, the other factors of the study, nor the controller. Every
controller flies the same scenarios (common random numbers), so controller comparisons are
paired, scenario by scenario.

The distributions come from the study (`qbjax.study.Distribution`); `draw` states each kind.
"""

from __future__ import annotations

import functools
import json
import math
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr, ndtri

from qbjax.core.params import PARAM_NAMES, Params
from qbjax.core.scenario import (
    CHANNELS,
    DISTURBANCE_FIELDS,
    FAULT_SHAPE_NAMES,
    FAULT_SHAPES,
    OU,
    Disturbance,
    Fault,
    GroundEffect,
    Noise,
    Rough,
    Scenario,
)
from qbjax.study.distribution import Distribution
from qbjax.study.schema import ROUGH_FIELDS
from qbjax.study.study import SCENARIO_KEYS, Study

ROUGH_TERMS: dict[str, tuple[str, ...]] = {
    "force": ("turb_force_sigma_x", "turb_force_sigma_y", "turb_force_sigma_z"),
    "torque": ("turb_torque_sigma_theta", "turb_torque_sigma_phi", "turb_torque_sigma_psi"),
    "rotor": ("rotor_noise_sigma",),
    "rotor_gain_std": ("rotor_gain_std",),
    "ground": ("ground_effect_radius",),
}
"""Each `qbjax.core.scenario.Rough` term and the intensity factors that bring it into being."""


def rough_terms(study: Study) -> tuple[str, ...]:
    """The `Rough` terms a study's rollouts have: those with an intensity not fixed at 0.

    This is the static switch: a study without any flies the program it flew before the
    terms existed, bit for bit; with one, the term's leaves are traced data.
    """
    d = study.disturbance
    return tuple(t for t, keys in ROUGH_TERMS.items()
                 if any(k in d and not d[k].is_fixed_zero() for k in keys))


def factor_id(name: str) -> int:
    """A fixed 31-bit id of a factor's name (its stream: ``fold_in(key_i, factor_id)``)."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def rollout_key(seed: int, i: jax.Array) -> jax.Array:
    """The key of rollout `i` of a study seeded `seed`."""
    return jax.random.fold_in(jax.random.key(seed), i)


def _unit_uniform(keys: jax.Array, dtype) -> jax.Array:
    """One draw per key on the open interval (0, 1), symmetric about 1/2.

    `jax.random.uniform` gives multiples of 2^-(mantissa bits) in [0, 1); adding half a step
    keeps the inverse normal CDF finite at both ends.
    """
    half = 2.0 ** -(jnp.finfo(dtype).nmant + 1)
    return jax.vmap(lambda k: jax.random.uniform(k, (), dtype))(keys) + half


def _normal_bounds(dist: Distribution) -> tuple[float, float] | None:
    """Standardised truncation [lo, hi] of a normal-based kind (None: not normal-based)."""
    if dist.kind == "normal":
        return -math.inf, math.inf
    if dist.kind == "truncnormal":
        return (dist.low - dist.mean) / dist.std, (dist.high - dist.mean) / dist.std
    if dist.kind == "lognormal":
        c = math.inf if dist.clip is None else dist.clip
        return -c, c
    return None


def draw(dist: Distribution, u: jax.Array, z: jax.Array | None = None) -> jax.Array:
    """The draw of `dist` for a unit uniform `u` in (0, 1), by inverse CDF.

    The kind is static (chosen while tracing). fixed: the value. uniform: ``U(low, high)``.
    normal: ``mean + std Z``, Z ~ N(0, 1). truncnormal: ``mean + std Z``, Z standard normal
    truncated to ``[(low - mean) / std, (high - mean) / std]``. lognormal:
    ``median exp(sigma Z)``, Z standard normal, truncated to ``[-clip, clip]`` when clip is
    set. choice: one of ``values``, probabilities proportional to ``weights`` (equal if
    none). randint: an integer of ``[low, high]`` (inclusive), uniform.

    Args:
        dist: the distribution.
        u: unit uniform draw.
        z: the standard normal ``ndtri(Phi(lo) + u (Phi(hi) - Phi(lo)))`` for the bounds
            of `_normal_bounds` (computed here if not given; a batch computes it at once).
    """
    k = dist.kind
    dtype = u.dtype
    if z is None and _normal_bounds(dist) is not None:
        lo, hi = _normal_bounds(dist)
        a, b = ndtr(jnp.asarray(lo, dtype)), ndtr(jnp.asarray(hi, dtype))
        z = jnp.clip(ndtri(a + u * (b - a)), lo, hi)
    if k == "fixed":
        return jnp.asarray(dist.value, dtype)
    if k == "uniform":
        return dist.low + (dist.high - dist.low) * u
    if k == "normal":
        return dist.mean + dist.std * z
    if k == "truncnormal":
        return jnp.clip(dist.mean + dist.std * z, dist.low, dist.high)
    if k == "lognormal":
        return dist.median * jnp.exp(dist.sigma * z)
    if k == "choice":
        w = np.ones(len(dist.values)) if dist.weights is None else np.asarray(dist.weights)
        cdf = jnp.asarray(np.cumsum(w)[:-1] / w.sum(), dtype)
        j = jnp.searchsorted(cdf, u, side="right")
        return jnp.asarray(dist.values, dtype)[j]
    if k == "randint":
        n = dist.high - dist.low + 1
        return (dist.low + jnp.minimum(jnp.floor(u * n), n - 1)).astype(dtype)
    raise AssertionError(k)


def random_factors(study: Study) -> dict[str, Distribution]:
    """Every random factor of the study, by stream name, with its distribution."""
    f: dict[str, Distribution] = {}
    for name, d in study.uncertainty.items():
        f[f"params.{name}"] = d
    for c in CHANNELS:
        f[f"noise.sigma.{c}"] = study.noise.channels[c].sigma
        f[f"noise.bias.{c}"] = study.noise.channels[c].bias
    f["noise.delay"] = study.noise.delay
    for name, d in study.disturbance.items():
        f[f"dist.{name}"] = d
    for name, d in study.initial.items():
        f[f"init.{name}"] = d
    if study.fault is not None:
        fs = study.fault
        n = len(fs.rotor)
        f["fault.present"] = Distribution("uniform", low=0.0, high=1.0)
        f["fault.rotor"] = Distribution("choice", values=tuple(float(r) for r in fs.rotor),
                                weights=(1.0,) * n)
        f["fault.magnitude"] = fs.magnitude
        f["fault.onset"] = fs.onset
        f["fault.shape"] = Distribution("choice",
                                        values=tuple(float(FAULT_SHAPES[s]) for s in fs.shape))
        f["fault.ramp"] = fs.ramp
        f["fault.period"] = fs.period
        f["fault.duty"] = fs.duty
    return {k: v for k, v in f.items() if v.kind != "fixed"} | {
        k: v for k, v in f.items() if v.kind == "fixed"
    }


def _sample_one(study: Study, dtype, i: jax.Array) -> tuple[Scenario, dict[str, jax.Array]]:
    key_i = rollout_key(study.seed, i)
    with jax.ensure_compile_time_eval():  # constants, not traced values
        nominal = {n: float(getattr(study.nominal(), n)) for n in PARAM_NAMES}
    dtc = study.sim.dt_control

    # One unit uniform per random factor, from the factor's own stream
    # fold_in(key_i, factor_id(name)); each distribution below maps it by inverse CDF.
    factors = random_factors(study)
    rand = [n for n, d in factors.items() if d.kind != "fixed"]
    ids = jnp.asarray([factor_id(n) for n in rand], jnp.uint32)
    keys = jax.vmap(lambda j: jax.random.fold_in(key_i, j))(ids)
    u_all = _unit_uniform(keys, dtype) if rand else jnp.zeros((0,), dtype)
    # The normal-based kinds share one vectorised inverse CDF (truncation per factor).
    bounds = [_normal_bounds(factors[n]) or (-np.inf, np.inf) for n in rand]
    bounds = np.array(bounds, dtype=np.float64).reshape(-1, 2)
    lo = jnp.asarray(bounds[:, 0], dtype)
    hi = jnp.asarray(bounds[:, 1], dtype)
    a, b = ndtr(lo), ndtr(hi)
    z_all = jnp.clip(ndtri(a + u_all * (b - a)), lo, hi)
    u = {n: (u_all[j], z_all[j]) for j, n in enumerate(rand)}

    def value(name: str, default: float = 0.0) -> jax.Array:
        d = factors.get(name)
        if d is None:
            return jnp.asarray(default, dtype)
        if d.kind == "fixed":
            return jnp.asarray(d.value, dtype)
        return draw(d, *u[name])

    # True plant: each uncertain Params field from its distribution (config
    # `uncertainty`), the others at their nominal values.
    params = Params(**{n: value(f"params.{n}", nominal[n]) for n in PARAM_NAMES})

    # Sensors: per channel sigma and bias (config `noise.<channel>`); one delay for all
    # channels, drawn in seconds and rounded to whole control periods.
    sigma = jnp.stack([value(f"noise.sigma.{c}") for c in CHANNELS])
    bias = jnp.stack([value(f"noise.bias.{c}") for c in CHANNELS])
    delay = jnp.round(value("noise.delay") / dtc).astype(jnp.int32)
    noise = Noise(sigma=sigma, bias=bias, delay=delay)

    # Disturbances: each scalar factor from its distribution (config `disturbance`), 0 if
    # not given.
    dv = {f: value(f"dist.{f}") for f in DISTURBANCE_FIELDS}
    dist = Disturbance(
        gyro_mean=dv["gyro_mean"], gyro_amp=dv["gyro_amp"], gyro_freq=dv["gyro_freq"],
        gyro_phase=dv["gyro_phase"],
        wind_mean=jnp.stack([dv["wind_x"], dv["wind_y"], dv["wind_z"]]),
        gust_amp=jnp.stack([dv["gust_x"], dv["gust_y"], dv["gust_z"]]),
        gust_freq=dv["gust_freq"], gust_phase=dv["gust_phase"],
    )

    # A real flight's disturbances (config `turb_*`, `rotor_*`, `ground_effect_*`): the
    # terms the study has (`rough_terms`), each factor from its distribution, at its
    # `ROUGH_FIELDS` default if not given. Their random sequences (OU noise, per-rotor
    # gain errors) come from the rollout's key, in the rollout.
    terms = rough_terms(study)
    rough = None
    if terms:
        rv = {f: value(f"dist.{f}", ROUGH_FIELDS[f][0]) for f in ROUGH_FIELDS}
        rough = Rough(
            force=OU(jnp.stack([rv[k] for k in ROUGH_TERMS["force"]]), rv["turb_force_tau"])
            if "force" in terms else None,
            torque=OU(jnp.stack([rv[k] for k in ROUGH_TERMS["torque"]]), rv["turb_torque_tau"])
            if "torque" in terms else None,
            rotor=OU(rv["rotor_noise_sigma"], rv["rotor_noise_tau"]) if "rotor" in terms else None,
            rotor_gain_std=rv["rotor_gain_std"] if "rotor_gain_std" in terms else None,
            ground=GroundEffect(rv["ground_effect_radius"], rv["ground_effect_height"])
            if "ground" in terms else None,
        )

    # Initial state: per channel (config `initial`), at rest on the ground otherwise.
    init = jnp.stack([value(f"init.{c}") for c in CHANNELS])

    # Fault: present with probability `probability` (Bernoulli: u < p); rotor uniform
    # among the listed ones; magnitude, onset, ramp, period and duty from their
    # distributions; shape uniform among the listed ones.
    f = study.fault
    if f is None:
        rotor = jnp.zeros((), jnp.int32)
        k = jnp.zeros((), dtype)
        onset = jnp.asarray(jnp.inf, dtype)
        shape = jnp.asarray(FAULT_SHAPES["abrupt"], jnp.int32)
        ramp, period, duty = (jnp.asarray(v, dtype) for v in (1.0, 1.0, 0.5))
    else:
        has = value("fault.present") < f.probability
        rotor = jnp.where(has, value("fault.rotor").astype(jnp.int32), 0)
        k = jnp.where(has, value("fault.magnitude"), 0.0).astype(dtype)
        onset = jnp.where(has, value("fault.onset"), jnp.inf).astype(dtype)
        shape = value("fault.shape").astype(jnp.int32)
        ramp, period, duty = value("fault.ramp"), value("fault.period"), value("fault.duty")
    kvec = jnp.where(jnp.arange(1, 5) == rotor, k, 0.0).astype(dtype)
    fault = Fault(k=kvec, onset=onset, shape=shape, ramp=ramp, period=period, duty=duty)

    # Sensor noise sequence of the flight: its own stream, shared by every controller.
    sensor = jax.random.key_data(jax.random.fold_in(key_i, factor_id("sensor")))
    sc = Scenario(params=params, fault=fault, noise=noise, disturbance=dist, init=init, key=sensor,
                  rough=rough)
    return sc, {"fault_rotor": rotor, "fault_k": k}


_SAMPLERS: dict[str, Any] = {}


def make_sampler(study: Study):
    """The jitted, vmapped sampler of `study`: ``indices (B,) -> (scenarios, extra)``.

    Compiled samplers are cached by the study's resolved config.
    """
    r = study._plain  # the study's resolved form, computed once per study
    key = json.dumps({k: r[k] for k in SCENARIO_KEYS}, sort_keys=True, default=str)
    if key not in _SAMPLERS:
        if len(_SAMPLERS) >= 8:
            _SAMPLERS.clear()
        dtype = jnp.dtype(study.sim.dtype)
        _SAMPLERS[key] = jax.jit(jax.vmap(functools.partial(_sample_one, study, dtype)))
    return _SAMPLERS[key]


def sample_scenarios(study: Study, indices) -> tuple[Scenario, dict[str, jax.Array]]:
    """The scenarios of rollouts `indices` (a batch), and what the batch cannot tell.

    Args:
        study: the validated study.
        indices: (B,) rollout indices.

    Returns:
        ``(scenarios, extra)``: the `Scenario` batch the rollout flies and ``extra`` with
        ``fault_rotor`` (B,) int (1..4, 0 for none) and ``fault_k`` (B,), the drawn loss.
    """
    return make_sampler(study)(jnp.asarray(indices, jnp.int32))


def factor_table(scenarios: Scenario, extra: dict[str, Any], dt_control: float,
                 n: int | None = None) -> dict[str, np.ndarray]:
    """Host-side columns describing each sampled scenario (the rollouts table's factors).

    Args:
        scenarios: a sampled batch.
        extra: the sampler's extra outputs.
        dt_control: control period [s] (sensor delay is reported in seconds).
        n: keep only the first n rows (drop padding).
    """
    sl = slice(None, n)
    a = lambda x: np.asarray(x)[sl]  # noqa: E731
    cols: dict[str, np.ndarray] = {}
    for name in PARAM_NAMES:
        cols[f"p_{name}"] = a(getattr(scenarios.params, name)).astype(np.float64)
    sig, bias = a(scenarios.noise.sigma), a(scenarios.noise.bias)
    for j, c in enumerate(CHANNELS):
        cols[f"noise_sigma_{c}"] = sig[:, j].astype(np.float64)
    for j, c in enumerate(CHANNELS):
        cols[f"noise_bias_{c}"] = bias[:, j].astype(np.float64)
    cols["noise_delay"] = a(scenarios.noise.delay).astype(np.float64) * dt_control
    d = scenarios.disturbance
    dcols = {
        "gyro_mean": d.gyro_mean, "gyro_amp": d.gyro_amp, "gyro_freq": d.gyro_freq,
        "gyro_phase": d.gyro_phase, "gust_freq": d.gust_freq, "gust_phase": d.gust_phase,
    }
    for j, ax in enumerate("xyz"):
        dcols[f"wind_{ax}"] = np.asarray(d.wind_mean)[:, j]
        dcols[f"gust_{ax}"] = np.asarray(d.gust_amp)[:, j]
    dcols.update(_rough_columns(scenarios.rough, len(np.asarray(d.gyro_mean))))
    for f in DISTURBANCE_FIELDS:
        cols[f"dist_{f}"] = a(dcols[f]).astype(np.float64)
    init = a(scenarios.init)
    for j, c in enumerate(CHANNELS):
        cols[f"init_{c}"] = init[:, j].astype(np.float64)
    rotor = a(extra["fault_rotor"]).astype(np.int64)
    fa = scenarios.fault
    shape_names = np.array(FAULT_SHAPE_NAMES, dtype=object)
    cols["fault_rotor"] = rotor
    cols["fault_k"] = a(extra["fault_k"]).astype(np.float64)
    cols["fault_onset"] = a(fa.onset).astype(np.float64)
    cols["fault_shape"] = np.where(rotor > 0, shape_names[a(fa.shape)], "none").astype(object)
    cols["fault_ramp"] = a(fa.ramp).astype(np.float64)
    cols["fault_period"] = a(fa.period).astype(np.float64)
    cols["fault_duty"] = a(fa.duty).astype(np.float64)
    return cols


def _rough_columns(rough: Rough | None, B: int) -> dict[str, np.ndarray]:
    """The `ROUGH_FIELDS` columns of a batch: a term's values, or its defaults if absent."""
    cols = {f: np.full(B, default) for f, (default, _, _) in ROUGH_FIELDS.items()}
    if rough is None:
        return cols
    for term, sigma_keys, tau_key in (("force", ROUGH_TERMS["force"], "turb_force_tau"),
                                      ("torque", ROUGH_TERMS["torque"], "turb_torque_tau"),
                                      ("rotor", ROUGH_TERMS["rotor"], "rotor_noise_tau")):
        ou = getattr(rough, term)
        if ou is not None:
            sig = np.broadcast_to(np.asarray(ou.sigma).reshape(B, -1), (B, len(sigma_keys)))
            for j, k in enumerate(sigma_keys):
                cols[k] = sig[:, j]
            cols[tau_key] = np.asarray(ou.tau)
    if rough.rotor_gain_std is not None:
        cols["rotor_gain_std"] = np.asarray(rough.rotor_gain_std)
    if rough.ground is not None:
        cols["ground_effect_radius"] = np.asarray(rough.ground.radius)
        cols["ground_effect_height"] = np.asarray(rough.ground.height)
    return cols
