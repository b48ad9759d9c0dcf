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

Every key is optional except ``study`` and ``tune.controller``; unknown keys, wrong types
and out-of-range values are `ConfigError`s naming the file and the field. The three scenario
streams (training, validation, test) are disjoint: their seeds must differ.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import yaml

from qbjax.config import (
    Study,
    _Ctx,
    _parse_uncertainty,
    load_gains,
    load_study,
    parse_study,
)
from qbjax.core.controllers import get_controller
from qbjax.core.rollout import SimConfig
from qbjax.errors import ConfigError
from qbjax.sampling import make_sampler
from qbjax.tune.baseline import Baseline
from qbjax.tune.gradient import Schedule, config_hash
from qbjax.tune.objective import Objective, Problem
from qbjax.tune.space import DEFAULT_RATIO, gain_names, make_space

_SCHEDULE = Schedule()
_BASELINE = Baseline()
DEFAULT_BATCH = 16  # training scenarios per step
DEFAULT_VAL_ROLLOUTS = 32  # held-out validation flights

TUNE_KEYS = (
    "controller", "duration", "steps", "batch", "seed", "lr", "warmup", "final_lr", "clip",
    "explode", "explode_window", "rollback",
    "smooth", "start", "objective", "bounds", "validation", "test", "baseline",
    "checkpoint_every", "output", "gains", "remat", "uncertainty",
)
OBJECTIVE_KEYS = tuple(f.name for f in dataclasses.fields(Objective))
VALIDATION_KEYS = ("rollouts", "every", "seed")
BASELINE_KEYS = ("method", "batch", "popsize", "sigma0", "seed", "every", "rollouts")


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
        from qbjax.config import study_to_dict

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


# --- Validation helpers ------------------------------------------------------------------


def _err(file, field, reason) -> ConfigError:
    where = f"{file}: " if file else ""
    return ConfigError(f"{where}{field}: {reason}")


def _map(raw, file, field, allowed) -> dict:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise _err(file, field, f"expected a mapping, got {type(raw).__name__}")
    unknown = [k for k in raw if k not in allowed]
    if unknown:
        raise _err(file, f"{field}.{unknown[0]}" if field else unknown[0],
                   f"unknown key; known: {', '.join(allowed)}")
    return dict(raw)


def _num(raw, file, field, *, integer=False, lo=None, hi=None, lo_open=False) -> float | int:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise _err(file, field, f"expected a number, got {raw!r}")
    if integer and (not float(raw).is_integer()):
        raise _err(file, field, f"expected an integer, got {raw!r}")
    v = int(raw) if integer else float(raw)
    if not math.isfinite(v):
        raise _err(file, field, "must be finite")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise _err(file, field, f"must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise _err(file, field, f"must be <= {hi}, got {v}")
    return v


def _str(raw, file, field) -> str:
    if not isinstance(raw, str):
        raise _err(file, field, f"expected a string, got {raw!r}")
    return raw


# --- Loading -----------------------------------------------------------------------------


def load_tune_config(path: str | os.PathLike, *, steps: int | None = None,
                     output: str | os.PathLike | None = None) -> TuneConfig:
    """Read and validate a tuning file (`steps` and `output` override it, as on the CLI)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: malformed YAML: {exc}") from None
    return parse_tune_config(raw, file=str(path), base=path.parent, steps=steps, output=output)


def parse_tune_config(raw, *, file: str | None = None, base: Path | None = None,
                      steps: int | None = None,
                      output: str | os.PathLike | None = None) -> TuneConfig:
    """Validate a tuning config given as plain data (what `load_tune_config` reads)."""
    base = Path(base) if base is not None else Path.cwd()
    top = _map(raw, file, "", ("study", "tune"))
    if "study" not in top:
        raise _err(file, "study", "required: a study file or an inline study mapping")
    if "tune" not in top:
        raise _err(file, "tune", "required: at least tune.controller")
    t = _map(top["tune"], file, "tune", TUNE_KEYS)
    if "controller" not in t:
        raise _err(file, "tune.controller", "required")
    controller = _str(t["controller"], file, "tune.controller")
    try:
        get_controller(controller)
    except ConfigError as exc:
        raise _err(file, "tune.controller", str(exc)) from None

    s_raw = top["study"]
    if isinstance(s_raw, str):
        study = load_study(base / s_raw, check_registry=False)
    elif isinstance(s_raw, Mapping):
        s_raw = dict(s_raw)
        s_raw.setdefault("controllers", [controller])
        study = parse_study(s_raw, file=f"{file}: study" if file else "study", base=base,
                            check_registry=False)
    else:
        raise _err(file, "study", f"expected a file name or a mapping, got {s_raw!r}")

    dtc = study.sim.dt_control
    duration = _num(t.get("duration", study.sim.duration), file, "tune.duration", lo=0.0,
                    lo_open=True, hi=study.sim.duration)
    if abs(round(duration / dtc) * dtc - duration) > 1e-9 * max(1.0, duration):
        raise _err(file, "tune.duration", f"not a whole number of control periods ({dtc} s)")
    n_steps = _num(t.get("steps", _SCHEDULE.steps), file, "tune.steps", integer=True, lo=1)
    if steps is not None:
        n_steps = _num(steps, None, "--steps", integer=True, lo=1)
    batch = _num(t.get("batch", DEFAULT_BATCH), file, "tune.batch", integer=True, lo=1)
    seed = _num(t.get("seed", study.seed + 1), file, "tune.seed", integer=True, lo=0,
                hi=2**31 - 1)

    smooth_raw = t.get("smooth", [list(p) for p in _SCHEDULE.smooth])
    if not isinstance(smooth_raw, Sequence) or isinstance(smooth_raw, str) or not smooth_raw:
        raise _err(file, "tune.smooth", "expected a list of [fraction, width] pairs")
    smooth = []
    for i, pair in enumerate(smooth_raw):
        if not (isinstance(pair, Sequence) and not isinstance(pair, str) and len(pair) == 2):
            raise _err(file, f"tune.smooth[{i}]", f"expected [fraction, width], got {pair!r}")
        smooth.append((_num(pair[0], file, f"tune.smooth[{i}][0]", lo=0.0, hi=1.0),
                       _num(pair[1], file, f"tune.smooth[{i}][1]", lo=0.0)))

    val = _map(t.get("validation"), file, "tune.validation", VALIDATION_KEYS)
    val_n = _num(val.get("rollouts", DEFAULT_VAL_ROLLOUTS), file, "tune.validation.rollouts",
                 integer=True, lo=1)
    val_every = _num(val.get("every", _SCHEDULE.val_every), file, "tune.validation.every",
                     integer=True, lo=1)
    val_seed = _num(val.get("seed", study.seed + 2), file, "tune.validation.seed",
                    integer=True, lo=0, hi=2**31 - 1)
    if len({seed, val_seed, study.seed}) < 3:
        raise _err(file, "tune.seed", f"the training ({seed}), validation ({val_seed}) and "
                   f"study ({study.seed}) seeds must differ: the test set is held out")
    test = _map(t.get("test"), file, "tune.test", ("rollouts",))
    test_n = _num(test.get("rollouts", study.rollouts), file, "tune.test.rollouts",
                  integer=True, lo=1)
    ck = _num(t.get("checkpoint_every", _SCHEDULE.checkpoint_every), file,
              "tune.checkpoint_every", integer=True, lo=0)

    try:
        sched = Schedule(
            steps=n_steps,
            lr=_num(t.get("lr", _SCHEDULE.lr), file, "tune.lr", lo=0.0, lo_open=True),
            warmup=_num(t.get("warmup", _SCHEDULE.warmup), file, "tune.warmup", integer=True,
                        lo=0),
            final_lr=_num(t.get("final_lr", _SCHEDULE.final_lr), file, "tune.final_lr", lo=0.0,
                          lo_open=True, hi=1.0),
            clip=_num(t.get("clip", _SCHEDULE.clip), file, "tune.clip", lo=0.0, lo_open=True),
            explode=_num(t.get("explode", _SCHEDULE.explode), file, "tune.explode", lo=0.0),
            explode_window=_num(t.get("explode_window", _SCHEDULE.explode_window), file,
                                "tune.explode_window", integer=True, lo=1),
            rollback=_num(t.get("rollback", _SCHEDULE.rollback), file, "tune.rollback", lo=0.0),
            smooth=tuple(smooth), val_every=val_every, checkpoint_every=ck)
    except ConfigError as exc:
        raise _err(file, "tune", str(exc)) from None

    o = _map(t.get("objective"), file, "tune.objective", OBJECTIVE_KEYS)
    okw = {}
    for k, v in o.items():
        okw[k] = (_str(v, file, f"tune.objective.{k}") if k == "aggregate"
                  else _num(v, file, f"tune.objective.{k}"))
    try:
        objective = Objective(**okw)
    except ConfigError as exc:
        raise _err(file, "tune.objective", str(exc)) from None

    b = _map(t.get("bounds"), file, "tune.bounds", ("ratio", "fields"))
    ratio = _num(b.get("ratio", DEFAULT_RATIO), file, "tune.bounds.ratio", lo=1.0, lo_open=True)
    known = gain_names(get_controller(controller).default_gains())
    prefixes = sorted({".".join(n.split(".")[:i]) for n in known
                       for i in range(1, n.count(".") + 2)})
    fields_raw = _map(b.get("fields"), file, "tune.bounds.fields", prefixes)
    fields = {}
    for name, spec in fields_raw.items():
        spec = _map(spec, file, f"tune.bounds.fields.{name}", ("ratio", "lo", "hi", "fixed"))
        fields[name] = spec
    start = t.get("start", "default")
    start = _str(start, file, "tune.start")
    if start != "default":
        start = str((base / start).resolve())
        load_gains(controller, start)  # validated now, not after the first step

    baseline = _parse_baseline(t.get("baseline"), file, budget=n_steps * batch,
                               every=val_every * batch, seed=study.seed + 3)

    out = output if output is not None else t.get("output", f"results/tuning/{controller}")
    out = _str(str(out) if isinstance(out, os.PathLike) else out, file, "tune.output")
    gains = t.get("gains", f"gains/{controller}.yaml")
    gains = str((base / _str(gains, file, "tune.gains")).resolve())

    remat = t.get("remat", False)
    if not isinstance(remat, bool):
        raise _err(file, "tune.remat", f"expected true or false, got {remat!r}")
    if remat and "remat" not in {f.name for f in dataclasses.fields(SimConfig)}:
        raise _err(file, "tune.remat", "this qbjax's rollout has no remat option")
    train_unc = _parse_uncertainty(t.get("uncertainty"), _Ctx(file, "tune.uncertainty"),
                                   study.nominal())
    tc = TuneConfig(controller=controller, remat=remat, study=study, duration=duration,
                    batch=batch, seed=seed, schedule=sched, objective=objective, ratio=ratio,
                    fields=fields, start=start, val_rollouts=val_n, val_seed=val_seed,
                    test_rollouts=test_n, baseline=baseline, output=out, gains=gains,
                    train_uncertainty=train_unc, source=file)
    make_space(controller, ratio=ratio, fields=fields)  # bounds checked now
    return tc


def _parse_baseline(raw, file, *, budget: int, every: int, seed: int) -> Baseline:
    """``tune.baseline``: the gradient-free search and its flight budget.

    Defaults give the gradient tuner's budget (`budget` = steps * batch training flights),
    its validation points (every `every` = val_every * batch training flights), one flight
    per candidate and pycma's default population.
    """
    bl = _map(raw, file, "tune.baseline", BASELINE_KEYS)
    method = _str(bl.get("method", _BASELINE.method), file, "tune.baseline.method")
    if method not in ("cmaes", "random"):
        raise _err(file, "tune.baseline.method", f"must be cmaes or random, got {method!r}")
    popsize = _num(bl.get("popsize", _BASELINE.popsize), file, "tune.baseline.popsize",
                   integer=True, lo=0)
    if popsize and popsize < 3:
        raise _err(file, "tune.baseline.popsize", f"0 (pycma's default) or >= 3, got {popsize}")
    per = _num(bl.get("batch", _BASELINE.batch), file, "tune.baseline.batch", integer=True, lo=1)
    rollouts = _num(bl.get("rollouts", budget), file, "tune.baseline.rollouts", integer=True,
                    lo=1)
    if rollouts % per:
        raise _err(file, "tune.baseline.rollouts", f"the budget {rollouts} is not a multiple "
                   f"of tune.baseline.batch ({per} flights per candidate)")
    try:
        return Baseline(
            method=method, popsize=popsize, batch=per, rollouts=rollouts,
            sigma0=_num(bl.get("sigma0", _BASELINE.sigma0), file, "tune.baseline.sigma0", lo=0.0,
                        lo_open=True),
            val_every=_num(bl.get("every", every), file, "tune.baseline.every", integer=True,
                           lo=1),
            seed=_num(bl.get("seed", seed), file, "tune.baseline.seed", integer=True, lo=0,
                      hi=2**31 - 1))
    except ConfigError as exc:
        raise _err(file, "tune.baseline", str(exc)) from None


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


