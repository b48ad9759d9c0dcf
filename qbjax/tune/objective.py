"""The tuning objective: a robust tracking cost over batches of sampled scenarios.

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
gradient.

A `Problem` bundles what is tuned (controller, gain space), against what (the cost, the
training stream, the held-out validation batch) and how it is evaluated; `validate` and
`evaluate` fly it with the true control laws on the full flight.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core.params import Params, hover_force
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import Scenario
from qbjax.errors import ConfigError
from qbjax.tune.space import GainSpace

Sampler = Callable[[int, int], Scenario]
"""``sampler(start, n) -> Scenario``: the batch of training rollouts ``start .. start + n - 1``
of a counter-based stream (a pure function of its arguments, e.g. a study's sampler)."""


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


@functools.lru_cache(maxsize=32)
def _eval_fn(controller: str, space: GainSpace, obj: Objective, sim: SimConfig):
    return jax.jit(make_loss(sim, controller, space, obj))


def validate(problem: Problem, z) -> tuple[float, dict[str, float]]:
    """Held-out loss of `z` with the true control laws on the full flight."""
    fn = _eval_fn(problem.controller, problem.space, problem.objective, problem.eval_sim)
    loss, aux = fn(z, problem.nominal, problem.validation)
    return float(loss), {k: float(v) for k, v in aux.items() if k != "costs"}


def evaluate(problem: Problem, gains, scenarios: Scenario) -> dict[str, np.ndarray]:
    """Per-rollout metrics and cost of `gains` on `scenarios` (true laws, full flight)."""
    out = make_rollout(problem.eval_sim, problem.controller)(gains, problem.nominal, scenarios)
    cost = rollout_cost(out, problem.nominal, problem.eval_sim.square.duration,
                        problem.objective)
    res = {k: np.asarray(v) for k, v in out.items() if k not in ("ctrl", "record")}
    res["cost"] = np.asarray(cost)
    return res
