"""The batched closed-loop rollout: plant + controller + sensors + faults, metrics in the scan.

One call of the function `make_rollout` returns flies a whole batch of scenarios:

    rollout = make_rollout(SimConfig(), "smc")
    out = rollout(gains, nominal, scenarios)      # one jit; batch axis first in and out

Time advances in `lax.scan` over control periods (grouped in blocks, see `SimConfig.block`);
inside each, the held (zero-order-hold) rotor commands drive `substeps` RK4 steps of the
plant. The metrics of the thesis' tables and the robustness statistics accumulate in the
scan carry (`qbjax.core.metrics`), so a batch of thousands never holds whole trajectories; a
decimated trajectory comes back only when `record_every` asks. The crash rules are
`qbjax.core.crash`, the random streams `qbjax.core.rng`.

What each controller is handed: measurements, reference, time and its own state, never
the scenario; an oracle (`Controller.oracle`) also the true fault's
`qbjax.core.scenario.FaultKnowledge` of each period. The rollout scores a controller's FDD
record against the true fault (`qbjax.core.metrics.fdd_verdict`) into ``out["ctrl"]``
beside the controller's own diagnostics.

Speed (see `studies/bench.py`): the whole batch advances as arrays with the batch as the
last, contiguous axis (the plant written on (16, B) states, the controller vmapped with
batch-last axes), sin/cos are SIMD polynomials (`plant.sincos`), the sensor noise of a block
is hashed at the block start, a small float32 batch's blocks are short enough that XLA runs
the time loop's kernels inline (`_inline_block`), and large batches are split across local
devices. A rollout's results do not depend on the batch it flies in. Gradients stay finite when a
vehicle blows up (`_finite_or_no_gradient`), and `remat` bounds reverse-mode memory.

A scenario's `rough` terms (turbulence, rotor thrust noise and gain errors, ground effect;
`qbjax.core.scenario.Rough`) exist in the compiled rollout only when the scenario pytree has
them: a calm batch flies the program it flew before they existed. Their random sequences
come from the scenario's key by streams that never meet the sensor noise's
(`qbjax.core.rng.rough_noise`, `qbjax.core.rng.rotor_gains`).

Physics step: 2.5 ms RK4, control at 200 Hz (2 substeps). `studies/convergence.py` halves the
step: the airborne SMC square then moves by under 3e-7 m (float64), far below sensor noise;
touchdown is resolved to first order only (the ground contact is not located within a step),
so the whole flight, landing included, moves by up to 2e-4 m.

The module is the rollout's settings and its time loop, one program traced as a whole:
what could stand alone (noise streams, crash rules, metrics, FDD scoring) lives beside it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core import crash, metrics, plant
from qbjax.core.controllers import get_controller
from qbjax.core.controllers.base import Controller
from qbjax.core.crash import CRASH_CAUSES
from qbjax.core.integrators import INTEGRATORS
from qbjax.core.metrics import Acc
from qbjax.core.params import Params
from qbjax.core.reference import Square, reference, reference_window_stats
from qbjax.core.rng import NOISE_RNGS, ROUGH_SLOTS, rotor_gains, rough_noise, sensor_noise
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

__all__ = ["CRASH_CAUSES", "SimConfig", "make_rollout", "reference_rows", "rollout_one"]
# CRASH_CAUSES names the codes of the rollout's ``crash_cause`` output (defined with the
# crash rules in `qbjax.core.crash`).


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings of a rollout (hashable: one compiled function per config).

    Attributes:
        square: the reference trajectory (altitude, timing, corner smoothing, duration):
            the thesis `Square` or another of `qbjax.core.trajectories.TRAJECTORIES`.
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
        noise_rng: generator of the sensor noise (`qbjax.core.rng.sensor_noise`):
            "threefry" gives exactly ``jax.random.normal(fold_in(key, k), (12,))``.
        remat: checkpoint reverse-mode differentiation per block of control periods: the
            backward pass then stores one carry per block and recomputes inside a block, so
            ``jax.grad`` of a full flight needs memory ~ sqrt(n_control) steps instead of all.
            Results are unchanged.
        block: control periods per block of the time loop (0: chosen; `record_every` when
            recording, about sqrt(n_control) with `remat`, else a few, fewer for a float32
            batch of a few rollouts, see `_inline_block`). Must divide n_control. Results do not
            depend on it.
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
_SEQUENTIAL_BYTES = 512  # XLA CPU runs a loop body inline when no buffer of it is larger


def _nbytes(v) -> int:
    return math.prod(v.shape) * jnp.dtype(v.dtype).itemsize


def _inline_block(n: int, L: int, carry, per_period) -> int:
    """The block length for a small batch: at most L, and short enough that XLA runs the
    time loop's kernels inline.

    XLA's CPU runtime runs the kernels of a loop body one after another on the calling
    thread only if none of their buffers exceeds 512 bytes; otherwise each kernel is
    dispatched through its thread pool, which costs more than the arithmetic of a batch of
    one or two (a flight with the sensor noise on flew 4x slower than with it off, all
    because a block's (8, 12, 2) noise is 768 bytes). So when the carry's buffers are that
    small, the block is cut until its inputs are too. The results do not depend on it.

    Args:
        n: control periods of the flight.
        L: the block length otherwise.
        carry: the time loop's carry (arrays or shapes).
        per_period: shapes of one period's block inputs (leading axis 1).
    """
    if max(_nbytes(v) for v in jax.tree.leaves(carry)) > _SEQUENTIAL_BYTES:
        return L
    fit = _SEQUENTIAL_BYTES // max(_nbytes(v) for v in jax.tree.leaves(per_period))
    if fit < 1 or fit >= L:
        return L
    return max(d for d in range(1, fit + 1) if n % d == 0)


def _divisor_near(n: int, target: int) -> int:
    """The divisor of n closest to target (the smaller one on a tie)."""
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: (abs(d - target), d))


class Carry(NamedTuple):
    x: jnp.ndarray  # (16,) plant state
    cstate: Any  # controller state
    acc: Acc
    buf: jnp.ndarray  # (max_delay + 1, 12) measurement history (newest first)
    ou: Any = None  # unit OU states of the present `Rough` terms at this period, by term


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
    acc0 = jax.tree.map(lambda v: jnp.broadcast_to(v[..., None], (*v.shape, B)),
                        metrics.init_acc(dtype))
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
            hard, tipped = crash.impact(x_new, cfg.tilt_crash, cfg.touchdown_crash)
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
        acc, en = metrics.accumulate(acc, cfg, t, x, ref.pos, F_cmd, F_sat, cmd_ok,
                                     sc.fault.onset, p.F_max, shift)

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
        acc = crash.record(acc, crash.cause(cmd_ok, x_new, tilt, hard, en > cfg.flyaway),
                           t + dtc)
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

    def inputs(kb):
        """What the periods kb (L,) read that depends on (key, k) and t alone."""
        if cfg.noise:
            W = jax.vmap(lambda k: sensor_noise(sc.key, k, cfg.noise_rng, dtype))(kb)
        else:
            W = jnp.zeros((kb.shape[0], 0), dtype)
        # The plant's inputs that depend on t alone (fault profile, gyroscopic speed, wind)
        # are also computed for the whole block: inside the step XLA re-derived them in the
        # kernel of every RK4 stage that reads them (24 libm sin per vehicle and period).
        held = jax.vmap(lambda t: (effectiveness(sc.fault, t), gyro_speed(sc.disturbance, t),
                                   wind_accel(sc.disturbance, t)))(kb.astype(dtype) * dtc)
        # The OU terms' normals of the next period (k + 1), drawn for the block as the
        # sensor noise is.
        W_ou = (jax.vmap(lambda k: rough_noise(sc.key, k + 1, ou_slots, dtype))(kb)
                if ou_terms else None)
        return W, held, W_ou

    # Time advances in blocks of L control periods: the sensor noise of a whole block is
    # drawn at its start (one fused kernel instead of the hash being re-derived inside every
    # consumer of the measurement), a recorded sample is taken at its start, and with
    # `remat` each block is one checkpoint of reverse-mode differentiation.
    L = cfg.block_length
    # float32 only: in float64 the compiled reverse pass of the short blocks (batches 1 and
    # 2, XLA's default options) crashes the process inside an XLA:CPU kernel (a `pad` fusion
    # of the backward loop body), so float64 rollouts keep the usual blocks.
    if not (cfg.block or cfg.record_every or cfg.remat) and cfg.dtype == "float32":
        L = _inline_block(cfg.n_control, L, carry0, jax.eval_shape(
            inputs, jax.ShapeDtypeStruct((1,), jnp.int32)))
    blocks = jnp.arange(cfg.n_control, dtype=jnp.int32).reshape(-1, L)

    def block(carry, kb):
        carry, samples = jax.lax.scan(control_step, carry, (kb, *inputs(kb)),
                                      unroll=min(_UNROLL_SCAN, L))
        return carry, (jax.tree.map(lambda s: s[0], samples) if cfg.record_every else None)

    if cfg.remat:
        block = jax.checkpoint(block, prevent_cse=False)
    carry, record = jax.lax.scan(block, carry0, blocks)
    if cfg.record_every:
        record = jax.tree.map(lambda r: jnp.moveaxis(r, -1, 0), record)  # (B, n_rec, ...)

    out = jax.vmap(lambda acc, s: metrics.finalize(acc, cfg, s, shift), in_axes=(-1, 0))(
        carry.acc, scenarios)
    diag = jax.vmap(ctrl.diagnostics, in_axes=-1)(carry.cstate)
    out["ctrl"] = {**diag, **metrics.fdd_verdict(diag, scenarios.fault)}
    if record is not None:
        out["record"] = record
    return out


_MIN_PER_DEVICE = 32  # smaller batches stay on one device (splitting them costs more)
_UNROLL_SUBSTEPS = 4  # physics substeps written out (not scanned) up to this many
_UNROLL_SCAN = 1  # control periods per iteration of the time loop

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
