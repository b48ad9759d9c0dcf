"""Gradient-free baselines on the tuner's objective and budget: CMA-ES (pycma) and random search.

Both search the gradient tuner's unconstrained space z from z = 0 with the true control laws
on the tuning flight, fly the tuner's training stream and count the same unit (one flight);
`Baseline` says how.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core.rollout import SimConfig
from qbjax.core.scenario import Scenario
from qbjax.errors import ConfigError
from qbjax.tune.gradient import validation_row
from qbjax.tune.objective import Objective, Problem, make_loss, validate
from qbjax.tune.space import GainSpace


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
    row0 = validation_row(-1, 0, v0, vaux0)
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
