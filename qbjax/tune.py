"""Gain tuning by differentiating through the batched rollout, and gradient-free baselines.

The tuner minimises a robust tracking cost over batches of sampled scenarios:

    per rollout   c = rmse + w_effort * (effort / effort_hover - 1)
                      + w_env * s * softplus((max_err - envelope) / s)
                      + w_crash * (1 - flight_time / duration)
                      + w_rate * rate_rms
    over a batch  L = mean(c)            or   CVaR_alpha(c) = mean of the worst ceil(alpha n)

`rmse`, `effort`, `max_err`, `flight_time` and `rate_rms` (the RMS pitch and roll rate) are
the rollout's own metrics, so the cost is a function of the accumulators of one `lax.scan` and
`jax.grad` reaches the gains through the whole flight. The crash term is piecewise constant in
the gains (it carries no gradient, but it makes the reported loss honest); the envelope term is
the smooth surrogate that pushes the gradient away from fly-aways. Attitude divergence (a tilt
crash) can come with a small position error and so without warning in the gradient; the rate
term is its smooth precursor: an attitude loop close to losing stability on a slow-rotor plant
rings in a pitch or roll oscillation for seconds to tens of seconds before the crash
(`results/tuning/README.md`), which raises `rate_rms` while the flight still flies and has a
gradient. The backward pass through a flight near a crash explodes; hence the safeguards of
`run`: a step with a non-finite or an exploding gradient is skipped, and a validation far
above the best returns the run to the best gains with half the learning rate (`Schedule`).

Gains are parametrised in an unconstrained space `z` (`GainSpace`): every tuned entry is
``g = lo * (hi / lo) ** sigmoid(z + z0)``, positive and inside ``[lo, hi]`` for every `z`,
with ``z = 0`` at the hand-chosen default. Entries whose default is not positive (e.g. a
``delta <= 0`` that selects sign switching) and integer leaves are held fixed.

Sign and saturation inside the controllers are replaced by tanh only while tuning
(`SimConfig.smooth`, set per stage by the schedule `smooth`); validation, best-gain selection
and every reported number use the true control laws (``smooth = 0``) on the full flight. The
width factor w of `qbjax.core.controllers.base.switch` turns sign(s) into tanh(s / (0.01 w)) and a
boundary layer sat(s / delta) into tanh(s / (delta w)). For a sign law, decreasing widths
anneal towards the true law. A boundary layer is already Lipschitz, and shrinking w would
move its surrogate towards sign, away from it; so the default schedule flies tanh(s / delta)
(w = 1) for the first half of the steps and the exact law (w = 0, whose gradient exists
almost everywhere) for the second.

Everything here is host-side orchestration of jitted JAX functions and NumPy; the history is a
list of plain dicts (`qbjax.tune_io` turns it into a dataframe).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import pickle
import sys
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from qbjax.core.controllers import get_controller
from qbjax.core.params import Params, hover_force
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import Scenario
from qbjax.errors import ConfigError

Sampler = Callable[[int, int], Scenario]
"""``sampler(start, n) -> Scenario``: the batch of training rollouts ``start .. start + n - 1``
of a counter-based stream (a pure function of its arguments, e.g. a study's sampler)."""


# --- Gain parametrisation ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class GainSpace:
    """Bounded, positive parametrisation of a controller's gains pytree.

    Attributes:
        default: the hand-chosen gains (the point ``z = 0``).
        lo: lower bounds, same tree as `default` (NumPy float64 leaves).
        hi: upper bounds, same tree.
        free: boolean masks, same tree: which entries are tuned.
        z0: offsets so that ``z = 0`` maps to `default`.
    """

    default: Any
    lo: Any
    hi: Any
    free: Any
    z0: Any

    def zeros(self, dtype=jnp.float32) -> Any:
        """The unconstrained point of the defaults (a tree of zeros)."""
        return jax.tree.map(lambda d: jnp.zeros(np.shape(d), dtype), self.default)

    def gains(self, z: Any) -> Any:
        """Gains of the unconstrained point `z` (differentiable, jit-safe)."""

        def one(zi, d, lo, hi, free, z0):
            if not np.any(free):  # fixed leaf (integers included): the default, as it is
                return jnp.asarray(d)
            dtype = zi.dtype
            llo, lhi = np.log(lo), np.log(hi)
            u = jax.nn.sigmoid(zi + jnp.asarray(z0, dtype))
            g = jnp.exp(jnp.asarray(llo, dtype) + jnp.asarray(lhi - llo, dtype) * u)
            # Rounding of exp(log(hi)) may land one ulp outside: clip keeps the promise.
            g = jnp.clip(g, jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))
            return jnp.where(free, g, jnp.asarray(d, dtype))

        return jax.tree.map(one, z, self.default, self.lo, self.hi, self.free, self.z0)

    def z_of(self, gains: Any, dtype=jnp.float32) -> Any:
        """The unconstrained point of `gains` (entries clipped just inside the bounds)."""

        def one(g, lo, hi, free, z0):
            g = np.asarray(g, np.float64)
            llo, lhi = np.log(lo), np.log(hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                u = (np.log(np.clip(g, lo, hi)) - llo) / np.where(free, lhi - llo, 1.0)
            u = np.clip(u, 1e-6, 1.0 - 1e-6)
            z = np.log(u) - np.log1p(-u) - z0
            return jnp.asarray(np.where(free, z, 0.0), dtype)

        return jax.tree.map(one, gains, self.lo, self.hi, self.free, self.z0)

    def n_free(self) -> int:
        return int(sum(np.sum(f) for f in jax.tree.leaves(self.free)))

    def flatten(self, z: Any) -> np.ndarray:
        """The free entries of `z` as one vector (for the gradient-free baseline)."""
        return np.concatenate([np.asarray(zi).ravel()[np.asarray(f).ravel()]
                               for zi, f in zip(jax.tree.leaves(z), jax.tree.leaves(self.free),
                                                strict=True)])

    def unflatten(self, v: np.ndarray, dtype=jnp.float32) -> Any:
        """Inverse of `flatten` (fixed entries are zero)."""
        leaves, treedef = jax.tree.flatten(self.free)
        out, i = [], 0
        for f in leaves:
            f = np.asarray(f)
            z = np.zeros(f.size)
            k = int(f.sum())
            z[f.ravel()] = v[i:i + k]
            i += k
            out.append(jnp.asarray(z.reshape(f.shape), dtype))
        return jax.tree.unflatten(treedef, out)


NOT_TUNED: dict[str, tuple[str, ...]] = {
    # The fault detector's thresholds act through discrete events (a flag raised after a
    # persistence count): their gradient is zero almost everywhere, so they stay as designed.
    "aftc": ("fdd", "k_max"),
    "aftc_oracle": ("fdd", "k_max"),
    # The weight of the desired angles' derivatives chooses the law (1: as derived, 0: left
    # out), it is not a loop gain: a tuned 0.3 or 4 would mean no law of the design.
    "flc_att": ("att_ff",),
}
"""Gain fields held fixed by default, per controller (`make_space` ``fields`` overrides)."""


def _path_name(path) -> str:
    parts = []
    for p in path:
        for attr in ("name", "key", "idx"):
            if hasattr(p, attr):
                parts.append(str(getattr(p, attr)))
                break
    return ".".join(parts)


def gain_names(gains) -> list[str]:
    """Dotted names of the leaves of a gains pytree (``"lam"``, ``"reconf.ks"``, ...)."""
    return [_path_name(p) for p, _ in jax.tree_util.tree_flatten_with_path(gains)[0]]


def make_space(controller: str, default: Any = None, ratio: float = 10.0,
               fields: Mapping[str, Mapping[str, Any]] | None = None) -> GainSpace:
    """The tuning space of `controller`'s gains around `default`.

    Args:
        controller: registered controller name.
        default: the gains at ``z = 0``; the controller's own defaults if None.
        ratio: default bounds ``[d / ratio, d * ratio]`` for every positive entry d.
        fields: overrides per gains field, by dotted name (a nested gains tree's
            ``"reconf.ks"``, or ``"reconf"`` for its whole subtree; the longest matching
            name wins): ``{"ratio": r}``, ``{"lo": x, "hi": y}`` (scalars or per-entry
            lists, absolute units), or ``{"fixed": true}``. `NOT_TUNED` adds its fields as
            fixed unless they are named here.

    Raises:
        ConfigError: unknown field, bounds not strictly around the default, ratio <= 1.
    """
    ctrl = get_controller(controller)
    default = ctrl.default_gains() if default is None else default
    fields = {k: dict(v) for k, v in (fields or {}).items()}
    for name in NOT_TUNED.get(controller, ()):
        fields.setdefault(name, {"fixed": True})
    flat, treedef = jax.tree_util.tree_flatten_with_path(default)
    names = [_path_name(p) for p, _ in flat]
    prefixes = {".".join(n.split(".")[:i]) for n in names for i in range(1, n.count(".") + 2)}
    for name in fields:
        if name not in prefixes:
            raise ConfigError(f"bounds.fields: {controller} has no gain {name!r}; "
                              f"known: {', '.join(names)}")
    if not ratio > 1.0:
        raise ConfigError(f"bounds.ratio: must be > 1, got {ratio}")
    lo_l, hi_l, free_l, z0_l, d_l = [], [], [], [], []
    for name, (_, leaf) in zip(names, flat, strict=True):
        d = np.asarray(leaf)
        match = [k for k in fields if name == k or name.startswith(k + ".")]
        spec = fields[max(match, key=len)] if match else {}
        unknown = set(spec) - {"ratio", "lo", "hi", "fixed"}
        if unknown:
            raise ConfigError(f"bounds.fields.{name}: unknown keys {sorted(unknown)}")
        d64 = d.astype(np.float64)
        if not np.issubdtype(d.dtype, np.floating) or spec.get("fixed", False):
            free = np.zeros(d.shape, bool)
        else:
            free = d64 > 0.0
        r = float(spec.get("ratio", ratio))
        if not r > 1.0:
            raise ConfigError(f"bounds.fields.{name}.ratio: must be > 1, got {r}")
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = np.broadcast_to(np.asarray(spec.get("lo", d64 / r), np.float64), d.shape).copy()
            hi = np.broadcast_to(np.asarray(spec.get("hi", d64 * r), np.float64), d.shape).copy()
        if np.any(free & ~((0.0 < lo) & (lo < d64) & (d64 < hi))):
            raise ConfigError(f"bounds.fields.{name}: need 0 < lo < default < hi, got "
                              f"lo={lo.tolist()} default={d64.tolist()} hi={hi.tolist()}")
        lo = np.where(free, lo, 1.0)
        hi = np.where(free, hi, 2.0)
        dd = np.where(free, d64, 1.5)
        u0 = (np.log(dd) - np.log(lo)) / (np.log(hi) - np.log(lo))
        lo_l.append(lo)
        hi_l.append(hi)
        free_l.append(free)
        d_l.append(d)
        z0_l.append(np.where(free, np.log(u0) - np.log1p(-u0), 0.0))
    mk = functools.partial(jax.tree_util.tree_unflatten, treedef)
    return GainSpace(default=mk(d_l), lo=mk(lo_l), hi=mk(hi_l), free=mk(free_l), z0=mk(z0_l))


# --- Objective ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights of the robust tracking cost (module docstring).

    Attributes:
        effort_weight: weight of the relative effort ``effort / effort_hover - 1`` [m].
        envelope: position error beyond which the envelope penalty grows [m].
        envelope_scale: softness s of that penalty [m].
        envelope_weight: its weight (dimensionless: metres of penalty per metre beyond).
        crash_weight: cost of a crash at t = 0, scaled by the fraction of flight lost [m].
        rate_weight: weight of the RMS pitch and roll rate [m per rad/s] (0: left out).
        aggregate: "mean" or "cvar".
        alpha: the worst fraction averaged by "cvar".
    """

    effort_weight: float = 0.02
    envelope: float = 0.3
    envelope_scale: float = 0.05
    envelope_weight: float = 1.0
    crash_weight: float = 1.0
    rate_weight: float = 0.0
    aggregate: str = "mean"
    alpha: float = 0.2

    def __post_init__(self):
        if self.aggregate not in ("mean", "cvar"):
            raise ConfigError(f"objective.aggregate: must be mean or cvar, "
                              f"got {self.aggregate!r}")
        if not 0.0 < self.alpha <= 1.0:
            raise ConfigError(f"objective.alpha: must be in (0, 1], got {self.alpha}")
        for f in ("effort_weight", "envelope_weight", "crash_weight", "rate_weight"):
            if getattr(self, f) < 0:
                raise ConfigError(f"objective.{f}: must be >= 0, got {getattr(self, f)}")
        if not (self.envelope > 0 and self.envelope_scale > 0):
            raise ConfigError("objective.envelope and envelope_scale: must be > 0")


def rollout_cost(out: Mapping[str, jax.Array], nominal: Params, duration: float,
                 obj: Objective) -> jax.Array:
    """Per-rollout cost (batch,) from the rollout's metrics (module docstring)."""
    hover = 4.0 * hover_force(nominal) ** 2
    s = obj.envelope_scale
    env = s * jax.nn.softplus((out["max_err"] - obj.envelope) / s)
    lost = 1.0 - out["flight_time"] / duration
    cost = (out["rmse"] + obj.effort_weight * (out["effort"] / hover - 1.0)
            + obj.envelope_weight * env + obj.crash_weight * lost)
    if obj.rate_weight:  # without it the cost is the one tuned before the term existed
        cost = cost + obj.rate_weight * out["rate_rms"]
    return cost


def aggregate(costs: jax.Array, obj: Objective) -> jax.Array:
    """Mean or CVaR_alpha (mean of the worst ceil(alpha n)) of per-rollout costs."""
    if obj.aggregate == "mean":
        return jnp.mean(costs)
    k = max(1, math.ceil(obj.alpha * costs.shape[0]))
    return jnp.mean(jax.lax.top_k(costs, k)[0])


def make_loss(cfg: SimConfig, controller: str, space: GainSpace, obj: Objective):
    """``loss(z, nominal, scenarios) -> (L, aux)`` under `cfg` (differentiable in z).

    `aux` holds the per-rollout costs and the batch means of rmse, effort, max_err, max_tilt,
    rate_rms and the crash rate (for the history).
    """
    rollout = make_rollout(cfg, controller)
    duration = cfg.square.duration

    def loss(z, nominal, scenarios):
        out = rollout(space.gains(z), nominal, scenarios)
        costs = rollout_cost(out, nominal, duration, obj)
        aux = {
            "costs": costs,
            "rmse": jnp.mean(out["rmse"]),
            "effort": jnp.mean(out["effort"]),
            "max_err": jnp.mean(out["max_err"]),
            "max_tilt": jnp.mean(out["max_tilt"]),
            "rate_rms": jnp.mean(out["rate_rms"]),
            "crash": jnp.mean(out["crashed"].astype(costs.dtype)),
        }
        return aggregate(costs, obj), aux

    return loss


# --- Problem and optimiser ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """One tuning problem: what is tuned, against what, and how it is evaluated.

    Attributes:
        controller: registered controller name.
        space: the gain parametrisation.
        objective: the cost.
        sim: the tuning rollout's config (its `smooth` is overridden by the schedule; its
            duration may be shorter than the full flight).
        eval_sim: the validation / reporting config: full flight, ``smooth = 0``.
        nominal: the controllers' model parameters.
        sampler: fresh training batches: step k flies ``sampler(k * batch, batch)``.
        validation: the fixed held-out batch evaluated every `val_every` steps.
        batch: training scenarios per step.
    """

    controller: str
    space: GainSpace
    objective: Objective
    sim: SimConfig
    eval_sim: SimConfig
    nominal: Params
    sampler: Sampler
    validation: Scenario
    batch: int = 24


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Optimiser and annealing settings.

    Attributes:
        steps: gradient steps.
        lr: peak Adam learning rate (in the unconstrained z space).
        warmup: linear warm-up steps to `lr`, then cosine decay to `lr * final_lr`.
        final_lr: fraction of `lr` left at the last step.
        clip: global-norm clip of the gradient (an absolute guard; see `explode`).
        explode: a step whose gradient norm exceeds this many times the median of the last
            `explode_window` finite norms is skipped and reported, like a non-finite one
            (0: never). Long flights near the crash envelope give occasional gradients
            1e2..1e17 times the usual (the backward pass through a marginally stable,
            saturated flight grows exponentially); clipped to `clip` they would still be
            orders above the usual and kick Adam's moments. The median counts skipped
            norms too, so that a lasting change of the gradient's scale (a steeper region)
            is accepted after half a window rather than skipped for ever.
        explode_window: finite norms the median is taken over (it applies from the third
            on).
        rollback: when a validated loss exceeds ``(1 + rollback)`` times the best so far,
            the run returns to the best validated gains (and their optimiser state) and
            halves its learning rate (0: never). Adam moves every gain by about the
            learning rate per step whatever its gradient, and a few steps can carry a
            loop past the stability limit of plants the recent batches did not contain;
            their crashes and exploding gradients then leave nothing to descend.
        smooth: ``((fraction of steps, tanh width), ...)``; from each fraction on, the tuning
            rollouts use that width (a few levels: every width compiles its own gradient).
        val_every: validate (true law, full flight) every this many steps, and at the end.
        checkpoint_every: write the checkpoint every this many steps (0: only at the end).
    """

    steps: int = 60
    lr: float = 0.08
    warmup: int = 5
    final_lr: float = 0.1
    clip: float = 1.0
    explode: float = 100.0
    explode_window: int = 10
    rollback: float = 0.5
    smooth: tuple[tuple[float, float], ...] = ((0.0, 1.0), (0.5, 0.0))
    val_every: int = 5
    checkpoint_every: int = 5

    def __post_init__(self):
        if self.steps < 1 or self.val_every < 1 or self.warmup < 0 or self.checkpoint_every < 0:
            raise ConfigError("steps, val_every >= 1 and warmup, checkpoint_every >= 0")
        if not (self.lr > 0 and self.clip > 0 and 0 < self.final_lr <= 1):
            raise ConfigError("lr, clip > 0 and 0 < final_lr <= 1")
        if not (self.explode == 0 or self.explode > 1) or self.explode_window < 1:
            raise ConfigError("explode: 0 or > 1; explode_window >= 1")
        if self.rollback < 0:
            raise ConfigError("rollback: must be >= 0")
        fr = [f for f, _ in self.smooth]
        if not self.smooth or fr[0] != 0.0 or fr != sorted(fr) or any(w < 0 for _, w in
                                                                      self.smooth):
            raise ConfigError("smooth: ((0, w0), (f1, w1), ...) with increasing fractions "
                              "starting at 0 and widths >= 0")

    def width(self, step: int) -> float:
        """tanh width of the tuning rollouts at `step`."""
        w = self.smooth[0][1]
        for f, wf in self.smooth:
            if step >= f * self.steps:
                w = wf
        return float(w)

    def max_norm(self, history: list[dict[str, Any]]) -> float:
        """Largest gradient norm the next step may take (`explode`), from the history."""
        if not self.explode:
            return math.inf
        norms = [r["grad_norm"] for r in history if r["step"] >= 0 and r["finite"]]
        recent = norms[-self.explode_window:]
        return self.explode * float(np.median(recent)) if len(recent) >= 3 else math.inf

    def optimizer(self) -> optax.GradientTransformation:
        decay = max(self.steps - self.warmup, 1)
        sched = optax.warmup_cosine_decay_schedule(
            init_value=self.lr * 0.1 if self.warmup else self.lr, peak_value=self.lr,
            warmup_steps=self.warmup, decay_steps=self.warmup + decay,
            end_value=self.lr * self.final_lr)
        return optax.chain(optax.clip_by_global_norm(self.clip), optax.adam(sched))


class TuneState(NamedTuple):
    """Everything a resumed run needs (all leaves host arrays or Python scalars)."""

    step: int  # next step to take
    z: Any
    opt_state: Any
    best_z: Any
    best_opt_state: Any
    best_val: float
    best_step: int
    rollouts: int  # training rollouts flown so far
    skipped: int  # steps skipped (non-finite or exploding gradient)
    lr_scale: float  # learning-rate factor (halved at every rollback)
    rollbacks: int
    history: list[dict[str, Any]]
    wall: float  # seconds spent so far
    # The training batches are counter-based (step k flies rollouts k*batch ..), so `step`
    # is the whole random state of a run.


def _tree_where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


@functools.lru_cache(maxsize=32)
def _train_step(controller: str, space: GainSpace, obj: Objective, sim: SimConfig,
                opt_key: tuple):
    # Keyed on what the step depends on (not the sampler, nor the schedule's other
    # settings): one compile per tanh width.
    loss_fn = make_loss(sim, controller, space, obj)
    opt = Schedule(**dict(opt_key)).optimizer()

    @jax.jit
    def step(z, opt_state, nominal, batch, max_norm, lr_scale):
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(z, nominal, batch)
        gnorm = optax.tree.norm(g)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        ok = finite & (gnorm <= max_norm)
        updates, new_state = opt.update(g, opt_state, z)
        new_z = optax.apply_updates(z, jax.tree.map(lambda u: lr_scale * u, updates))
        # A skipped step leaves the parameters and the optimiser moments untouched.
        return (_tree_where(ok, new_z, z), _tree_where(ok, new_state, opt_state),
                loss, gnorm, finite, ok, aux)

    return step


_OPT_FIELDS = ("steps", "lr", "warmup", "final_lr", "clip")


def train_step(problem: Problem, sched: Schedule, width: float):
    """The jitted ``step(z, opt_state, nominal, batch, max_norm, lr_scale)`` at tanh width
    `width` (`lr_scale` multiplies the optimiser's updates).

    Returns ``(z, opt_state, loss, grad_norm, finite, accepted, aux)``; a step is accepted
    when its loss and gradient are finite and the gradient norm is at most `max_norm`.
    """
    opt_key = tuple((f, getattr(sched, f)) for f in _OPT_FIELDS)
    return _train_step(problem.controller, problem.space, problem.objective,
                       problem.sim.replace(smooth=width), opt_key)


@functools.lru_cache(maxsize=32)
def _eval_fn(controller: str, space: GainSpace, obj: Objective, sim: SimConfig):
    return jax.jit(make_loss(sim, controller, space, obj))


def validate(problem: Problem, z) -> tuple[float, dict[str, float]]:
    """Held-out loss of `z` with the true control laws on the full flight."""
    fn = _eval_fn(problem.controller, problem.space, problem.objective, problem.eval_sim)
    loss, aux = fn(z, problem.nominal, problem.validation)
    return float(loss), {k: float(v) for k, v in aux.items() if k != "costs"}


def _val_row(step: int, rollouts: int, v: float, vaux: Mapping[str, float]) -> dict[str, Any]:
    """A history row of a validation alone (the starting point, before any step)."""
    nan = math.nan
    return {"step": step, "rollouts": rollouts, "smooth": nan, "loss": nan, "grad_norm": nan,
            "finite": True, "exploded": False, "max_norm": nan, "skipped": 0,
            "lr_scale": 1.0, "rollback": False, "rmse": nan,
            "effort": nan, "max_err": nan, "max_tilt": nan, "rate_rms": nan, "crash": nan,
            "val_loss": v,
            "val_rmse": vaux["rmse"], "val_crash": vaux["crash"]}


def init_state(problem: Problem, sched: Schedule, z=None) -> TuneState:
    """A fresh run from `z` (default: the hand-chosen gains), validated as step -1.

    The starting point is the first candidate for the best gains: a run that never improves
    on it returns it unchanged.
    """
    t0 = time.perf_counter()
    dtype = jnp.dtype(problem.sim.dtype)
    z = problem.space.zeros(dtype) if z is None else z
    opt_state = sched.optimizer().init(z)
    v, vaux = validate(problem, z)
    row = _val_row(-1, 0, v, vaux)
    row["best_val"] = v
    row["wall"] = time.perf_counter() - t0
    return TuneState(step=0, z=jax.device_get(z), opt_state=jax.device_get(opt_state),
                     best_z=jax.device_get(z), best_opt_state=jax.device_get(opt_state),
                     best_val=v, best_step=-1, rollouts=0, skipped=0, lr_scale=1.0,
                     rollbacks=0, history=[row], wall=row["wall"])


def run(problem: Problem, sched: Schedule, state: TuneState | None = None,
        stop: int | None = None, checkpoint: str | os.PathLike | None = None,
        meta: Mapping[str, Any] | None = None,
        callback: Callable[[dict[str, Any]], None] | None = None) -> TuneState:
    """Run (or continue) the gradient tuner.

    Step k flies the fresh batch ``sampler(k * batch, batch)`` with the tanh width of
    the schedule; every `val_every` steps and at the last step the current gains are
    validated with the true laws, and the best validated gains are kept. A step whose loss or
    gradient is not finite, or whose gradient norm explodes (`Schedule.explode`), is skipped
    (parameters and optimiser moments unchanged), flagged in its history row and counted. A
    validation far above the best (`Schedule.rollback`) returns the run to the best gains
    with half the learning rate.
    A run resumed from its checkpoint flies the same batches and writes the same
    history as an uninterrupted one.

    Args:
        problem: the tuning problem.
        sched: optimiser settings.
        state: where to continue from (`init_state` if None).
        stop: stop before this step (to interrupt on purpose); the schedule still spans
            `sched.steps`.
        checkpoint: file written every `checkpoint_every` steps and at the end.
        meta: stored with the checkpoint (e.g. the resolved config and its hash).
        callback: called with each history row.

    Returns:
        The final state; `best_z` holds the best validated gains.
    """
    state = init_state(problem, sched) if state is None else state
    stop = sched.steps if stop is None else min(stop, sched.steps)
    z, opt_state = state.z, state.opt_state
    best_z, best_opt, best_val, best_step = (state.best_z, state.best_opt_state,
                                             state.best_val, state.best_step)
    rollouts, skipped, history = state.rollouts, state.skipped, list(state.history)
    lr_scale, rollbacks = state.lr_scale, state.rollbacks
    wall0, t_start = state.wall, time.perf_counter()
    k = state.step

    def snapshot(next_step):
        return TuneState(next_step, jax.device_get(z), jax.device_get(opt_state),
                         jax.device_get(best_z), jax.device_get(best_opt), best_val,
                         best_step, rollouts, skipped, lr_scale, rollbacks, list(history),
                         wall0 + time.perf_counter() - t_start)

    while k < stop:
        width = sched.width(k)
        batch = problem.sampler(k * problem.batch, problem.batch)
        step_fn = train_step(problem, sched, width)
        max_norm = sched.max_norm(history)
        z, opt_state, loss, gnorm, finite, ok, aux = step_fn(
            z, opt_state, problem.nominal, batch, jnp.asarray(max_norm, jnp.float32),
            jnp.asarray(lr_scale, jnp.float32))
        finite, ok = bool(finite), bool(ok)
        rollouts += problem.batch
        skipped += int(not ok)
        row = {"step": k, "rollouts": rollouts, "smooth": width, "loss": float(loss),
               "grad_norm": float(gnorm), "finite": finite, "exploded": finite and not ok,
               "max_norm": max_norm, "skipped": skipped, "lr_scale": lr_scale,
               "rollback": False,
               "rmse": float(aux["rmse"]), "effort": float(aux["effort"]),
               "max_err": float(aux["max_err"]), "max_tilt": float(aux["max_tilt"]),
               "rate_rms": float(aux["rate_rms"]), "crash": float(aux["crash"]),
               "val_loss": math.nan, "val_rmse": math.nan, "val_crash": math.nan}
        if (k + 1) % sched.val_every == 0 or k + 1 == sched.steps:
            v, vaux = validate(problem, z)
            row.update(val_loss=v, val_rmse=vaux["rmse"], val_crash=vaux["crash"])
            if v < best_val:
                best_val, best_z, best_step = v, jax.device_get(z), k
                best_opt = jax.device_get(opt_state)
            elif sched.rollback and v > (1.0 + sched.rollback) * best_val:
                z, opt_state = best_z, best_opt
                lr_scale *= 0.5
                rollbacks += 1
                row["rollback"] = True
        row["best_val"] = best_val
        row["wall"] = wall0 + time.perf_counter() - t_start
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


# --- Checkpoints -------------------------------------------------------------------------


def save_checkpoint(path: str | os.PathLike, state: TuneState,
                    meta: Mapping[str, Any] | None = None) -> None:
    """Write `state` (and `meta`) atomically: a killed run leaves the previous checkpoint."""
    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    # Only the array leaves go through device_get (it would sort the history rows' keys).
    st = state._replace(z=jax.device_get(state.z), opt_state=jax.device_get(state.opt_state),
                        best_z=jax.device_get(state.best_z))
    payload = {"state": st._asdict(), "meta": dict(meta or {})}
    with open(tmp, "wb") as f:
        pickle.dump(payload, f)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> tuple[TuneState, dict[str, Any]]:
    """The state and meta written by `save_checkpoint`."""
    with open(path, "rb") as f:
        payload = pickle.load(f)
    return TuneState(**payload["state"]), payload["meta"]


def config_hash(resolved: Mapping[str, Any]) -> str:
    """Stable hash of a resolved config (a resume must match the run it continues)."""
    blob = json.dumps(resolved, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


# --- Gradient-free baselines ------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Baseline:
    """Gradient-free search on the same objective (true control laws, no smoothing).

    Both methods search the gradient tuner's unconstrained space z from z = 0 (the starting
    gains), fly the gradient tuner's training stream in the same order and count the same
    unit: one flight of the tuning duration. They work in generations of `popsize`
    candidates; every candidate of generation g flies the same `batch` scenarios, the
    stream's rollouts ``g * batch .. g * batch + batch - 1`` (common random numbers: the
    ranking within a generation is paired), so a generation costs ``popsize * batch``
    flights.

    Attributes:
        method: "cmaes": pycma's CMA-ES (Hansen), its default (mu/mu_w, lambda) weights,
            step-size and covariance adaptation, started at z = 0 with step `sigma0`;
            "random": a random-search floor, i.i.d. Gaussian samples z ~ N(0, sigma0^2 I)
            around the starting gains (CMA-ES's first generation without adaptation),
            keeping the one with the lowest training loss.
        popsize: candidates per generation (0: pycma's default 4 + floor(3 ln n) for n
            tuned gains; both methods use it).
        batch: flights each candidate flies per generation.
        sigma0: initial step size in z (CMA-ES) or the samples' spread (random).
        rollouts: the training-flight budget (the gradient tuner's steps * batch for an
            equal budget). It is spent exactly: when it is not a multiple of
            ``popsize * batch``, the last generation flies only the first
            ``(rollouts mod popsize * batch) / batch`` of its candidates (CMA-ES is told
            those when they are at least its mu and at least 3, else they are flown and
            not told).
        val_every: validate the current point (CMA-ES: its mean; random: the best sample)
            after each generation in which the training flights cross a multiple of this,
            and after the last (the gradient tuner validates every ``val_every * batch``
            of its flights). Validation flights are not counted in the budget, as for the
            gradient tuner.
        seed: seed of the search's own samples (its scenarios are the training stream).
    """

    method: str = "cmaes"
    popsize: int = 0
    batch: int = 1
    sigma0: float = 0.5
    rollouts: int = 480
    val_every: int = 20
    seed: int = 1

    def __post_init__(self):
        if self.method not in ("cmaes", "random"):
            raise ConfigError(f"baseline.method: must be cmaes or random, got {self.method!r}")
        if self.popsize != 0 and self.popsize < 3:
            raise ConfigError(f"baseline.popsize: 0 (default) or >= 3, got {self.popsize}")
        for f in ("batch", "rollouts", "val_every"):
            if getattr(self, f) < 1:
                raise ConfigError(f"baseline.{f}: must be >= 1, got {getattr(self, f)}")
        if self.rollouts % self.batch:
            raise ConfigError(f"baseline.rollouts: the budget {self.rollouts} is not a "
                              f"multiple of the flights per candidate ({self.batch})")
        if not (self.sigma0 > 0 and math.isfinite(self.sigma0)):
            raise ConfigError(f"baseline.sigma0: must be > 0, got {self.sigma0}")

    def population(self, n: int) -> int:
        """Candidates per generation for `n` tuned gains (pycma's default unless set)."""
        if self.popsize:
            return self.popsize
        cma = _import_cma()
        return int(cma.CMAOptions().evalall({"N": n})["popsize"])


def _import_cma():
    """pycma, imported without its optional plotting: it imports matplotlib.pyplot when it
    can (for ``cma.plot``, not used here), and the core stays free of matplotlib."""
    if "cma" in sys.modules:
        return sys.modules["cma"]
    blocked = [m for m in ("matplotlib", "matplotlib.pyplot") if m not in sys.modules]
    sys.modules.update(dict.fromkeys(blocked))  # None: "import" raises ImportError
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Could not import matplotlib.pyplot"
            import cma
    finally:
        for m in blocked:
            if m in sys.modules and sys.modules[m] is None:
                del sys.modules[m]
    return cma


def _cma(n: int, base: Baseline, lam: int):
    """pycma's CMA-ES at z = 0 with its defaults, silent, seeded by its own generator."""
    cma = _import_cma()

    rng = np.random.default_rng(base.seed)
    opts = {"popsize": lam, "seed": math.nan, "verbose": -9, "verb_log": 0, "verb_disp": 0,
            # Its samples come from this generator, not NumPy's global one: a run is a
            # function of `seed` whatever else draws random numbers in the process.
            "randn": lambda *shape: rng.standard_normal(shape),
            # The budget ends the run; pycma's own termination criteria (tolfun, ...) are
            # recorded in the history, not obeyed.
            "maxiter": math.inf, "maxfevals": math.inf}
    return cma.CMAEvolutionStrategy(np.zeros(n), base.sigma0, opts)


@functools.lru_cache(maxsize=16)
def _population_loss(controller: str, space: GainSpace, obj: Objective, sim: SimConfig):
    loss_fn = make_loss(sim, controller, space, obj)
    # Candidates share the generation's scenarios: vmap the loss over z only.
    return jax.jit(jax.vmap(lambda z, nom, b: loss_fn(z, nom, b)[0], in_axes=(0, None, None)))


def population_loss(problem: Problem, x: np.ndarray, batch: Scenario) -> np.ndarray:
    """Training losses (float64, +inf where not finite) of the points `x` (k, n) of z's
    free entries on the same scenarios `batch`, with the true laws on the tuning flight."""
    dtype = jnp.dtype(problem.sim.dtype)
    space = problem.space
    fn = _population_loss(problem.controller, space, problem.objective,
                          problem.sim.replace(smooth=0.0))
    zs = jax.tree.map(lambda *a: jnp.stack(a), *[space.unflatten(xi, dtype) for xi in x])
    f = np.asarray(fn(zs, problem.nominal, batch), np.float64)
    return np.where(np.isfinite(f), f, np.inf)


def run_baseline(problem: Problem, base: Baseline,
                 callback: Callable[[dict[str, Any]], None] | None = None,
                 loss: Callable[[np.ndarray, int, int], np.ndarray] | None = None,
                 validate_fn: Callable[[Any], tuple[float, Mapping[str, float]]] | None = None,
                 ) -> tuple[Any, list[dict[str, Any]]]:
    """CMA-ES or random search (`Baseline`) with the gradient tuner's objective and budget.

    Args:
        problem: the tuning problem (its sampler is the training stream).
        base: the method and its settings.
        callback: called with each history row.
        loss: ``loss(x, start, n) -> f``: training losses of the points `x` (k, n_free) on
            the training rollouts ``start .. start + n - 1`` (default: `population_loss` on
            ``problem.sampler(start, n)``). Tests put a known function here.
        validate_fn: ``validate_fn(z) -> (loss, aux)`` (default: `validate`).

    Returns:
        ``(best_z, history)``: the best validated point and one row per generation after
        the starting point's (``rollouts`` counts the training flights, as in the gradient
        tuner's history; ``flown`` the candidates of the generation, ``told`` how many of
        them CMA-ES was told).
    """
    space = problem.space
    n = space.n_free()
    dtype = jnp.dtype(problem.sim.dtype)
    lam = base.population(n)
    if loss is None:
        def loss(x, start, k):
            return population_loss(problem, x, problem.sampler(start, k))
    if validate_fn is None:
        def validate_fn(z):
            return validate(problem, z)
    per_gen = lam * base.batch
    gens, rest = divmod(base.rollouts, per_gen)
    sizes = [lam] * gens + ([rest // base.batch] if rest else [])
    es = _cma(n, base, lam) if base.method == "cmaes" else None
    rng = np.random.default_rng(base.seed)
    # pycma needs at least mu and at least 3 solutions to update its distribution.
    min_tell = max(es.sp.weights.mu, 3) if es is not None else 0
    t0 = time.perf_counter()
    z0 = space.zeros(dtype)
    v0, vaux0 = validate_fn(z0)
    best_v, best_z, best_gen = v0, jax.device_get(z0), -1
    rs_x, rs_f = np.zeros(n), math.inf
    row0 = _val_row(-1, 0, v0, vaux0)
    row0.update(best_candidate=math.nan, sigma=base.sigma0, flown=0, told=0, stop="",
                best_val=v0, best_step=-1, wall=time.perf_counter() - t0)
    history: list[dict[str, Any]] = [row0]
    rollouts = 0
    for g, k in enumerate(sizes):
        if es is not None:
            x = np.asarray(es.ask(), np.float64)[:k]
        else:
            x = base.sigma0 * rng.standard_normal((k, n))
        f = loss(x, g * base.batch, base.batch)
        before, rollouts = rollouts, rollouts + k * base.batch
        told = 0
        if es is not None:
            if k >= min_tell:
                with warnings.catch_warnings():
                    # A short last generation: pycma warns that it is not its popsize.
                    warnings.simplefilter("ignore")
                    # Crashes of the plant are finite costs; a non-finite loss (NaN sensor)
                    # ranks last.
                    es.tell(list(x), list(np.where(np.isfinite(f), f, 1e30)))
                told = k
            centre, spread = np.asarray(es.mean, np.float64), float(es.sigma)
        else:
            i = int(np.argmin(f))
            if f[i] < rs_f:
                rs_x, rs_f = x[i], float(f[i])
            centre, spread = rs_x, base.sigma0
        fin = f[np.isfinite(f)]
        row = {"step": g, "rollouts": rollouts,
               "loss": float(np.mean(fin)) if fin.size else math.inf,
               "best_candidate": float(np.min(f)), "sigma": spread, "flown": k, "told": told,
               "stop": ",".join(sorted(es.stop())) if es is not None else "",
               "val_loss": math.nan, "val_rmse": math.nan, "val_crash": math.nan}
        if rollouts // base.val_every > before // base.val_every or g + 1 == len(sizes):
            zc = space.unflatten(centre, dtype)
            v, vaux = validate_fn(zc)
            row.update(val_loss=v, val_rmse=vaux["rmse"], val_crash=vaux["crash"])
            if v < best_v:
                best_v, best_z, best_gen = v, jax.device_get(zc), g
        row["best_val"] = best_v
        row["best_step"] = best_gen
        row["wall"] = time.perf_counter() - t0
        history.append(row)
        if callback is not None:
            callback(row)
    return best_z, history


# --- Evaluation --------------------------------------------------------------------------


def evaluate(problem: Problem, gains, scenarios: Scenario) -> dict[str, np.ndarray]:
    """Per-rollout metrics and cost of `gains` on `scenarios` (true laws, full flight)."""
    out = make_rollout(problem.eval_sim, problem.controller)(gains, problem.nominal, scenarios)
    cost = rollout_cost(out, problem.nominal, problem.eval_sim.square.duration,
                        problem.objective)
    res = {k: np.asarray(v) for k, v in out.items() if k not in ("ctrl", "record")}
    res["cost"] = np.asarray(cost)
    return res
