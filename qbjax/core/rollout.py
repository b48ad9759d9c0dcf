"""The batched closed-loop rollout: plant + controller + sensors + faults, metrics in the scan.

One call of the function `make_rollout` returns flies a whole batch of scenarios:

    rollout = make_rollout(SimConfig(), "smc")
    out = rollout(gains, nominal, scenarios)      # one jit; batch axis first in and out

Time advances in `lax.scan` over control periods (grouped in blocks, see `SimConfig.block`);
inside each, the held (zero-order-hold) rotor commands drive `substeps` RK4 steps of the
plant. The metrics of the thesis' tables and the robustness statistics accumulate in the
scan carry, so a batch of thousands never holds whole trajectories; a decimated trajectory
comes back only when `record_every` asks.

Speed (see `studies/bench.py`): the whole batch advances as arrays with the batch as the
last, contiguous axis (the plant written on (16, B) states, the controller vmapped with
batch-last axes), sin/cos are SIMD polynomials (`plant.sincos`), the sensor noise of a block
is hashed at the block start, and large batches are split across local devices. A
rollout's results do not depend on the batch it flies in. Gradients stay finite when a
vehicle blows up (`_finite_or_no_gradient`), and `remat` bounds reverse-mode memory.

A scenario's `rough` terms (turbulence, rotor thrust noise and gain errors, ground effect;
`qbjax.core.scenario.Rough`) exist in the compiled rollout only when the scenario pytree has
them: a calm batch flies the program it flew before they existed. Their random sequences
come from the scenario's key by streams that never meet the sensor noise's
(`rough_noise`, `rotor_gains`).

Physics step: 2.5 ms RK4, control at 200 Hz (2 substeps). `studies/convergence.py` halves the
step: the airborne SMC square then moves by under 3e-7 m (float64), far below sensor noise;
touchdown is resolved to first order only (the ground contact is not located within a step),
so the whole flight, landing included, moves by up to 2e-4 m.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core import plant
from qbjax.core.controllers import get_controller
from qbjax.core.controllers.base import Controller
from qbjax.core.controllers.fdd import detection_report
from qbjax.core.integrators import INTEGRATORS
from qbjax.core.params import Params
from qbjax.core.reference import Square, reference, reference_window_stats, window_masks
from qbjax.core.scenario import (
    Rough,
    Scenario,
    effectiveness,
    fault_knowledge,
    gyro_speed,
    ou_coefficients,
    ou_step,
    thrust_factor,
    wind_accel,
)
from qbjax.errors import ConfigError

NOISE_RNGS = ("threefry",)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings of a rollout (hashable: one compiled function per config).

    Attributes:
        square: the reference trajectory (altitude, timing, corner smoothing, duration):
            the thesis `Square` or another of `qbjax.core.reference.TRAJECTORIES`.
        dt: physics step [s].
        substeps: physics steps per control period (control period = dt * substeps).
        integrator: "rk4" or "euler".
        noise: generate sensor noise (False skips the random numbers entirely).
        max_delay: longest sensor delay a scenario may ask for [control periods].
        record_every: keep the trajectory every this many control periods (0: none).
        tilt_crash: |pitch| or |roll| beyond this ends the flight as a crash [rad].
        touchdown_crash: touching the ground faster than this is a crash [m/s].
        flyaway: a position error beyond this is a crash (lost vehicle) [m].
        recovery_tol: position error a faulty flight must return under to count as
            recovered [m].
        dtype: "float32" or "float64".
        smooth: 0 for the true control laws; > 0 replaces sign / saturation by tanh of that
            relative width (only while tuning gains by gradient).
        noise_rng: generator of the sensor noise (see `sensor_noise`): "threefry" gives
            exactly ``jax.random.normal(fold_in(key, k), (12,))``.
        remat: checkpoint reverse-mode differentiation per block of control periods: the
            backward pass then stores one carry per block and recomputes inside a block, so
            ``jax.grad`` of a full flight needs memory ~ sqrt(n_control) steps instead of all.
            Results are unchanged.
        block: control periods per block of the time loop (0: chosen; `record_every` when
            recording, about sqrt(n_control) with `remat`, else a few). Must divide
            n_control. Results do not depend on it.
    """

    square: Square = Square()
    dt: float = 0.0025
    substeps: int = 2
    integrator: str = "rk4"
    noise: bool = True
    max_delay: int = 0
    record_every: int = 0
    tilt_crash: float = math.radians(60.0)
    touchdown_crash: float = 1.0
    flyaway: float = 3.0
    recovery_tol: float = 0.05
    dtype: str = "float32"
    smooth: float = 0.0
    noise_rng: str = "threefry"
    remat: bool = False
    block: int = 0

    def __post_init__(self):
        if not self.dt > 0:
            raise ConfigError(f"dt: must be > 0, got {self.dt}")
        if self.substeps < 1:
            raise ConfigError(f"substeps: must be >= 1, got {self.substeps}")
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"integrator: must be one of {sorted(INTEGRATORS)}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(f"dtype: must be float32 or float64, got {self.dtype!r}")
        if self.noise_rng not in NOISE_RNGS:
            raise ConfigError(f"noise_rng: must be one of {NOISE_RNGS}, got {self.noise_rng!r}")
        if self.max_delay < 0 or self.record_every < 0:
            raise ConfigError("max_delay and record_every must be >= 0")
        n = self.n_control
        if abs(n * self.dt_control - self.square.duration) > 1e-9 * max(1.0, n):
            raise ConfigError(
                f"duration: {self.square.duration} s is not a whole number of control "
                f"periods of {self.dt_control} s"
            )
        if self.record_every and n % self.record_every:
            raise ConfigError(
                f"record_every: {self.record_every} does not divide the {n} control periods"
            )
        if self.block < 0 or (self.block and n % self.block):
            raise ConfigError(f"block: {self.block} does not divide the {n} control periods")
        if self.block and self.record_every and self.block != self.record_every:
            raise ConfigError("block: must equal record_every when recording")

    @property
    def dt_control(self) -> float:
        return self.dt * self.substeps

    @property
    def n_control(self) -> int:
        return int(round(self.square.duration / self.dt_control))

    @property
    def block_length(self) -> int:
        """Control periods per block of the time loop (see `block`)."""
        if self.block:
            return self.block
        if self.record_every:
            return self.record_every
        target = math.isqrt(self.n_control) if self.remat else _NOISE_BLOCK
        return _divisor_near(self.n_control, target)

    @property
    def n_physics(self) -> int:
        return self.n_control * self.substeps

    def replace(self, **changes) -> SimConfig:
        return dataclasses.replace(self, **changes)


_NOISE_BLOCK = 8  # default block length: noise of 8 periods is 8 * 48 bytes per rollout


def _divisor_near(n: int, target: int) -> int:
    """The divisor of n closest to target (the smaller one on a tie)."""
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: (abs(d - target), d))


class Acc(NamedTuple):
    """Metric accumulators carried through the scan (one rollout)."""

    win_n: jnp.ndarray  # (6,) samples in each window
    win_sum: jnp.ndarray  # (6, 3) sum of (pos - shift)
    win_sq: jnp.ndarray  # (6, 3) sum of (pos - shift)^2
    n: jnp.ndarray  # samples flown before any crash
    err_sq: jnp.ndarray  # sum |e|^2
    err_sq_xyz: jnp.ndarray  # (3,) sum e_i^2
    err_max: jnp.ndarray  # max |e|
    tilt_max: jnp.ndarray  # max of max(|theta|, |phi|)
    rate_sq: jnp.ndarray  # sum of theta'^2 + phi'^2
    effort: jnp.ndarray  # sum of sum_i F_i^2 (saturated commands)
    sat: jnp.ndarray  # control periods with some rotor at a thrust limit
    pf_n: jnp.ndarray  # samples after the fault onset
    pf_err_sq: jnp.ndarray
    pf_z_sq: jnp.ndarray
    pf_err_max: jnp.ndarray
    last_above: jnp.ndarray  # last time after onset with |e| > recovery_tol
    crashed: jnp.ndarray
    crash_time: jnp.ndarray
    crash_cause: jnp.ndarray  # index into CRASH_CAUSES


CRASH_CAUSES = ("none", "tilt", "touchdown", "flyaway", "nonfinite", "nonfinite_command")
"""Names of the ``crash_cause`` codes (the code is the index; codes are never renumbered,
new causes are appended). A crash ends the flight at the end of the control period in which
it is seen; the vehicle is frozen there and its metrics cover what it flew before.

0 ``none``: no crash.
1 ``tilt``: |pitch| or |roll| beyond `SimConfig.tilt_crash` after any physics step,
  checked before the ground contact levels the vehicle, so touching down tipped over is a
  tilt crash however slowly it lands.
2 ``touchdown``: the ground reached faster than `SimConfig.touchdown_crash` (sink rate).
3 ``flyaway``: the position error beyond `SimConfig.flyaway` (a lost vehicle).
4 ``nonfinite``: the plant state turned inf or NaN under finite rotor commands (the
  physics blew up, e.g. a sampled mass of zero).
5 ``nonfinite_command``: the controller commanded an inf or NaN rotor force while the
  measured state was finite (a division by zero or a NaN gain in the control law). The
  command of that period enters neither the effort nor the saturation time.

When several hold in one period the first of nonfinite_command, nonfinite, tilt,
touchdown, flyaway is recorded (a bad command is why the state went bad).
"""


class Carry(NamedTuple):
    x: jnp.ndarray  # (16,) plant state
    cstate: Any  # controller state
    acc: Acc
    buf: jnp.ndarray  # (max_delay + 1, 12) measurement history (newest first)
    ou: Any = None  # unit OU states of the present `Rough` terms at this period, by term


def _init_acc(dtype) -> Acc:
    z = jnp.zeros((), dtype)
    return Acc(
        win_n=jnp.zeros(6, dtype), win_sum=jnp.zeros((6, 3), dtype),
        win_sq=jnp.zeros((6, 3), dtype), n=z, err_sq=z, err_sq_xyz=jnp.zeros(3, dtype),
        err_max=z, tilt_max=z, rate_sq=z, effort=z, sat=z, pf_n=z, pf_err_sq=z, pf_z_sq=z,
        pf_err_max=z,
        last_above=jnp.asarray(-jnp.inf, dtype), crashed=jnp.asarray(False),
        crash_time=jnp.asarray(jnp.inf, dtype), crash_cause=jnp.asarray(0, jnp.int32),
    )


def _threefry2x32(k1, k2, x1, x2):
    """The Threefry-2x32 hash (20 rounds), unrolled; bit-identical to `jax.random`'s.

    JAX lowers its own threefry on the CPU as a rolled loop; inside the rollout's scan that
    loop costs a dozen small kernels per control period. Written out, XLA fuses it into the
    surrounding elementwise code.
    """
    rotations = ((13, 15, 26, 6), (17, 29, 16, 24))
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x1 = x1 + ks[0]
    x2 = x2 + ks[1]
    for i in range(5):
        for r in rotations[i % 2]:
            x1 = x1 + x2
            x2 = (x2 << np.uint32(r)) | (x2 >> np.uint32(32 - r))
            x2 = x1 ^ x2
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x1, x2


def _bits_to_normal(bits: jnp.ndarray, dtype) -> jnp.ndarray:
    """Standard normal from uniform 32-bit words, exactly as `jax.random.normal` does it."""
    dtype = jnp.dtype(dtype)
    nbits = 8 * dtype.itemsize
    nmant = jnp.finfo(dtype).nmant
    uint = jnp.uint32 if nbits == 32 else jnp.uint64
    if nbits == 64:
        bits = bits.astype(uint) << np.uint64(32) | bits.astype(uint)
    one = np.array(1.0, dtype).view(uint)
    floats = jax.lax.bitcast_convert_type((bits >> uint(nbits - nmant)) | one, dtype) - 1.0
    lo = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype), dtype=dtype)
    u = jnp.maximum(lo, floats * (np.array(1.0, dtype) - lo) + lo)
    return np.array(np.sqrt(2.0), dtype) * jax.lax.erf_inv(u)


def sensor_noise(key: jnp.ndarray, k: jnp.ndarray, rng: str, dtype) -> jnp.ndarray:
    """Standard-normal sensor noise (12, ...) of control period k for each rollout's key.

    A rollout's noise depends only on its own key and k: not on the batch it is flown in,
    nor on where a time block starts.

    Args:
        key: (2, ...) uint32 key data of each rollout (the `Scenario.key`, batch last).
        k: control-period index (int32 scalar).
        rng: "threefry": the values of ``jax.random.normal(jax.random.fold_in(key, k),
            (12,))``.
        dtype: float dtype of the result.
    """
    k0, k1 = key[0], key[1]
    shape = k0.shape
    ku = jnp.broadcast_to(k.astype(jnp.uint32), shape)
    zero = jnp.zeros(shape, jnp.uint32)
    if rng == "threefry":
        f1, f2 = _threefry2x32(k0, k1, zero, ku)  # fold_in(key, k)
        j = jnp.arange(plant.N_RIGID, dtype=jnp.uint32).reshape((-1,) + (1,) * len(shape))
        b1, b2 = _threefry2x32(f1[None], f2[None], jnp.zeros_like(j), j)
        bits = b1 ^ b2
    else:
        raise ConfigError(f"noise_rng: unknown {rng!r}")
    return _bits_to_normal(bits, dtype)


ROUGH_SLOTS: dict[str, tuple[int, ...]] = {
    "force": (0, 1, 2), "torque": (3, 4, 5), "rotor": (6, 7, 8, 9),
}
"""Which normals of `rough_noise` drive each OU term of `qbjax.core.scenario.Rough`: a term's
draws do not depend on which other terms exist."""
_ROUGH_STREAM = 1  # first counter word of the OU noise's per-period fold (sensors: 0)
_GAIN_STREAM = 2  # first counter word of the per-rotor gain errors


def _hashed_normals(key: jnp.ndarray, stream: int, k: jnp.ndarray, slots, dtype):
    """Standard normals (len(slots), ...) from the words of hash(hash(key, (stream, k)), j).

    Slot s is word s % 2 of the hash with counter (0, s // 2); only the hashes the slots
    need are computed. The sensor noise uses counters (0, k) and one word per hash
    (`sensor_noise`), so a stream >= 1 never meets its counters: these draws are
    independent of the sensor noise, and turning them on leaves it unchanged.
    """
    k0, k1 = key[0], key[1]
    shape = k0.shape
    ku = jnp.broadcast_to(jnp.asarray(k).astype(jnp.uint32), shape)
    f1, f2 = _threefry2x32(k0, k1, jnp.full(shape, stream, jnp.uint32), ku)
    pairs = sorted({s // 2 for s in slots})
    j = jnp.asarray(pairs, jnp.uint32).reshape((-1,) + (1,) * len(shape))
    b1, b2 = _threefry2x32(f1[None], f2[None], jnp.zeros_like(j), j)
    words = [(b1, b2)[s % 2][pairs.index(s // 2)] for s in slots]
    return _bits_to_normal(jnp.stack(words), dtype)


def rough_noise(key: jnp.ndarray, k: jnp.ndarray, slots, dtype) -> jnp.ndarray:
    """Standard normals (len(slots), ...) driving the OU terms at control period k.

    Args:
        key: (2, ...) uint32 key data of each rollout (`Scenario.key`, batch last).
        k: control-period index.
        slots: which normals (see `ROUGH_SLOTS`).
        dtype: float dtype of the result.
    """
    return _hashed_normals(key, _ROUGH_STREAM, k, tuple(slots), dtype)


def rotor_gains(rough: Rough, key: jnp.ndarray, dtype) -> jnp.ndarray:
    """(4, ...) per-rotor thrust gains ``max(1 + rotor_gain_std n_i, 0)`` of each rollout.

    n_i are standard normals of the rollout's own stream (its key), fixed for the flight.

    Args:
        rough: the (batch-last) terms; `rough.rotor_gain_std` must be present.
        key: (2, ...) uint32 key data (batch last).
        dtype: float dtype.
    """
    n = _hashed_normals(key, _GAIN_STREAM, jnp.zeros((), jnp.uint32), (0, 1, 2, 3), dtype)
    return jnp.maximum(1.0 + rough.rotor_gain_std * n, 0.0)


def _finite_or_no_gradient(f, batch_last: bool = False, checked=lambda out: out):
    """`f` whose reverse-mode gradient is zero for every rollout whose outputs of `f` are not
    all finite.

    A vehicle whose step blows up (inf or NaN) is frozen by the rollout, so that step
    contributes nothing to any metric, and the cotangent reaching it is zero; but the
    linearisation of the step itself holds the infinities, and 0 * inf is NaN, which would
    then flow into the gains shared by the whole batch. Masking the input cotangents of such
    rollouts after the step's own VJP removes them. The forward computation is `f` itself;
    forward-mode differentiation is not supported through it.

    Args:
        f: the function; with `batch_last` every array argument and output carries the
            batch as its last axis, else `f` sees one rollout (e.g. inside a vmap).
        batch_last: see `f`.
        checked: the part of the outputs that must be finite. A controller's state may hold
            infinities by design (e.g. "no detection yet" times), so for the controller only
            its rotor commands are checked: masking on the state zeroed the gradient of every
            step before a detection.
    """

    def ok_of(out):
        ok = jnp.asarray(True)
        for v in jax.tree.leaves(checked(out)):
            if jnp.issubdtype(v.dtype, jnp.inexact):
                fin = jnp.isfinite(v)
                lead = tuple(range(v.ndim - 1)) if batch_last else None
                ok = ok & (jnp.all(fin, axis=lead) if (v.ndim > 1 or not batch_last) else fin)
        return ok

    @jax.custom_vjp
    def g(*args):
        return f(*args)

    def fwd(*args):
        out, vjp = jax.vjp(f, *args)
        return out, (vjp, ok_of(out))

    def bwd(res, ct):
        vjp, ok = res
        cts = vjp(ct)

        def mask(c):
            if not jnp.issubdtype(c.dtype, jnp.inexact):
                return c
            return jnp.where(ok, c, jnp.zeros_like(c))  # ok: () or (B,) against (..., B)

        return jax.tree.map(mask, cts)

    g.defvjp(fwd, bwd)
    return g


def _batch_last(tree):
    return jax.tree.map(lambda v: jnp.moveaxis(v, 0, -1) if jnp.ndim(v) else v, tree)


def _batch_first(tree):
    return jax.tree.map(lambda v: jnp.moveaxis(v, -1, 0), tree)


def _sqrt0(v):
    """sqrt with a zero gradient at 0 (e.g. no error or no motion), not an infinite one."""
    pos = v > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, v, 1.0)), 0.0)


def _batched_rollout(cfg: SimConfig, ctrl, gains, nominal: Params, scenarios: Scenario):
    """Fly a batch of scenarios (batch axis first on every leaf) under one scan.

    Inside, every per-rollout array keeps the batch as its last (fastest) axis: the state is
    (16, B), so that each state component is one contiguous vector of B vehicles and the
    plant's arithmetic runs as straight SIMD loops. The controller is vmapped with the batch
    axis last; the reference, the window masks and the fault clock depend only on t and are
    computed once per control period for the whole batch.
    """
    dtype = jnp.dtype(cfg.dtype)
    step = INTEGRATORS[cfg.integrator]
    dt, dtc = cfg.dt, cfg.dt_control
    B = scenarios.init.shape[0]
    sc = _batch_last(scenarios)
    p = sc.params
    shift_np, _ = reference_window_stats(cfg.square, dtc)
    # Centre window sums on the reference (precision). A window the flight never reaches
    # has a NaN reference mean; its sums are masked to 0, but 0 * NaN would still poison
    # the reverse pass through the squared sums, so it is centred on 0 instead.
    shift = jnp.asarray(np.nan_to_num(shift_np), dtype)
    smooth_kw = {"smooth": cfg.smooth} if cfg.smooth else {}

    def control(gains, nominal, meas, ref, cstate, t, *told):
        # An oracle is told the fault (`told`: its `FaultKnowledge` at t); no controller is
        # handed the scenario itself.
        kw = {"fault": told[0]} if told else {}
        return ctrl.control(gains, nominal, meas, ref, cstate, t, dtc, **kw, **smooth_kw)

    vcontrol = jax.vmap(_finite_or_no_gradient(control, checked=lambda out: out[0]),
                        in_axes=(None, None, -1, None, -1, None) + (-1,) * ctrl.oracle,
                        out_axes=-1)
    vknowledge = jax.vmap(fault_knowledge, in_axes=(-1, None), out_axes=-1)
    # The controller state starts alike in every rollout: it knows only gains and model.
    cstate0 = jax.tree.map(lambda v: jnp.broadcast_to(jnp.asarray(v)[..., None],
                                                      (*jnp.shape(v), B)),
                           ctrl.init_state(gains, nominal))

    init = sc.init.astype(dtype)  # (12, B)
    x0 = jnp.concatenate([init, jnp.zeros((4, B), dtype)])
    buf0 = jnp.broadcast_to(init, (cfg.max_delay + 1, plant.N_RIGID, B))
    acc0 = jax.tree.map(lambda v: jnp.broadcast_to(v[..., None], (*v.shape, B)), _init_acc(dtype))
    # The terms of `Scenario.rough` that exist (decided by the pytree's structure, so when
    # the rollout is traced): absent ones add no code. The OU states are unit processes
    # started from their stationary law (x_0 = n_0), scaled by each term's sigma when used.
    rough = sc.rough if sc.rough is not None else Rough()
    ou_terms = tuple(n for n in ROUGH_SLOTS if getattr(rough, n) is not None)
    ou_slots = sum((ROUGH_SLOTS[n] for n in ou_terms), ())
    ou_coef = {n: ou_coefficients(getattr(rough, n).tau.astype(dtype), dtc) for n in ou_terms}
    gain = None if rough.rotor_gain_std is None else rotor_gains(rough, sc.key, dtype)
    ground = None if rough.ground is None else (rough.ground.radius.astype(dtype),
                                                rough.ground.height.astype(dtype))

    def split_ou(n):  # (len(ou_slots), B) normals -> {term: (n_axes, B)}
        out, i = {}, 0
        for t in ou_terms:
            out[t] = n[i: i + len(ROUGH_SLOTS[t])]
            i += len(ROUGH_SLOTS[t])
        return out

    ou0 = split_ou(rough_noise(sc.key, jnp.zeros((), jnp.int32), ou_slots, dtype)) \
        if ou_terms else None
    carry0 = Carry(x0, cstate0, acc0, buf0, ou0)
    delay = jnp.clip(sc.noise.delay, 0, cfg.max_delay)

    @functools.partial(_finite_or_no_gradient, batch_last=True)
    def physics(x, F_cmd, p, eff, Omega, wind, extra):
        torque, gr = extra.get("torque"), extra.get("ground")

        def sub(x, hit, tip):
            x_new = step(plant.vector_field, x, dt, F_cmd, p, eff, Omega, wind, torque, gr)
            hard = (x_new[plant.Z] < 0.0) & (x_new[plant.ZD] < -cfg.touchdown_crash)
            # Tilt before the ground contact levels the vehicle: a tipped landing is a crash.
            tipped = jnp.maximum(jnp.abs(x_new[plant.TH]), jnp.abs(x_new[plant.PH])) \
                > cfg.tilt_crash
            return plant.ground_contact(x_new), hit | hard, tip | tipped

        hard = tip = jnp.zeros((B,), bool)
        if cfg.substeps <= _UNROLL_SUBSTEPS:
            for _ in range(cfg.substeps):
                x, hard, tip = sub(x, hard, tip)
        else:
            (x, hard, tip), _ = jax.lax.scan(lambda c, _: (sub(*c), None), (x, hard, tip),
                                             None, length=cfg.substeps)
        return x, hard, tip

    def control_step(carry: Carry, kw):
        k, w, (eff, Omega, wind), w_ou = kw
        x, cstate, acc, buf, ou = carry
        t = k.astype(dtype) * dtc
        alive = ~acc.crashed

        # Sensors: noise, bias and delay on the rigid-body state.
        meas_now = x[: plant.N_RIGID] + sc.noise.bias
        if cfg.noise:
            meas_now = meas_now + sc.noise.sigma * w
        if cfg.max_delay:
            buf = jnp.concatenate([meas_now[None], buf[:-1]])
            meas = buf[0]
            for d in range(1, cfg.max_delay + 1):
                meas = jnp.where(delay == d, buf[d], meas)
        else:
            meas = meas_now

        ref = reference(t, cfg.square)
        told = (vknowledge(sc.fault, t),) if ctrl.oracle else ()
        F_cmd, cstate_new = vcontrol(gains, nominal, meas, ref, cstate, t, *told)
        F_sat = plant.saturate(p, F_cmd)
        cmd_ok = jnp.all(jnp.isfinite(F_cmd), axis=0)  # else a crash (nonfinite_command)

        # Metrics of the state at t, before it is advanced.
        pos = x[plant.POS]  # (3, B) x, y, z (a strided slice)
        e = ref.pos[:, None] - pos
        e2 = jnp.sum(e * e, axis=0)
        en = _sqrt0(e2)  # |e|; e = 0 at t = 0, where sqrt' would be infinite
        tilt_now = jnp.maximum(jnp.abs(x[plant.TH]), jnp.abs(x[plant.PH]))
        a = alive.astype(dtype)
        wm = window_masks(t, cfg.square).astype(dtype)[:, None] * a  # (6, B)
        d = pos[None] - shift[:, :, None]  # (6, 3, B)
        after = (t >= sc.fault.onset) & alive
        af = after.astype(dtype)
        at_limit = jnp.any((F_cmd <= 0.0) | (F_cmd >= p.F_max), axis=0)
        acc = acc._replace(
            win_n=acc.win_n + wm,
            win_sum=acc.win_sum + wm[:, None] * d,
            win_sq=acc.win_sq + wm[:, None] * d * d,
            n=acc.n + a,
            err_sq=acc.err_sq + a * e2,
            err_sq_xyz=acc.err_sq_xyz + a * e * e,
            err_max=jnp.where(alive, jnp.maximum(acc.err_max, en), acc.err_max),
            tilt_max=jnp.where(alive, jnp.maximum(acc.tilt_max, tilt_now), acc.tilt_max),
            rate_sq=acc.rate_sq + a * (x[plant.THD] ** 2 + x[plant.PHD] ** 2),
            effort=acc.effort + jnp.where(cmd_ok, a * jnp.sum(F_sat * F_sat, axis=0), 0.0),
            sat=acc.sat + (a * cmd_ok) * at_limit.astype(dtype),
            pf_n=acc.pf_n + af,
            pf_err_sq=acc.pf_err_sq + af * e2,
            pf_z_sq=acc.pf_z_sq + af * e[2] * e[2],
            pf_err_max=jnp.where(after, jnp.maximum(acc.pf_err_max, en), acc.pf_err_max),
            last_above=jnp.where(after & (en > cfg.recovery_tol), t, acc.last_above),
        )

        # Advance the plant over one control period with the command held. The rough
        # terms (`Scenario.rough`) are held over it too: turbulence joins the wind and the
        # torque input, rotor noise and gain errors scale each rotor's effectiveness.
        torque = None
        if ou is not None:
            if "force" in ou:
                wind = wind + rough.force.sigma * ou["force"]
            if "torque" in ou:
                torque = rough.torque.sigma * ou["torque"]
            if "rotor" in ou:
                eff = eff * thrust_factor(rough.rotor.sigma, ou["rotor"])
            # The next period's unit states, by the exact OU step (`qbjax.core.scenario.OU`).
            nxt = split_ou(w_ou)
            ou = {t: ou_step(ou[t], nxt[t], ou_coef[t]) for t in ou}
        if gain is not None:
            eff = eff * gain
        held = plant.computed_once(F_sat, eff, Omega, wind, *(() if torque is None else (torque,)))
        extra = {} if torque is None else {"torque": held[4]}
        if ground is not None:
            extra["ground"] = ground
        x_new, hard, tilt = physics(x, held[0], p, held[1], held[2], held[3], extra)
        away = en > cfg.flyaway
        bad = ~jnp.all(jnp.isfinite(x_new), axis=0)
        cause = jnp.where(~cmd_ok, 5, jnp.where(bad, 4, jnp.where(
            tilt, 1, jnp.where(hard, 2, jnp.where(away, 3, 0)))))
        crash_now = alive & (cause > 0)
        acc = acc._replace(
            crashed=acc.crashed | crash_now,
            crash_time=jnp.where(crash_now, t + dtc, acc.crash_time),
            crash_cause=jnp.where(crash_now, cause, acc.crash_cause),
        )
        # A crashed vehicle stays where it crashed: no NaN or runaway ever reaches the metrics.
        keep = acc.crashed
        x_next = jnp.where(keep, x, x_new)
        cstate_next = jax.tree.map(lambda o, n: jnp.where(keep, o, n), cstate, cstate_new)

        sample = None
        if cfg.record_every:
            U = jax.vmap(plant.mixer, in_axes=(None, -1), out_axes=-1)(nominal, F_cmd)
            sample = {
                "t": jnp.broadcast_to(t, (B,)), "state": x[: plant.N_RIGID],
                "ref": jnp.broadcast_to(ref.pos[:, None], (3, B)), "meas": meas,
                "U": U, "F_cmd": F_sat, "F": eff * x[plant.F_SLICE],
            }
        return Carry(x_next, cstate_next, acc, buf, ou), sample

    # Time advances in blocks of L control periods: the sensor noise of a whole block is
    # drawn at its start (one fused kernel instead of the hash being re-derived inside every
    # consumer of the measurement), a recorded sample is taken at its start, and with
    # `remat` each block is one checkpoint of reverse-mode differentiation.
    L = cfg.block_length
    blocks = jnp.arange(cfg.n_control, dtype=jnp.int32).reshape(-1, L)

    def block(carry, kb):
        if cfg.noise:
            W = jax.vmap(lambda k: sensor_noise(sc.key, k, cfg.noise_rng, dtype))(kb)
        else:
            W = jnp.zeros((L, 0), dtype)
        # The plant's inputs that depend on t alone (fault profile, gyroscopic speed, wind)
        # are also computed for the whole block: inside the step XLA re-derived them in the
        # kernel of every RK4 stage that reads them (24 libm sin per vehicle and period).
        held = jax.vmap(lambda t: (effectiveness(sc.fault, t), gyro_speed(sc.dist, t),
                                   wind_accel(sc.dist, t)))(kb.astype(dtype) * dtc)
        # The OU terms' normals of the next period (k + 1), drawn for the block as the
        # sensor noise is.
        W_ou = (jax.vmap(lambda k: rough_noise(sc.key, k + 1, ou_slots, dtype))(kb)
                if ou_terms else None)
        carry, samples = jax.lax.scan(control_step, carry, (kb, W, held, W_ou),
                                      unroll=min(_UNROLL_SCAN, L))
        return carry, (jax.tree.map(lambda s: s[0], samples) if cfg.record_every else None)

    if cfg.remat:
        block = jax.checkpoint(block, prevent_cse=False)
    carry, record = jax.lax.scan(block, carry0, blocks)
    if cfg.record_every:
        record = jax.tree.map(lambda r: jnp.moveaxis(r, -1, 0), record)  # (B, n_rec, ...)

    out = jax.vmap(lambda acc, s: finalize(acc, cfg, s, shift), in_axes=(-1, 0))(
        carry.acc, scenarios)
    diag = jax.vmap(ctrl.diagnostics, in_axes=-1)(carry.cstate)
    out["ctrl"] = {**diag, **fdd_verdict(diag, scenarios.fault)}
    if record is not None:
        out["record"] = record
    return out


_MIN_PER_DEVICE = 32  # smaller batches stay on one device (splitting them costs more)
_UNROLL_SUBSTEPS = 4  # physics substeps written out (not scanned) up to this many
_UNROLL_SCAN = 1  # control periods per iteration of the time loop


def finalize(acc: Acc, cfg: SimConfig, sc: Scenario, shift) -> dict[str, Any]:
    """Per-rollout metrics from the accumulators (inside jit; pure arithmetic)."""
    dtc = cfg.dt_control
    wn = jnp.maximum(acc.win_n, 1.0)[:, None]
    m = acc.win_sum / wn
    var = jnp.maximum(acc.win_sq / wn - m * m, 0.0)
    n = jnp.maximum(acc.n, 1.0)
    pfn = jnp.maximum(acc.pf_n, 1.0)
    has_fault = jnp.isfinite(sc.fault.onset) & (acc.pf_n > 0)
    recovery = jnp.where(
        acc.last_above >= sc.fault.onset, acc.last_above + dtc - sc.fault.onset, 0.0
    )
    return {
        # (6, 3) per-window mean and variance of x, y, z [m, m^2]; NaN where not flown.
        "win_mean": jnp.where(acc.win_n[:, None] > 0, m + shift, jnp.nan),
        "win_var": jnp.where(acc.win_n[:, None] > 0, var, jnp.nan),
        "rmse": jnp.sqrt(acc.err_sq / n),
        "rmse_xyz": jnp.sqrt(acc.err_sq_xyz / n),
        "max_err": acc.err_max,
        "max_tilt": acc.tilt_max,  # largest |pitch| or |roll| flown [rad]
        "rate_rms": _sqrt0(acc.rate_sq / n),  # RMS pitch and roll rate [rad/s]
        "effort": acc.effort / n,  # mean sum_i F_i^2 [N^2]
        "sat_time": acc.sat * dtc,
        "flight_time": acc.n * dtc,
        "crashed": acc.crashed,
        "crash_time": acc.crash_time,
        "crash_cause": acc.crash_cause,
        "has_fault": has_fault,
        "pf_rmse": jnp.where(has_fault, jnp.sqrt(acc.pf_err_sq / pfn), jnp.nan),
        "pf_z_rmse": jnp.where(has_fault, jnp.sqrt(acc.pf_z_sq / pfn), jnp.nan),
        "pf_max_err": jnp.where(has_fault, acc.pf_err_max, jnp.nan),
        "recovery_time": jnp.where(has_fault & ~acc.crashed, recovery, jnp.nan),
        # Error still above recovery_tol at the last sample after the onset: recovery_time
        # is then a censoring time (the flight ended first), not a recovery.
        "recovery_censored": ~acc.crashed & (acc.last_above + 1.5 * dtc >= acc.n * dtc),
    }


def fdd_verdict(diag: dict[str, Any], fault) -> dict[str, jnp.ndarray]:
    """The score of a controller's FDD record against the true fault (batched or not).

    For a controller whose `diagnostics` report an FDD record (``fdd_time``, ``fdd_rotor``;
    `qbjax.core.controllers.fdd.diagnostics`): ``fdd_delay``, ``fdd_false_alarm`` and
    ``fdd_correct`` of `qbjax.core.controllers.fdd.detection_report`; else nothing. Computed
    here, with the other metrics, because only the rollout knows the truth.
    """
    if "fdd_time" not in diag or "fdd_rotor" not in diag:
        return {}
    rep = detection_report(diag, fault)
    return {"fdd_delay": rep["delay"], "fdd_false_alarm": rep["false_alarm"],
            "fdd_correct": rep["correct"]}


def _padded_rollout(cfg: SimConfig, ctrl: Controller, gains, nominal, scenarios):
    """`_batched_rollout`, with a batch of one flown as two (`make_rollout`)."""
    if scenarios.init.shape[0] != 1:
        return _batched_rollout(cfg, ctrl, gains, nominal, scenarios)
    twice = jax.tree.map(lambda v: jnp.concatenate([v, v]), scenarios)
    return jax.tree.map(lambda v: v[:1], _batched_rollout(cfg, ctrl, gains, nominal, twice))


@functools.lru_cache(maxsize=64)
def make_rollout(cfg: SimConfig, controller: str, split: bool = True):
    """The jitted, vmapped rollout of `controller` under `cfg`.

    With `split` and several local devices (e.g. the CPU split into cores by
    ``XLA_FLAGS=--xla_force_host_platform_device_count=2``), a batch of at least 32 rollouts
    per device is split evenly across them (`jax.shard_map`; padded with copies of its last
    scenario when it does not divide); ``split=False`` keeps the whole batch on the default
    device (for callers that place batches on devices themselves, e.g. `qbjax.sweep`).
    Rollouts are independent and their results do not depend on the batch they fly in, so
    this changes the speed only. A single rollout flies in a batch of two (itself twice):
    XLA compiles a batch of one differently (its size-1 axis folded away), which moves the
    results by float rounding (1e-7..1e-6 relative), enough to shift a fault detection by
    a control period. From two rollouts on, every batch size gives bit-identical results.

    Returns:
        ``rollout(gains, nominal, scenarios) -> dict`` of per-rollout arrays with the batch
        axis first; `gains` and `nominal` are shared by the whole batch (and differentiable).
    """
    ctrl = get_controller(controller)
    batched = functools.partial(_padded_rollout, cfg, ctrl)
    devices = jax.local_devices()
    if len(devices) == 1 or not split:
        return jax.jit(batched)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    spec = jax.sharding.PartitionSpec
    over_devices = jax.shard_map(batched, mesh=mesh, in_specs=(spec(), spec(), spec("batch")),
                                 out_specs=spec("batch"), check_vma=False)

    def sharded(gains, nominal, scenarios):
        B = scenarios.init.shape[0]
        if B < _MIN_PER_DEVICE * len(devices):
            return batched(gains, nominal, scenarios)
        pad = -B % len(devices)
        if pad:
            scenarios = jax.tree.map(
                lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], pad, axis=0)]), scenarios)
        out = over_devices(gains, nominal, scenarios)
        return jax.tree.map(lambda v: v[:B], out) if pad else out

    return jax.jit(sharded)


def rollout_one(cfg: SimConfig, controller: str, gains, nominal: Params, scenario: Scenario):
    """One scenario (no batch axis) through the batched rollout; returns unbatched outputs."""
    batch = jax.tree.map(lambda v: v[None], scenario)
    out = make_rollout(cfg, controller)(gains, nominal, batch)
    return jax.tree.map(lambda v: v[0], out)


def reference_rows(cfg: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The reference's per-window mean and variance (6, 3), the tables' "Ref" rows."""
    return reference_window_stats(cfg.square, cfg.dt_control)
