"""Gain tuning by differentiating through the batched rollout, and a gradient-free baseline.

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
width factor w of `qbjax.controllers.base.switch` turns sign(s) into tanh(s / (0.01 w)) and a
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
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from qbjax.controllers import get_controller
from qbjax.errors import ConfigError
from qbjax.params import Params, hover_force
from qbjax.rollout import SimConfig, make_rollout
from qbjax.scenario import Scenario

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


# --- Gradient-free baseline --------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Baseline:
    """Gradient-free search on the same objective (true control laws, no smoothing).

    Attributes:
        method: "cmaes" (Hansen's (mu/mu_w, lambda)-CMA-ES) or "random" (best-so-far random
            search with a shrinking radius).
        popsize: candidates per generation (0: CMA-ES default 4 + 3 ln n).
        batch: scenarios each candidate flies per generation (all candidates of a generation
            fly the same ones, so their ranking is paired).
        sigma0: initial step size in z.
        rollouts: total training rollouts (the gradient tuner's steps * batch for an equal
            budget).
        val_every: validate the current mean every this many generations (and at the end).
        seed: seed of its search directions (its scenarios are the gradient tuner's
            training stream, in the same order: generation g flies rollouts
            ``g * batch .. g * batch + batch - 1``).
    """

    method: str = "cmaes"
    popsize: int = 0
    batch: int = 6
    sigma0: float = 0.5
    rollouts: int = 1440
    val_every: int = 2
    seed: int = 1

    def __post_init__(self):
        if self.method not in ("cmaes", "random"):
            raise ConfigError(f"baseline.method: must be cmaes or random, got {self.method!r}")
        if self.popsize < 0 or self.batch < 1 or self.rollouts < 1 or self.val_every < 1:
            raise ConfigError("baseline: popsize >= 0, batch, rollouts, val_every >= 1")
        if not self.sigma0 > 0:
            raise ConfigError("baseline.sigma0: must be > 0")


class _CMA:
    """Minimal CMA-ES (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016, Fig. 7)."""

    def __init__(self, n: int, sigma0: float, popsize: int = 0):
        self.n = n
        self.lam = popsize or 4 + int(3 * math.log(n))
        self.mu = self.lam // 2
        w = math.log(self.mu + 0.5) - np.log(np.arange(1, self.mu + 1))
        self.w = w / w.sum()
        self.mueff = 1.0 / np.sum(self.w**2)
        mueff = self.mueff
        self.cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
        self.cs = (mueff + 2) / (n + mueff + 5)
        self.c1 = 2 / ((n + 1.3) ** 2 + mueff)
        self.cmu = min(1 - self.c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
        self.damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + self.cs
        self.chin = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
        self.mean = np.zeros(n)
        self.sigma = sigma0
        self.C = np.eye(n)
        self.B = np.eye(n)
        self.D = np.ones(n)
        self.pc = np.zeros(n)
        self.ps = np.zeros(n)
        self.gen = 0

    def ask(self, normals: np.ndarray) -> np.ndarray:
        return self.mean + self.sigma * (normals * self.D) @ self.B.T

    def tell(self, x: np.ndarray, f: np.ndarray) -> None:
        order = np.argsort(f, kind="stable")
        xs = x[order[: self.mu]]
        old = self.mean
        self.mean = self.w @ xs
        yw = (self.mean - old) / self.sigma
        inv_sqrt = self.B @ np.diag(1 / self.D) @ self.B.T
        self.ps = (1 - self.cs) * self.ps + math.sqrt(self.cs * (2 - self.cs) * self.mueff) * (
            inv_sqrt @ yw)
        self.gen += 1
        norm_ps = np.linalg.norm(self.ps)
        hsig = norm_ps / math.sqrt(1 - (1 - self.cs) ** (2 * self.gen)) / self.chin < (
            1.4 + 2 / (self.n + 1))
        self.pc = (1 - self.cc) * self.pc + hsig * math.sqrt(
            self.cc * (2 - self.cc) * self.mueff) * yw
        art = (xs - old) / self.sigma
        self.C = ((1 - self.c1 - self.cmu) * self.C
                  + self.c1 * (np.outer(self.pc, self.pc)
                               + (1 - hsig) * self.cc * (2 - self.cc) * self.C)
                  + self.cmu * (art.T * self.w) @ art)
        self.sigma *= math.exp((self.cs / self.damps) * (norm_ps / self.chin - 1))
        self.C = (self.C + self.C.T) / 2
        d2, self.B = np.linalg.eigh(self.C)
        self.D = np.sqrt(np.maximum(d2, 1e-20))


@functools.lru_cache(maxsize=16)
def _population_loss(controller: str, space: GainSpace, obj: Objective, sim: SimConfig):
    loss_fn = make_loss(sim, controller, space, obj)
    # Candidates share the generation's scenarios: vmap the loss over z only.
    return jax.jit(jax.vmap(lambda z, nom, b: loss_fn(z, nom, b)[0], in_axes=(0, None, None)))


def run_baseline(problem: Problem, base: Baseline,
                 callback: Callable[[dict[str, Any]], None] | None = None
                 ) -> tuple[Any, list[dict[str, Any]]]:
    """Gradient-free search with the same objective and rollout budget.

    Returns:
        ``(best_z, history)``: the best validated point and one row per generation
        (``rollouts`` counts the training rollouts, as in the gradient tuner's history).
    """
    space = problem.space
    n = space.n_free()
    dtype = jnp.dtype(problem.sim.dtype)
    cma = _CMA(n, base.sigma0, base.popsize)
    lam = cma.lam
    per_gen = lam * base.batch
    gens = max(1, base.rollouts // per_gen)
    key = jax.random.key(base.seed)
    t0 = time.perf_counter()
    v0, vaux0 = validate(problem, space.zeros(dtype))
    pop_loss = _population_loss(problem.controller, space, problem.objective,
                                problem.sim.replace(smooth=0.0))
    best_v, best_z, best_gen = v0, jax.device_get(space.zeros(dtype)), -1
    rs_best_x, rs_best_f, rs_sigma = np.zeros(n), math.inf, base.sigma0
    row0 = _val_row(-1, 0, v0, vaux0)
    row0.update(best_candidate=math.nan, sigma=base.sigma0, best_val=v0, best_step=-1,
                wall=time.perf_counter() - t0)
    history: list[dict[str, Any]] = [row0]
    rollouts = 0
    for g in range(gens):
        normals = np.asarray(jax.random.normal(jax.random.fold_in(key, g), (lam, n)),
                             np.float64)
        if base.method == "cmaes":
            x = cma.ask(normals)
        else:
            x = rs_best_x + rs_sigma * normals
        batch = problem.sampler(g * base.batch, base.batch)
        zs = jax.tree.map(lambda *a: jnp.stack(a), *[space.unflatten(xi, dtype) for xi in x])
        f = np.asarray(pop_loss(zs, problem.nominal, batch), np.float64)
        f = np.where(np.isfinite(f), f, np.inf)
        rollouts += per_gen
        if base.method == "cmaes":
            cma.tell(x, f)
            centre, spread = cma.mean, cma.sigma
        else:
            i = int(np.argmin(f))
            if f[i] < rs_best_f:
                rs_best_x, rs_best_f = x[i], float(f[i])
            else:
                rs_sigma *= 0.85
            centre, spread = rs_best_x, rs_sigma
        row = {"step": g, "rollouts": rollouts, "loss": float(np.mean(f[np.isfinite(f)]))
               if np.any(np.isfinite(f)) else math.inf, "best_candidate": float(np.min(f)),
               "sigma": float(spread), "val_loss": math.nan, "val_rmse": math.nan,
               "val_crash": math.nan}
        if (g + 1) % base.val_every == 0 or g + 1 == gens:
            zc = space.unflatten(centre, dtype)
            v, vaux = validate(problem, zc)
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
