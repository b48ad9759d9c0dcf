"""Calibration of the disturbance and sensor model to the thesis' flight tests, by gradient.

The flight tests (`qbjax.flight_tests`) give, per controller, axis and window, the mean and
the variance of the flown position. In the constant-reference windows of an axis (where its
reference is held, `qbjax.flight_tests.window_class`) the variance measures how rough the
world was: what turbulence, thrust noise and sensor noise leave of a hover or a straight
leg. Calibration finds the world parameters theta (intensities, correlation times, sensor
noise) under which the simulator's distribution of those statistics, over a batch of
sampled flights of one controller, matches the flights:

    L(theta) = w_var  mean_targets ( E_b[log v_b(w, a)] - log v_flight(w, a) )^2
             + w_off  mean_axes    ( log(E_b,w[o_b(w, a)^2] + eps^2)
                                     - log(mean_w o_flight(w, a)^2 + eps^2) )^2
             + w_prior sum_params ((log theta_p - log median_p) / log_sd_p)^2

over the fitted controller's usable constant-reference entries (w, a); b runs over the
batch. ``v_b`` and ``o_b`` are the window's variance and mean offset (mean minus the
reference's mean) *as measured*: the tables were computed from the position the motion
capture logged, i.e. the true position plus the sensor's bias and white noise, so
``v = win_var + sigma_pos^2`` and ``o = win_mean + bias - ref_mean`` (the noise of a sample
is independent of the true position at that sample: the controller responds to it one
control period later). The variance term matches the mean of the log-variance, i.e. the
median of a log-normal spread, which is what the report compares with; the offset term
matches the second moment of the offsets (the flights' offsets are single draws of a
distribution centred near zero, so only their size is a target), with eps = 1 mm against
log 0.

Parametrisation. Every fitted parameter is positive and bounded, ``theta = lo *
(hi / lo) ** sigmoid(u)``; the optimiser works on u (Adam with a global-norm clip and a
cosine-decayed step). Parameters act on the study's sampled scenarios in one of two ways:

- ``value``: every rollout flies theta (a noise sigma, a turbulence intensity or time
  constant): the leaf is set to theta.
- ``std``: each rollout draws N(0, theta^2) (a sensor bias, a steady wind): the calibration
  samples its scenarios from the study with that factor drawn N(0, 1) and multiplies the
  leaf by theta (the reparametrisation trick). A study with the factor N(0, theta^2) draws
  theta times the same standard normal from the same stream, so the preset study flies the
  very scenarios the calibration saw.

Step k flies the fresh rollouts ``k * batch .. (k + 1) * batch - 1`` of the calibration's
own seed (counter-based, so the step is the run's whole random state and a resumed run
repeats an uninterrupted one). The result is the mean of u over the last `average`
fraction of the steps (iterate averaging against the noise of small batches).

The core here holds no pandas or matplotlib (`qbjax.calibrate_report` and the CLI do the
host side).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from qbjax.config import CHANNELS
from qbjax.core.params import Params
from qbjax.core.reference import WINDOW_NAMES, WINDOWS
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows
from qbjax.core.scenario import Scenario
from qbjax.errors import ConfigError
from qbjax.flight_tests import AXES, FAULT_ONSET, FlightTests, constant_windows

KINDS = ("value", "std")
POS_CHANNELS = (0, 2, 4)  # x, y, z in the 12 rigid-body channels
OFFSET_EPS = 1e-3  # m: offsets below a millimetre are all alike to the offset term


# --- Which scenario leaf a config key sets -------------------------------------------------


def _leaf_table() -> dict[str, tuple[tuple[str, ...], int | None]]:
    """Study-config key -> (attribute path in `Scenario`, index on the last axis or None)."""
    t: dict[str, tuple[tuple[str, ...], int | None]] = {}
    for j, c in enumerate(CHANNELS):
        t[f"noise.{c}.sigma"] = (("noise", "sigma"), j)
        t[f"noise.{c}.bias"] = (("noise", "bias"), j)
    for j, ax in enumerate(AXES):
        t[f"disturbance.wind_{ax}"] = (("disturbance", "wind_mean"), j)
        t[f"disturbance.gust_{ax}"] = (("disturbance", "gust_amp"), j)
    for f in ("gyro_mean", "gyro_amp", "gyro_freq", "gust_freq"):
        t[f"disturbance.{f}"] = (("disturbance", f), None)
    # The disturbances of a real indoor flight (`qbjax.core.scenario.Rough`); a study flies a
    # term only when its intensity is given and not 0, so the calibration's own study
    # gives every fitted intensity its starting value.
    for j, ax in enumerate(AXES):
        t[f"disturbance.turb_force_sigma_{ax}"] = (("rough", "force", "sigma"), j)
    for j, ax in enumerate(("theta", "phi", "psi")):
        t[f"disturbance.turb_torque_sigma_{ax}"] = (("rough", "torque", "sigma"), j)
    t["disturbance.turb_force_tau"] = (("rough", "force", "tau"), None)
    t["disturbance.turb_torque_tau"] = (("rough", "torque", "tau"), None)
    t["disturbance.rotor_noise_sigma"] = (("rough", "rotor", "sigma"), None)
    t["disturbance.rotor_noise_tau"] = (("rough", "rotor", "tau"), None)
    t["disturbance.rotor_gain_std"] = (("rough", "rotor_gain_std"), None)
    return t


LEAVES: dict[str, tuple[tuple[str, ...], int | None]] = _leaf_table()
"""The config keys a calibration parameter may set, and the `Scenario` leaf of each.
Disturbance models add their own entries with `register_leaf`."""


def register_leaf(key: str, path: Sequence[str], index: int | None = None) -> None:
    """Declare that study-config `key` sets the Scenario leaf at `path` (and `index`)."""
    LEAVES[key] = (tuple(path), index)


def _get(obj, path):
    for p in path:
        obj = getattr(obj, p, None)
        if obj is None:
            raise ConfigError(f"the scenarios have no {'.'.join(path)}: the study does not "
                              "fly the term this parameter sets (give it a non-zero value)")
    return obj


def _set(obj, path, value):
    if not path:
        return value
    child = getattr(obj, path[0])
    return dataclasses.replace(obj, **{path[0]: _set(child, path[1:], value)})


def _apply(sc: Scenario, key: str, kind: str, theta) -> Scenario:
    """The batch `sc` (batch axis first) with `key`'s leaf set to theta (``value``) or
    multiplied by it (``std``, on a batch sampled with that factor ~ N(0, 1))."""
    path, idx = LEAVES[key]
    leaf = _get(sc, path)
    theta = jnp.asarray(theta, leaf.dtype)
    if idx is None:
        new = jnp.full_like(leaf, theta) if kind == "value" else leaf * theta
    else:
        new = (leaf.at[..., idx].set(theta) if kind == "value"
               else leaf.at[..., idx].multiply(theta))
    return _set(sc, path, new)


# --- Parameters ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CalibParam:
    """One fitted parameter.

    Attributes:
        name: its name in the history and the report.
        keys: the study-config keys it sets (several keys share one value, e.g. the x and y
            channels of one sensor).
        kind: "value" or "std" (module docstring).
        init: starting value.
        lo, hi: bounds, 0 < lo < init < hi.
        prior_median: median of a weak log-normal prior (None: no prior).
        prior_log_sd: its standard deviation in log.
        unit: unit of the value (for the report).
    """

    name: str
    keys: tuple[str, ...]
    kind: str
    init: float
    lo: float
    hi: float
    prior_median: float | None = None
    prior_log_sd: float = 1.0
    unit: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"{self.name}.kind: must be one of {KINDS}, got {self.kind!r}")
        if not self.keys:
            raise ConfigError(f"{self.name}.keys: needs at least one study key")
        for k in self.keys:
            if k not in LEAVES:
                raise ConfigError(f"{self.name}.keys: {k!r} is no calibratable study key; "
                                  f"known: {', '.join(sorted(LEAVES))}")
        if not (0.0 < self.lo < self.init < self.hi and math.isfinite(self.hi)):
            raise ConfigError(f"{self.name}: need 0 < lo < init < hi (finite), got lo="
                              f"{self.lo}, init={self.init}, hi={self.hi}")
        if self.prior_median is not None and not self.prior_median > 0:
            raise ConfigError(f"{self.name}.prior.median: must be > 0")
        if not self.prior_log_sd > 0:
            raise ConfigError(f"{self.name}.prior.log_sd: must be > 0")


@dataclasses.dataclass(frozen=True)
class Space:
    """The bounded parametrisation of a tuple of `CalibParam` (hashable)."""

    params: tuple[CalibParam, ...]

    def __post_init__(self):
        names = [p.name for p in self.params]
        keys = [k for p in self.params for k in p.keys]
        if len(set(names)) != len(names):
            raise ConfigError(f"params: repeated names {names}")
        if len(set(keys)) != len(keys):
            raise ConfigError("params: a study key is set by two parameters")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def _logs(self, dtype):
        lo = jnp.asarray([math.log(p.lo) for p in self.params], dtype)
        hi = jnp.asarray([math.log(p.hi) for p in self.params], dtype)
        return lo, hi

    def values(self, u: jax.Array) -> jax.Array:
        """(P,) parameter values of the unconstrained point u (differentiable)."""
        lo, hi = self._logs(u.dtype)
        # Rounding of exp(log(hi)) may land an ulp outside: the clip keeps the promise.
        return jnp.clip(jnp.exp(lo + (hi - lo) * jax.nn.sigmoid(u)), jnp.exp(lo), jnp.exp(hi))

    def u_of(self, values: Sequence[float]) -> np.ndarray:
        """The unconstrained point of `values` (each strictly inside its bounds)."""
        out = []
        for p, v in zip(self.params, values, strict=True):
            f = (math.log(v) - math.log(p.lo)) / (math.log(p.hi) - math.log(p.lo))
            f = min(max(f, 1e-6), 1.0 - 1e-6)
            out.append(math.log(f) - math.log1p(-f))
        return np.asarray(out, np.float32)

    def init(self) -> np.ndarray:
        return self.u_of([p.init for p in self.params])

    def apply(self, values: jax.Array, sc: Scenario) -> Scenario:
        """The scenarios with every parameter's leaves set (or scaled) by its value."""
        for i, p in enumerate(self.params):
            for k in p.keys:
                sc = _apply(sc, k, p.kind, values[i])
        return sc

    def prior(self, values: jax.Array) -> jax.Array:
        terms = [((jnp.log(values[i]) - math.log(p.prior_median)) / p.prior_log_sd) ** 2
                 for i, p in enumerate(self.params) if p.prior_median is not None]
        return sum(terms) if terms else jnp.zeros((), values.dtype)


# --- Targets -------------------------------------------------------------------------------


class Targets(NamedTuple):
    """What the flights say, as arrays (host NumPy; static for one fit).

    Attributes:
        var_idx: (T, 2) (window, axis) indices of the variance targets.
        log_var: (T,) log of the flights' variances there [log m^2].
        off_idx: (K, 2) (window, axis) indices of the mean-offset entries.
        off_axis: (K,) axis of each offset entry.
        off_sq: (3,) per axis, the mean of the flights' squared offsets [m^2] (NaN: none).
    """

    var_idx: np.ndarray
    log_var: np.ndarray
    off_idx: np.ndarray
    off_axis: np.ndarray
    off_sq: np.ndarray


def flight_targets(ft: FlightTests, controllers: Sequence[str],
                   tables: Sequence[str] | None = None,
                   until: float = math.inf) -> Targets:
    """The usable constant-reference entries of `controllers` (in `tables`, if given) of
    the windows that start before `until` [s] (a shorter flight fits the windows it flies;
    one that ends inside a window fits the part it flies).

    Several controllers pool their offsets per axis and list their variances side by side;
    the calibration fits one controller (its own rollouts), so pass one.
    """
    vi, lv, oi, oa = [], [], [], []
    off_by_axis: dict[int, list[float]] = {0: [], 1: [], 2: []}
    for c in controllers:
        for a, ax in enumerate(AXES):
            tab = ft.table[ft.mask(controller=c, axis=ax)]
            onset = FAULT_ONSET.get(tab[0]) if len(tab) else None
            for w in constant_windows(ax, fault_onset=onset):
                k = WINDOW_NAMES.index(w)
                if WINDOWS[k][0] >= until:
                    continue
                m = ft.mask(controller=c, axis=ax, window=w)
                if tables is not None:
                    m &= ft.mask(table=tuple(tables))
                if not m.any():
                    continue
                var = ft.get(c, ax, w, "variance")
                if np.isfinite(var):
                    vi.append((k, a))
                    lv.append(math.log(var))
                off = ft.offset(c, ax, w)
                if np.isfinite(off):
                    oi.append((k, a))
                    oa.append(a)
                    off_by_axis[a].append(off * off)
    if not vi:
        raise ConfigError(f"no usable constant-reference entries for {list(controllers)}")
    off_sq = np.array([np.mean(off_by_axis[a]) if off_by_axis[a] else np.nan
                       for a in range(3)])
    return Targets(np.asarray(vi, np.int32).reshape(-1, 2), np.asarray(lv, np.float64),
                   np.asarray(oi, np.int32).reshape(-1, 2), np.asarray(oa, np.int32), off_sq)


def measured_stats(out: Mapping[str, jax.Array], sc: Scenario, ref_mean) -> tuple:
    """Per-rollout window variance and mean offset (B, 6, 3) as the sensors saw them.

    ``var = win_var + sigma_pos^2``, ``off = win_mean + bias_pos - ref_mean`` (module
    docstring).
    """
    sig = sc.noise.sigma[:, POS_CHANNELS]
    bias = sc.noise.bias[:, POS_CHANNELS]
    var = out["win_var"] + (sig * sig)[:, None, :]
    off = out["win_mean"] + bias[:, None, :] - ref_mean[None]
    return var, off


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the loss terms (module docstring)."""

    variance: float = 1.0
    offset: float = 0.25
    prior: float = 0.02

    def __post_init__(self):
        for f in ("variance", "offset", "prior"):
            if not getattr(self, f) >= 0:
                raise ConfigError(f"weights.{f}: must be >= 0, got {getattr(self, f)}")
        if self.variance == 0 and self.offset == 0:
            raise ConfigError("weights: variance and offset cannot both be 0")


def make_loss(cfg: SimConfig, controller: str, space: Space, targets: Targets,
              weights: Weights) -> Callable:
    """``loss(u, gains, nominal, scenarios, log_var, off_sq) -> (L, aux)`` (differentiable
    in u).

    `scenarios` are the calibration's unit-sampled batch (module docstring); `log_var` and
    `off_sq` the flights' values (`Targets`; arguments, so that one compiled loss serves
    any tables of the same layout). `targets` gives the layout: which (window, axis)
    entries, and which axes have offsets. Crashed rollouts are left out of the batch
    averages (a crash freezes the vehicle; its window statistics say nothing about the
    world).
    """
    rollout = make_rollout(cfg, controller)
    ref_np, _ = reference_rows(cfg)
    vi = np.asarray(targets.var_idx)
    oi = np.asarray(targets.off_idx)
    axes_off = np.flatnonzero(np.isfinite(targets.off_sq))

    def loss(u, gains, nominal, scenarios, log_var, off_sq):
        dtype = scenarios.init.dtype
        theta = space.values(u)
        sc = space.apply(theta, scenarios)
        out = rollout(gains, nominal, sc)
        var, off = measured_stats(out, sc, jnp.asarray(np.nan_to_num(ref_np), dtype))
        ok = (~out["crashed"]).astype(dtype)
        n_ok = jnp.maximum(jnp.sum(ok), 1.0)
        # Variance: mean over the batch of log v at each target (median-like).
        v_t = var[:, vi[:, 0], vi[:, 1]]  # (B, T)
        logv = jnp.sum(ok[:, None] * jnp.log(jnp.maximum(v_t, 1e-12)), axis=0) / n_ok
        r_var = logv - log_var.astype(dtype)
        l_var = jnp.mean(r_var * r_var)
        # Offsets: per axis, second moment over the batch and the axis' windows.
        l_off = jnp.zeros((), dtype)
        r_off = jnp.zeros((3,), dtype)
        if len(oi) and len(axes_off):
            o_t = off[:, oi[:, 0], oi[:, 1]]  # (B, K)
            eps2 = OFFSET_EPS**2
            terms = []
            for a in axes_off:
                cols = np.flatnonzero(targets.off_axis == a)
                m2 = jnp.sum(ok[:, None] * o_t[:, cols] ** 2) / (n_ok * len(cols))
                r = jnp.log(m2 + eps2) - jnp.log(off_sq[a].astype(dtype) + eps2)
                terms.append(r * r)
                r_off = r_off.at[a].set(r)
            l_off = sum(terms) / len(terms)
        prior = space.prior(theta)
        total = weights.variance * l_var + weights.offset * l_off + weights.prior * prior
        aux = {"var_loss": l_var, "off_loss": l_off, "prior": prior, "theta": theta,
               "log_ratio": r_var, "off_log_ratio": r_off,
               "crash": 1.0 - n_ok / scenarios.init.shape[0]}
        return total, aux

    return loss


def target_args(targets: Targets, dtype=jnp.float32) -> tuple[jax.Array, jax.Array]:
    """The traced arguments ``(log_var, off_sq)`` of the loss."""
    return (jnp.asarray(targets.log_var, dtype),
            jnp.asarray(np.nan_to_num(targets.off_sq, nan=1.0), dtype))


# --- The fit -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Optimiser settings.

    Attributes:
        steps: gradient steps.
        lr: peak Adam step in u.
        warmup: linear warm-up steps, then cosine decay to ``lr * final_lr``.
        final_lr: fraction of `lr` left at the end.
        clip: global-norm clip of the gradient.
        average: the result is the mean of u over this last fraction of the steps.
        checkpoint_every: write the checkpoint every this many steps (0: only at the end).
    """

    steps: int = 60
    lr: float = 0.1
    warmup: int = 3
    final_lr: float = 0.1
    clip: float = 1.0
    average: float = 0.25
    checkpoint_every: int = 5

    def __post_init__(self):
        if self.steps < 1 or self.warmup < 0 or self.checkpoint_every < 0:
            raise ConfigError("steps >= 1, warmup >= 0, checkpoint_every >= 0")
        if not (self.lr > 0 and self.clip > 0 and 0 < self.final_lr <= 1):
            raise ConfigError("lr, clip > 0 and 0 < final_lr <= 1")
        if not 0 < self.average <= 1:
            raise ConfigError(f"average: must be in (0, 1], got {self.average}")

    def optimizer(self) -> optax.GradientTransformation:
        decay = max(1, self.steps - self.warmup)
        lr = optax.warmup_cosine_decay_schedule(
            0.0 if self.warmup else self.lr, self.lr, self.warmup, self.warmup + decay,
            self.lr * self.final_lr)
        return optax.chain(optax.clip_by_global_norm(self.clip), optax.adam(lr))

    def n_average(self) -> int:
        return max(1, int(math.ceil(self.average * self.steps)))


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """One calibration: the fitted controller, its gains, the targets and the scenarios.

    Attributes:
        controller: registry name of the controller the flights are fitted with.
        gains: its gains (the thesis does not state the flown ones: the defaults, unless
            the config names a file).
        nominal: the controller's model parameters.
        sim: the rollout config (cut to the fitted windows' end).
        space: the fitted parameters.
        targets: the flight's entries.
        weights: loss weights.
        sampler: ``sampler(start, n)`` -> the unit-sampled scenarios of those rollouts.
        batch: rollouts per step.
    """

    controller: str
    gains: Any
    nominal: Params
    sim: SimConfig
    space: Space
    targets: Targets
    weights: Weights
    sampler: Callable[[int, int], Scenario]
    batch: int = 8


class State(NamedTuple):
    """Everything a resumed run needs (host values)."""

    step: int  # next step
    u: np.ndarray
    opt_state: Any
    u_sum: np.ndarray  # sum of u over the averaged steps so far
    n_sum: int
    history: list[dict[str, Any]]
    wall: float


def _layout(t: Targets) -> tuple:
    return (np.asarray(t.var_idx).tobytes(), np.asarray(t.off_idx).tobytes(),
            np.asarray(t.off_axis).tobytes(), tuple(np.isfinite(t.off_sq).tolist()))


_STEPS: dict[Any, Any] = {}


def train_step(problem: Problem, sched: Schedule):
    """The jitted ``step(u, opt_state, gains, nominal, scenarios, log_var, off_sq)
    -> (u, opt_state, loss, grad, finite, aux)`` (loss and grad at the incoming u).

    Compiled once per (controller, space, rollout config, target layout, weights,
    schedule): problems that differ only in the tables' values share it.
    """
    key = (problem.controller, problem.space, problem.sim, _layout(problem.targets),
           problem.weights, sched)
    if key not in _STEPS:
        loss = make_loss(problem.sim, problem.controller, problem.space, problem.targets,
                         problem.weights)
        opt = sched.optimizer()

        @jax.jit
        def step(u, opt_state, gains, nominal, scenarios, log_var, off_sq):
            (L, aux), g = jax.value_and_grad(loss, has_aux=True)(
                u, gains, nominal, scenarios, log_var, off_sq)
            gnorm = jnp.sqrt(jnp.sum(g * g))
            finite = jnp.isfinite(L) & jnp.isfinite(gnorm)
            upd, new_state = opt.update(jnp.where(finite, g, 0.0), opt_state, u)
            new_u = jnp.where(finite, optax.apply_updates(u, upd), u)
            new_state = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new_state,
                                     opt_state)
            return new_u, new_state, L, g, finite, aux

        if len(_STEPS) >= 16:
            _STEPS.clear()
        _STEPS[key] = step
    return _STEPS[key]


def init_state(problem: Problem, sched: Schedule, u0: np.ndarray | None = None) -> State:
    u = jnp.asarray(problem.space.init() if u0 is None else u0, jnp.float32)
    opt_state = sched.optimizer().init(u)
    return State(0, np.asarray(u), jax.device_get(opt_state), np.zeros_like(np.asarray(u)),
                 0, [], 0.0)


def run(problem: Problem, sched: Schedule, state: State | None = None,
        stop: int | None = None, checkpoint: str | os.PathLike | None = None,
        meta: Mapping[str, Any] | None = None,
        callback: Callable[[dict[str, Any]], None] | None = None) -> State:
    """Run (or continue) the calibration; `stop` interrupts before that step on purpose.

    A step whose loss or gradient is not finite leaves u and the optimiser unchanged and is
    flagged in the history.
    """
    state = init_state(problem, sched) if state is None else state
    stop = sched.steps if stop is None else min(stop, sched.steps)
    step_fn = train_step(problem, sched)
    u, opt_state = jnp.asarray(state.u), state.opt_state
    u_sum, n_sum, history = np.array(state.u_sum), state.n_sum, list(state.history)
    wall0, t0 = state.wall, time.perf_counter()
    first_avg = sched.steps - sched.n_average()
    targs = target_args(problem.targets)
    k = state.step

    def snapshot(next_step):
        return State(next_step, np.asarray(u), jax.device_get(opt_state), u_sum.copy(), n_sum,
                     list(history), wall0 + time.perf_counter() - t0)

    while k < stop:
        batch = problem.sampler(k * problem.batch, problem.batch)
        u, opt_state, L, g, finite, aux = step_fn(u, opt_state, problem.gains,
                                                  problem.nominal, batch, *targs)
        gnorm = float(np.linalg.norm(np.asarray(g, np.float64)))
        if k >= first_avg:
            u_sum = u_sum + np.asarray(u, np.float64)
            n_sum += 1
        row = {"step": k, "rollouts": (k + 1) * problem.batch, "loss": float(L),
               "var_loss": float(aux["var_loss"]), "off_loss": float(aux["off_loss"]),
               "prior": float(aux["prior"]), "grad_norm": float(gnorm),
               "finite": bool(finite), "crash": float(aux["crash"])}
        theta_next = np.asarray(problem.space.values(u))
        for name, v in zip(problem.space.names, theta_next, strict=True):
            row[name] = float(v)
        lr = np.asarray(aux["log_ratio"])
        for j, (w, a) in enumerate(np.asarray(problem.targets.var_idx)):
            row[f"lr_{WINDOW_NAMES[w]}_{AXES[a]}"] = float(lr[j])
        row["wall"] = wall0 + time.perf_counter() - t0
        history.append(row)
        if callback is not None:
            callback(row)
        k += 1
        if checkpoint is not None and sched.checkpoint_every and k % sched.checkpoint_every == 0:
            save_checkpoint(checkpoint, snapshot(k), meta)
    final = snapshot(k)
    if checkpoint is not None:
        save_checkpoint(checkpoint, final, meta)
    return final


def result(problem: Problem, state: State, sched: Schedule | None = None
           ) -> dict[str, float]:
    """The fitted values: the mean of u over the averaged steps of a finished run.

    A run stopped before its averaged steps (`sched` given and ``state.step`` short of
    ``sched.steps``) averages instead over the last ``ceil(average * step)`` steps it took:
    the geometric mean of their parameter values (the history's, after each step).
    """
    if sched is not None and state.step < sched.steps and state.history:
        n = max(1, int(math.ceil(sched.average * state.step)))
        rows = state.history[-n:]
        return {name: float(np.exp(np.mean([math.log(r[name]) for r in rows])))
                for name in problem.space.names}
    u = state.u_sum / state.n_sum if state.n_sum else state.u
    vals = np.asarray(problem.space.values(jnp.asarray(u, jnp.float32)), np.float64)
    return dict(zip(problem.space.names, vals.tolist(), strict=True))


def save_checkpoint(path: str | os.PathLike, state: State,
                    meta: Mapping[str, Any] | None = None) -> None:
    """Write `state` atomically (a killed run leaves the previous checkpoint)."""
    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        pickle.dump({"state": state._asdict(), "meta": dict(meta or {})}, f)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> tuple[State, dict[str, Any]]:
    with open(path, "rb") as f:
        payload = pickle.load(f)
    return State(**payload["state"]), payload["meta"]


# --- Flying a world for the report --------------------------------------------------------


def fly_stats(cfg: SimConfig, controller: str, gains, nominal: Params, scenarios: Scenario,
              chunk: int = 100) -> dict[str, np.ndarray]:
    """As-measured window variance and offset (n, 6, 3), and crashes (n,), of a batch.

    Flown in chunks of `chunk` rollouts (memory); true laws, no gradient.
    """
    rollout = make_rollout(cfg, controller)
    ref_np, _ = reference_rows(cfg)
    n = scenarios.init.shape[0]
    vs, os_, cr = [], [], []
    for s in range(0, n, chunk):
        sc = jax.tree.map(lambda v, s=s: v[s:s + chunk], scenarios)
        out = rollout(gains, nominal, sc)
        var, off = measured_stats(out, sc, jnp.asarray(ref_np, sc.init.dtype))
        vs.append(np.asarray(var, np.float64))
        os_.append(np.asarray(off, np.float64))
        cr.append(np.asarray(out["crashed"]))
    return {"var": np.concatenate(vs), "off": np.concatenate(os_),
            "crashed": np.concatenate(cr)}
