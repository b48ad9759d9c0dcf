"""The gradient loop: Adam on an unconstrained point, with skips, checkpoints and history.

One implementation serves the gain tuner (`run`, on the gain space's z) and the calibration
of the world model (`qbjax.calibrate.fit`, on its parameters' u):

- `adam`: Adam after a global-norm clip, with a linear warm-up and a cosine decay;
- `make_step`: the jitted step. A step whose loss or gradient is not finite, or whose
  gradient norm exceeds a bound, leaves the parameters and the optimiser's moments as they
  were (and says so);
- `descend`: the host loop. A state is a NamedTuple with ``step`` (the next step),
  ``history`` (one row per step taken) and ``wall`` (seconds spent); a step is a pure
  function ``state -> (state, row)``. The loop appends the rows, calls back, writes the
  checkpoint every few steps and at the end (`save_checkpoint`: atomic, so a killed run
  leaves the previous one) and returns the state with host arrays. The training batches
  are counter-based (step k flies rollouts ``k * batch ..``), so the step is the whole
  random state of a run and a resumed run repeats an uninterrupted one.

The gain tuner's step adds its safeguards (`Schedule`): a step with an exploding gradient
is skipped, and a validation far above the best returns the run to the best gains with
half the learning rate (a rollback). The backward pass through a flight near a crash
explodes, hence both.

Sign and saturation inside the controllers are replaced by tanh only while tuning
(`SimConfig.smooth`, set per stage by the schedule `smooth`); validation, best-gain selection
and every reported number use the true control laws (``smooth = 0``) on the full flight. The
width factor w of `qbjax.core.controllers.base.switch` turns sign(s) into tanh(s / (0.01 w)) and a
boundary layer sat(s / delta) into tanh(s / (delta w)). For a sign law, decreasing widths
anneal towards the true law. A boundary layer is already Lipschitz, and shrinking w would
move its surrogate towards sign, away from it; so the default schedule flies tanh(s / delta)
(w = 1) for the first half of the steps and the exact law (w = 0, whose gradient exists
almost everywhere) for the second.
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
from typing import Any, NamedTuple, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
import optax

from qbjax import atomic
from qbjax.core.rollout import SimConfig
from qbjax.errors import ConfigError
from qbjax.tune.objective import Objective, Problem, make_loss, validate
from qbjax.tune.space import GainSpace

S = TypeVar("S", bound=tuple)
Row = dict[str, Any]

# --- The shared loop ---------------------------------------------------------------------


def adam(steps: int, lr: float, warmup: int, final_lr: float, clip: float,
         warmup_start: float) -> optax.GradientTransformation:
    """Adam after a global-norm clip at `clip`, its step warmed up linearly from
    ``warmup_start * lr`` (``lr`` at once without warm-up) over `warmup` steps, then
    cosine-decayed to ``final_lr * lr`` at step `steps`."""
    decay = max(steps - warmup, 1)
    sched = optax.warmup_cosine_decay_schedule(
        init_value=lr * warmup_start if warmup else lr, peak_value=lr,
        warmup_steps=warmup, decay_steps=warmup + decay, end_value=lr * final_lr)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(sched))


def _tree_where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def make_step(loss_fn: Callable, opt: optax.GradientTransformation) -> Callable:
    """The jitted ``step(params, opt_state, max_norm, lr_scale, *args)`` of
    ``loss_fn(params, *args) -> (loss, aux)``.

    Returns ``(params, opt_state, loss, grad, grad_norm, finite, accepted, aux)``, loss and
    gradient at the incoming params. A step is accepted when its loss and gradient are
    finite and the gradient's norm is at most `max_norm`; a refused step leaves the
    parameters and the optimiser's moments untouched. `lr_scale` multiplies the updates.
    """

    @jax.jit
    def step(params, opt_state, max_norm, lr_scale, *args):
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(params, *args)
        gnorm = optax.tree.norm(g)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        ok = finite & (gnorm <= max_norm)
        updates, new_state = opt.update(g, opt_state, params)
        new_params = optax.apply_updates(params, jax.tree.map(lambda u: lr_scale * u, updates))
        return (_tree_where(ok, new_params, params), _tree_where(ok, new_state, opt_state),
                loss, g, gnorm, finite, ok, aux)

    return step


def host(state: S) -> S:
    """`state` with every array on the host (the history as it is: ``device_get`` would
    sort its rows' keys)."""
    return state._replace(**{k: jax.device_get(v) for k, v in state._asdict().items()
                             if k != "history"})


def descend(state: S, stop: int, step: Callable[[S], tuple[S, Row]], *,
            checkpoint: str | os.PathLike | None = None, every: int = 0,
            meta: Mapping[str, Any] | None = None,
            callback: Callable[[Row], None] | None = None) -> S:
    """Take steps ``state.step .. stop - 1`` of ``step(state) -> (state, row)``.

    Each row gets the wall-clock seconds spent so far (``wall``, its last column) and is
    appended to the history, then passed to `callback`. The checkpoint is written after
    every `every`-th step (0: never) and at the end.

    Returns:
        The state after the last step (host arrays), its ``step`` the next one to take.
    """
    wall0, t0 = state.wall, time.perf_counter()
    while state.step < stop:
        state, row = step(state)
        row["wall"] = wall0 + time.perf_counter() - t0
        state = state._replace(step=state.step + 1, history=[*state.history, row],
                               wall=row["wall"])
        if callback is not None:
            callback(row)
        if checkpoint is not None and every and state.step % every == 0:
            save_checkpoint(checkpoint, state, meta)
    state = host(state)
    if checkpoint is not None:
        save_checkpoint(checkpoint, state, meta)
    return state


def save_checkpoint(path: str | os.PathLike, state: tuple,
                    meta: Mapping[str, Any] | None = None) -> None:
    """Write `state` (a NamedTuple) and `meta` atomically: a killed run leaves the previous
    checkpoint."""
    atomic.write_pickle({"state": host(state)._asdict(), "meta": dict(meta or {})}, path)


def load_checkpoint(path: str | os.PathLike, kind: type[S] | None = None
                    ) -> tuple[S, dict[str, Any]]:
    """The state (a `kind`, default `TuneState`) and meta written by `save_checkpoint`."""
    with open(path, "rb") as f:
        payload = pickle.load(f)
    return (kind or TuneState)(**payload["state"]), payload["meta"]


def config_hash(resolved: Mapping[str, Any]) -> str:
    """Stable hash of a resolved config (a resume must match the run it continues)."""
    blob = json.dumps(resolved, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def resume_state(checkpoint: str | os.PathLike, run_hash: str, *, resume: bool, force: bool,
                 folder: str | os.PathLike, kind: type[S] | None = None) -> S | None:
    """The state to continue from, or None to start afresh, for a run into `folder`.

    Raises:
        ConfigError: the folder holds a run and neither `resume` nor `force` says what to do
            with it, or its checkpoint was written by another config (`run_hash`).
    """
    if not os.path.isfile(checkpoint):
        return None
    if resume:
        state, meta = load_checkpoint(checkpoint, kind)
        if meta.get("run_hash") != run_hash:
            raise ConfigError(f"{checkpoint}: written by a different config (hash "
                              f"{meta.get('run_hash')}, this one {run_hash}); "
                              "--force starts over")
        return state
    if not force:
        raise ConfigError(f"{folder}: holds a run; --resume continues it, --force starts over")
    return None


# --- The gain tuner ----------------------------------------------------------------------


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
        # The warm-up starts at a tenth of the peak step.
        return adam(self.steps, self.lr, self.warmup, self.final_lr, self.clip, 0.1)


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


@functools.lru_cache(maxsize=32)
def _train_step(controller: str, space: GainSpace, obj: Objective, sim: SimConfig,
                opt_key: tuple):
    # Keyed on what the step depends on (not the sampler, nor the schedule's other
    # settings): one compile per tanh width.
    core = make_step(make_loss(sim, controller, space, obj), Schedule(**dict(opt_key)).optimizer())

    def step(z, opt_state, nominal, batch, max_norm, lr_scale):
        z, opt_state, loss, _, gnorm, finite, ok, aux = core(z, opt_state, max_norm, lr_scale,
                                                             nominal, batch)
        return z, opt_state, loss, gnorm, finite, ok, aux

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


def validation_row(step: int, rollouts: int, v: float, vaux: Mapping[str, float]) -> Row:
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
    row = validation_row(-1, 0, v, vaux)
    row["best_val"] = v
    row["wall"] = time.perf_counter() - t0
    return TuneState(step=0, z=jax.device_get(z), opt_state=jax.device_get(opt_state),
                     best_z=jax.device_get(z), best_opt_state=jax.device_get(opt_state),
                     best_val=v, best_step=-1, rollouts=0, skipped=0, lr_scale=1.0,
                     rollbacks=0, history=[row], wall=row["wall"])


def tune_step(problem: Problem, sched: Schedule, st: TuneState) -> tuple[TuneState, Row]:
    """One step of the gain tuner from `st` (`run`), and its history row."""
    k = st.step
    width = sched.width(k)
    batch = problem.sampler(k * problem.batch, problem.batch)
    max_norm = sched.max_norm(st.history)
    z, opt_state, loss, gnorm, finite, ok, aux = train_step(problem, sched, width)(
        st.z, st.opt_state, problem.nominal, batch, jnp.asarray(max_norm, jnp.float32),
        jnp.asarray(st.lr_scale, jnp.float32))
    finite, ok = bool(finite), bool(ok)
    st = st._replace(rollouts=st.rollouts + problem.batch, skipped=st.skipped + int(not ok))
    row = {"step": k, "rollouts": st.rollouts, "smooth": width, "loss": float(loss),
           "grad_norm": float(gnorm), "finite": finite, "exploded": finite and not ok,
           "max_norm": max_norm, "skipped": st.skipped, "lr_scale": st.lr_scale,
           "rollback": False,
           "rmse": float(aux["rmse"]), "effort": float(aux["effort"]),
           "max_err": float(aux["max_err"]), "max_tilt": float(aux["max_tilt"]),
           "rate_rms": float(aux["rate_rms"]), "crash": float(aux["crash"]),
           "val_loss": math.nan, "val_rmse": math.nan, "val_crash": math.nan}
    if (k + 1) % sched.val_every == 0 or k + 1 == sched.steps:
        v, vaux = validate(problem, z)
        row.update(val_loss=v, val_rmse=vaux["rmse"], val_crash=vaux["crash"])
        if v < st.best_val:
            st = st._replace(best_val=v, best_z=jax.device_get(z), best_step=k,
                             best_opt_state=jax.device_get(opt_state))
        elif sched.rollback and v > (1.0 + sched.rollback) * st.best_val:
            z, opt_state = st.best_z, st.best_opt_state
            st = st._replace(lr_scale=st.lr_scale * 0.5, rollbacks=st.rollbacks + 1)
            row["rollback"] = True
    row["best_val"] = st.best_val
    return st._replace(z=z, opt_state=opt_state), row


def run(problem: Problem, sched: Schedule, state: TuneState | None = None,
        stop: int | None = None, checkpoint: str | os.PathLike | None = None,
        meta: Mapping[str, Any] | None = None,
        callback: Callable[[Row], None] | None = None) -> TuneState:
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
    return descend(state, stop, functools.partial(tune_step, problem, sched),
                   checkpoint=checkpoint, every=sched.checkpoint_every, meta=meta,
                   callback=callback)
