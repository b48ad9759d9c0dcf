"""The tuning file: its format, validation and the `Problem` it describes.

A tuning file names a study (the same YAML format as `qbjax sweep`, by path or inline) and
the tuner's own settings::

    study: noise.yaml              # path relative to this file, or an inline study mapping
    tune:
      controller: smc              # registry name (need not be among the study's controllers)
      duration: 84.0               # tuning flight [s] (default and at most the study's;
                                   # validation and test always fly the study's)
      steps: 60                    # gradient steps
      batch: 16                    # training scenarios per step (fresh every step)
      seed: 5                      # training stream: the study's sampler with this seed
      uncertainty:                 # training and validation only: these factors drawn
        omega_act: {dist: uniform, pct: 25}   # wider than the study's (a stability margin);
                                   # same format as a study's; the test flies the study's
      lr: 0.08                     # peak Adam step in the unconstrained gain space
      warmup: 5                    # linear warm-up steps, then cosine decay
      final_lr: 0.1                # fraction of lr left at the end
      clip: 1.0                    # global-norm gradient clip
      explode: 100.0               # skip a step whose gradient norm is over 100 x the
      explode_window: 10           #   median of the last 10 finite ones (0: never)
      rollback: 0.5                # a validation 50 % above the best: back to the best
                                   #   gains, half the learning rate (0: never)
      smooth: [[0.0, 1.0], [0.5, 0.0]]   # (fraction of steps, tanh width; 0: true law)
      start: default               # default (the hand-chosen gains) or a gains YAML file
      objective: {effort_weight: 0.02, envelope: 0.3, envelope_scale: 0.05,
                  envelope_weight: 1.0, crash_weight: 1.0, aggregate: mean, alpha: 0.2}
      bounds: {ratio: 10, fields: {delta: {ratio: 4}}}  # per field: ratio | lo, hi | fixed
      validation: {rollouts: 32, every: 5, seed: 6}     # held-out, true laws, full flight
      test: {rollouts: 200}        # the study's own first rollouts (what a sweep flies)
      baseline: {method: cmaes, batch: 1, popsize: 0, sigma0: 0.5, seed: 7, every: 20}
                                   # gradient-free: cmaes (pycma) or random; batch: flights
                                   # per candidate; popsize 0: pycma's 4 + 3 ln n; every:
                                   # validate every this many training flights (default
                                   # validation.every * batch); rollouts: the flight budget
                                   # (default steps * batch, the gradient tuner's)
      checkpoint_every: 5
      remat: false                 # checkpointed backward pass (SimConfig.remat): memory
                                   # ~ sqrt(flight length) instead of ~ flight length
      output: results/tuning/smc   # relative to the working directory (--out overrides)
      gains: gains/smc.yaml        # where the tuned gains are installed (relative to this file)

Every key is optional except ``study`` and ``tune.controller``. The file's form (types,
bounds, defaults) is `qbjax.tune.schema.TuneFile`, on the study's validation kit
(`qbjax.study.base`): unknown keys (with a "did you mean"), wrong types, infinite or
out-of-range values, absurd counts, repeated keys and files that are not UTF-8 are
`ConfigError`s naming the file and the field; ``qbjax schema tune`` writes its JSON Schema.
The rules that need the study or the controller are checked here. The three scenario
streams (training, validation, test) are disjoint: their seeds must differ.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from qbjax.core.controllers import get_controller
from qbjax.core.rollout import SimConfig
from qbjax.errors import ConfigError
from qbjax.study import Study, load_gains, load_study, parse_study, parse_uncertainty
from qbjax.study.base import Where, did_you_mean, load_yaml, validate
from qbjax.study.sampling import make_sampler
from qbjax.tune.baseline import Baseline
from qbjax.tune.gradient import Schedule, config_hash
from qbjax.tune.objective import Objective, Problem
from qbjax.tune.schema import BaselineSection, TuneFile
from qbjax.tune.space import gain_names, make_space


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated tuning file (module docstring).

    Attributes:
        controller: registry name of the tuned controller.
        study: the study whose scenarios train, validate and test.
        train_uncertainty: factors of the study's uncertainty drawn otherwise for the
            training and validation streams (e.g. wider, for a stability margin); the
            held-out test always flies the study's own.
        duration: tuning flight [s].
        batch: training scenarios per step.
        seed: seed of the training stream.
        schedule: optimiser and annealing settings.
        objective: the cost.
        ratio: default bound ratio.
        fields: per-field bounds.
        start: "default" or the path of a gains file to start from.
        val_rollouts, val_seed: the validation set.
        test_rollouts: the held-out test set (the study's rollouts 0 .. n - 1).
        baseline: the gradient-free baseline (its budget: steps * batch flights unless set).
        output: results folder.
        gains: where the tuned gains are installed.
        remat: rematerialise the tuning rollouts' backward pass (`SimConfig.remat`).
        source: the file it was read from.
    """

    controller: str
    study: Study
    duration: float
    batch: int
    seed: int
    schedule: Schedule
    objective: Objective
    ratio: float
    fields: dict[str, dict[str, Any]]
    start: str
    val_rollouts: int
    val_seed: int
    test_rollouts: int
    baseline: Baseline
    output: str
    gains: str
    remat: bool = False
    train_uncertainty: dict[str, Any] = dataclasses.field(default_factory=dict)
    source: str | None = None

    @property
    def train_study(self) -> Study:
        """The study the training and validation streams draw from."""
        if not self.train_uncertainty:
            return self.study
        return self.study.replace(uncertainty={**self.study.uncertainty,
                                               **self.train_uncertainty})

    def resolved(self) -> dict[str, Any]:
        """Plain data of every setting (saved beside the results; hashed for resume)."""
        from qbjax.study import study_to_dict

        s = self.schedule
        b = self.baseline
        return {
            "study": study_to_dict(self.study),
            "tune": {
                "controller": self.controller, "duration": self.duration, "steps": s.steps,
                "batch": self.batch, "seed": self.seed, "lr": s.lr, "warmup": s.warmup,
                "final_lr": s.final_lr, "clip": s.clip, "explode": s.explode,
                "explode_window": s.explode_window, "rollback": s.rollback,
                "smooth": [list(p) for p in s.smooth], "start": self.start,
                "objective": dataclasses.asdict(self.objective),
                "bounds": {"ratio": self.ratio, "fields": copy.deepcopy(self.fields)},
                "validation": {"rollouts": self.val_rollouts, "every": s.val_every,
                               "seed": self.val_seed},
                "test": {"rollouts": self.test_rollouts},
                "baseline": {"method": b.method, "batch": b.batch, "popsize": b.popsize,
                             "sigma0": b.sigma0, "seed": b.seed, "every": b.val_every,
                             "rollouts": b.rollouts},
                "checkpoint_every": s.checkpoint_every, "remat": self.remat,
                "uncertainty": {k: v.to_yaml() for k, v in self.train_uncertainty.items()},
                "output": self.output,
                "gains": _rel(self.gains),
            },
        }

    def run_hash(self) -> str:
        """Hash of what determines a run's history (not its output folder or install path)."""
        r = self.resolved()
        for k in ("output", "gains", "test", "baseline", "checkpoint_every", "remat"):
            r["tune"].pop(k)
        r["study"] = {k: v for k, v in r["study"].items()
                      if k not in ("output", "execution", "record", "rollouts", "groups",
                                   "stats", "success", "controllers", "gains_dir", "name")}
        return config_hash(r)


def _rel(path: str) -> str:
    """`path` relative to the working directory when it lies below it."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


# --- Loading -----------------------------------------------------------------------------


def load_tune_config(path: str | os.PathLike, *, steps: int | None = None,
                     output: str | os.PathLike | None = None) -> TuneConfig:
    """Read and validate a tuning file (`steps` and `output` override it, as on the CLI)."""
    path = Path(path)
    return parse_tune_config(load_yaml(path), file=str(path), base=path.parent, steps=steps,
                             output=output)


def _has_text(v) -> bool:
    return isinstance(v, str) or (isinstance(v, list) and any(isinstance(x, str) for x in v))


def _whole_periods(duration: float, dtc: float) -> bool:
    return abs(round(duration / dtc) * dtc - duration) <= 1e-9 * max(1.0, duration)


def parse_tune_config(raw, *, file: str | None = None, base: Path | None = None,
                      steps: int | None = None,
                      output: str | os.PathLike | None = None) -> TuneConfig:
    """Validate a tuning config given as plain data (what `load_tune_config` reads)."""
    base = Path(base) if base is not None else Path.cwd()
    here = Where(file)
    top = validate(TuneFile, raw, file=file)
    t = top.tune
    controller = t.controller
    tw = here["tune"]

    if isinstance(top.study, str):
        study = load_study(base / top.study, check_registry=False)
    else:
        s_raw = dict(top.study)
        s_raw.setdefault("controllers", [controller])
        study = parse_study(s_raw, file=f"{file}: study" if file else "study", base=base,
                            check_registry=False)

    duration = study.sim.duration if t.duration is None else t.duration
    if duration > study.sim.duration:
        raise tw["duration"].error(f"must be <= {study.sim.duration}, got {duration}")
    if not _whole_periods(duration, study.sim.dt_control):
        raise tw["duration"].error(f"not a whole number of control periods "
                                   f"({study.sim.dt_control} s)")
    n_steps = t.steps
    if steps is not None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise Where(None, "--steps").error(f"must be >= 1, got {steps}")
        n_steps = steps
    seed = study.seed + 1 if t.seed is None else t.seed
    val_seed = study.seed + 2 if t.validation.seed is None else t.validation.seed
    if len({seed, val_seed, study.seed}) < 3:
        raise tw["seed"].error(f"the training ({seed}), validation ({val_seed}) and "
                               f"study ({study.seed}) seeds must differ: the test set is "
                               "held out")
    try:
        sched = Schedule(steps=n_steps, lr=t.lr, warmup=t.warmup, final_lr=t.final_lr,
                         clip=t.clip, explode=t.explode, explode_window=t.explode_window,
                         rollback=t.rollback, smooth=tuple(tuple(p) for p in t.smooth),
                         val_every=t.validation.every, checkpoint_every=t.checkpoint_every)
        objective = Objective(**dict(t.objective))
    except ConfigError as exc:
        raise tw.error(str(exc)) from None

    known = gain_names(get_controller(controller).default_gains())
    prefixes = sorted({".".join(n.split(".")[:i]) for n in known
                       for i in range(1, n.count(".") + 2)})
    fields = {}
    for name, spec in t.bounds.fields.items():
        if name not in prefixes:
            raise tw["bounds"]["fields"][name].error(
                f"unknown key;{did_you_mean(name, prefixes)} known: {', '.join(prefixes)}")
        # As given (not as parsed): the resolved config, and with it the run's hash, keeps
        # the file's numbers.
        given = raw["tune"]["bounds"]["fields"][name] or {}
        fields[name] = {k: getattr(spec, k) if _has_text(given[k]) else given[k]
                        for k in spec.model_fields_set}
    start = t.start
    if start != "default":
        start = str((base / start).resolve())
        load_gains(controller, start)  # validated now, not after the first step

    baseline = _baseline(t.baseline, tw["baseline"], budget=n_steps * t.batch,
                         every=t.validation.every * t.batch, seed=study.seed + 3)
    out = output if output is not None else t.output or f"results/tuning/{controller}"
    gains = str((base / (t.gains or f"gains/{controller}.yaml")).resolve())
    if t.remat and "remat" not in {f.name for f in dataclasses.fields(SimConfig)}:
        raise tw["remat"].error("this qbjax's rollout has no remat option")
    train_unc = parse_uncertainty(t.uncertainty, Where(file, "tune.uncertainty"),
                                   study.nominal())
    tc = TuneConfig(controller=controller, remat=t.remat, study=study, duration=duration,
                    batch=t.batch, seed=seed, schedule=sched, objective=objective,
                    ratio=t.bounds.ratio, fields=fields, start=start,
                    val_rollouts=t.validation.rollouts, val_seed=val_seed,
                    test_rollouts=t.test.rollouts or study.rollouts, baseline=baseline,
                    output=str(out), gains=gains, train_uncertainty=train_unc, source=file)
    make_space(controller, ratio=tc.ratio, fields=fields)  # bounds checked now
    return tc


def _baseline(b: BaselineSection, where: Where, *, budget: int, every: int,
              seed: int) -> Baseline:
    """``tune.baseline``: the gradient-free search and its flight budget.

    Defaults give the gradient tuner's budget (`budget` = steps * batch training flights),
    its validation points (every `every` = val_every * batch training flights), one flight
    per candidate and pycma's default population.
    """
    rollouts = budget if b.rollouts is None else b.rollouts
    if rollouts % b.batch:
        raise where["rollouts"].error(f"the budget {rollouts} is not a multiple of "
                                      f"tune.baseline.batch ({b.batch} flights per candidate)")
    try:
        return Baseline(method=b.method, popsize=b.popsize, batch=b.batch, rollouts=rollouts,
                        sigma0=b.sigma0, val_every=every if b.every is None else b.every,
                        seed=seed if b.seed is None else b.seed)
    except ConfigError as exc:
        raise where.error(str(exc)) from None


# --- Problems ----------------------------------------------------------------------------


def sim_configs(study: Study, duration: float,
                remat: bool = False) -> tuple[SimConfig, SimConfig]:
    """(tuning, evaluation) rollout configs: the study's, the first cut to `duration`."""
    from qbjax.sweep import sim_config

    full = sim_config(study)
    short = full.replace(square=dataclasses.replace(full.square, duration=duration))
    if remat:
        short = short.replace(remat=True)
    return short, full


def stream(study: Study, seed: int):
    """``sampler(start, n)``: rollouts start .. start + n - 1 of `study` drawn with `seed`."""
    f = make_sampler(study.replace(seed=seed))

    def sampler(start: int, n: int):
        return f(jnp.arange(start, start + n, dtype=jnp.int32))[0]

    return sampler


def controller_gains(controller: str, gains: str = "default"):
    """`controller`'s hand-chosen gains (``"default"``) or those of the gains file `gains`."""
    return (get_controller(controller).default_gains() if gains == "default"
            else load_gains(controller, gains))


def start_gains(tc: TuneConfig):
    """The gains the run starts from (the point z = 0 of its gain space)."""
    return controller_gains(tc.controller, tc.start)


def build_problem(tc: TuneConfig) -> Problem:
    """The `qbjax.tune.Problem` of a tuning config."""
    sim, full = sim_configs(tc.study, tc.duration, tc.remat)
    space = make_space(tc.controller, default=start_gains(tc), ratio=tc.ratio,
                            fields=tc.fields)
    return Problem(
        controller=tc.controller, space=space, objective=tc.objective, sim=sim,
        eval_sim=full, nominal=tc.study.nominal().astype(jnp.dtype(sim.dtype)),
        sampler=stream(tc.train_study, tc.seed),
        validation=stream(tc.train_study, tc.val_seed)(0, tc.val_rollouts), batch=tc.batch)


