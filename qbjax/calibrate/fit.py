"""The calibration fit: Adam on the parameters' u, by `qbjax.tune.gradient`'s loop.

Step k flies the fresh rollouts ``k * batch .. (k + 1) * batch - 1`` of the calibration's
own seed (counter-based, so the step is the run's whole random state and a resumed run
repeats an uninterrupted one). A step whose loss or gradient is not finite leaves u and the
optimiser unchanged and is flagged in the history. The result is the mean of u over the
last `average` fraction of the steps (iterate averaging against the noise of small
batches). The loop, its checkpoints and the optimiser are the gain tuner's
(`qbjax.tune.gradient`); what is calibration's own is the state (with the running sum of
the averaged iterates), the history row and the result.

No pandas or matplotlib here (`qbjax.calibrate.report` and the workflow do the host side).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from qbjax.calibrate.flight_tests import AXES
from qbjax.calibrate.loss import Targets, Weights, make_loss, measured_stats, target_args
from qbjax.calibrate.world import Space
from qbjax.core.params import Params
from qbjax.core.reference import WINDOW_NAMES
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows
from qbjax.core.scenario import Scenario
from qbjax.errors import ConfigError
from qbjax.tune import gradient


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
        # The warm-up starts at a zero step.
        return gradient.adam(self.steps, self.lr, self.warmup, self.final_lr, self.clip, 0.0)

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
_NO_BOUND = np.float32(np.inf)  # every finite gradient is taken
_UNSCALED = np.float32(1.0)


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
        core = gradient.make_step(loss, sched.optimizer())

        def step(u, opt_state, gains, nominal, scenarios, log_var, off_sq):
            u, opt_state, L, g, _, finite, _, aux = core(
                u, opt_state, _NO_BOUND, _UNSCALED, gains, nominal, scenarios, log_var, off_sq)
            return u, opt_state, L, g, finite, aux

        if len(_STEPS) >= 16:
            _STEPS.clear()
        _STEPS[key] = step
    return _STEPS[key]


def init_state(problem: Problem, sched: Schedule, u0: np.ndarray | None = None) -> State:
    u = jnp.asarray(problem.space.init() if u0 is None else u0, jnp.float32)
    opt_state = sched.optimizer().init(u)
    return State(0, np.asarray(u), jax.device_get(opt_state), np.zeros_like(np.asarray(u)),
                 0, [], 0.0)


def fit_step(problem: Problem, sched: Schedule, st: State) -> tuple[State, dict[str, Any]]:
    """One step of the fit from `st` (`run`), and its history row."""
    k = st.step
    batch = problem.sampler(k * problem.batch, problem.batch)
    u, opt_state, L, g, finite, aux = train_step(problem, sched)(
        st.u, st.opt_state, problem.gains, problem.nominal, batch,
        *target_args(problem.targets))
    gnorm = float(np.linalg.norm(np.asarray(g, np.float64)))
    u_sum, n_sum = st.u_sum, st.n_sum
    if k >= sched.steps - sched.n_average():
        u_sum, n_sum = u_sum + np.asarray(u, np.float64), n_sum + 1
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
    return st._replace(u=u, opt_state=opt_state, u_sum=u_sum, n_sum=n_sum), row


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
    return gradient.descend(state, stop, functools.partial(fit_step, problem, sched),
                            checkpoint=checkpoint, every=sched.checkpoint_every, meta=meta,
                            callback=callback)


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


save_checkpoint = gradient.save_checkpoint


def load_checkpoint(path: str | os.PathLike) -> tuple[State, dict[str, Any]]:
    """The state and meta of a calibration's checkpoint (`gradient.save_checkpoint`)."""
    return gradient.load_checkpoint(path, State)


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
