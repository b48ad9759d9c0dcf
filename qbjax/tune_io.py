"""Tuning configs, results folders and held-out comparisons (host side of `qbjax.tune`).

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

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import yaml

from qbjax import tune
from qbjax.core.controllers import get_controller
from qbjax.core.rollout import SimConfig
from qbjax.errors import ConfigError
from qbjax.study import (
    Study,
    Where,
    load_gains,
    load_study,
    parse_study,
    parse_uncertainty,
    save_gains,
)
from qbjax.study.sampling import make_sampler

TUNE_KEYS = (
    "controller", "duration", "steps", "batch", "seed", "lr", "warmup", "final_lr", "clip",
    "explode", "explode_window", "rollback",
    "smooth", "start", "objective", "bounds", "validation", "test", "baseline",
    "checkpoint_every", "output", "gains", "remat", "uncertainty",
)
OBJECTIVE_KEYS = tuple(f.name for f in dataclasses.fields(tune.Objective))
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
    schedule: tune.Schedule
    objective: tune.Objective
    ratio: float
    fields: dict[str, dict[str, Any]]
    start: str
    val_rollouts: int
    val_seed: int
    test_rollouts: int
    baseline: tune.Baseline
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
        return tune.config_hash(r)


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
    n_steps = _num(t.get("steps", 60), file, "tune.steps", integer=True, lo=1)
    if steps is not None:
        n_steps = _num(steps, None, "--steps", integer=True, lo=1)
    batch = _num(t.get("batch", 16), file, "tune.batch", integer=True, lo=1)
    seed = _num(t.get("seed", study.seed + 1), file, "tune.seed", integer=True, lo=0,
                hi=2**31 - 1)

    smooth_raw = t.get("smooth", [list(p) for p in tune.Schedule().smooth])
    if not isinstance(smooth_raw, Sequence) or isinstance(smooth_raw, str) or not smooth_raw:
        raise _err(file, "tune.smooth", "expected a list of [fraction, width] pairs")
    smooth = []
    for i, pair in enumerate(smooth_raw):
        if not (isinstance(pair, Sequence) and not isinstance(pair, str) and len(pair) == 2):
            raise _err(file, f"tune.smooth[{i}]", f"expected [fraction, width], got {pair!r}")
        smooth.append((_num(pair[0], file, f"tune.smooth[{i}][0]", lo=0.0, hi=1.0),
                       _num(pair[1], file, f"tune.smooth[{i}][1]", lo=0.0)))

    val = _map(t.get("validation"), file, "tune.validation", VALIDATION_KEYS)
    val_n = _num(val.get("rollouts", 32), file, "tune.validation.rollouts", integer=True, lo=1)
    val_every = _num(val.get("every", 5), file, "tune.validation.every", integer=True, lo=1)
    val_seed = _num(val.get("seed", study.seed + 2), file, "tune.validation.seed",
                    integer=True, lo=0, hi=2**31 - 1)
    if len({seed, val_seed, study.seed}) < 3:
        raise _err(file, "tune.seed", f"the training ({seed}), validation ({val_seed}) and "
                   f"study ({study.seed}) seeds must differ: the test set is held out")
    test = _map(t.get("test"), file, "tune.test", ("rollouts",))
    test_n = _num(test.get("rollouts", study.rollouts), file, "tune.test.rollouts",
                  integer=True, lo=1)
    ck = _num(t.get("checkpoint_every", 5), file, "tune.checkpoint_every", integer=True, lo=0)

    try:
        sched = tune.Schedule(
            steps=n_steps,
            lr=_num(t.get("lr", 0.08), file, "tune.lr", lo=0.0, lo_open=True),
            warmup=_num(t.get("warmup", 5), file, "tune.warmup", integer=True, lo=0),
            final_lr=_num(t.get("final_lr", 0.1), file, "tune.final_lr", lo=0.0, lo_open=True,
                          hi=1.0),
            clip=_num(t.get("clip", 1.0), file, "tune.clip", lo=0.0, lo_open=True),
            explode=_num(t.get("explode", 100.0), file, "tune.explode", lo=0.0),
            explode_window=_num(t.get("explode_window", 10), file, "tune.explode_window",
                                integer=True, lo=1),
            rollback=_num(t.get("rollback", 0.5), file, "tune.rollback", lo=0.0),
            smooth=tuple(smooth), val_every=val_every, checkpoint_every=ck)
    except ConfigError as exc:
        raise _err(file, "tune", str(exc)) from None

    o = _map(t.get("objective"), file, "tune.objective", OBJECTIVE_KEYS)
    okw = {}
    for k, v in o.items():
        okw[k] = (_str(v, file, f"tune.objective.{k}") if k == "aggregate"
                  else _num(v, file, f"tune.objective.{k}"))
    try:
        objective = tune.Objective(**okw)
    except ConfigError as exc:
        raise _err(file, "tune.objective", str(exc)) from None

    b = _map(t.get("bounds"), file, "tune.bounds", ("ratio", "fields"))
    ratio = _num(b.get("ratio", 10.0), file, "tune.bounds.ratio", lo=1.0, lo_open=True)
    known = tune.gain_names(get_controller(controller).default_gains())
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
    train_unc = parse_uncertainty(t.get("uncertainty"), Where(file, "tune.uncertainty"),
                                   study.nominal())
    tc = TuneConfig(controller=controller, remat=remat, study=study, duration=duration,
                    batch=batch, seed=seed, schedule=sched, objective=objective, ratio=ratio,
                    fields=fields, start=start, val_rollouts=val_n, val_seed=val_seed,
                    test_rollouts=test_n, baseline=baseline, output=out, gains=gains,
                    train_uncertainty=train_unc, source=file)
    tune.make_space(controller, ratio=ratio, fields=fields)  # bounds checked now
    return tc


def _parse_baseline(raw, file, *, budget: int, every: int, seed: int) -> tune.Baseline:
    """``tune.baseline``: the gradient-free search and its flight budget.

    Defaults give the gradient tuner's budget (`budget` = steps * batch training flights),
    its validation points (every `every` = val_every * batch training flights), one flight
    per candidate and pycma's default population.
    """
    bl = _map(raw, file, "tune.baseline", BASELINE_KEYS)
    method = _str(bl.get("method", "cmaes"), file, "tune.baseline.method")
    if method not in ("cmaes", "random"):
        raise _err(file, "tune.baseline.method", f"must be cmaes or random, got {method!r}")
    popsize = _num(bl.get("popsize", 0), file, "tune.baseline.popsize", integer=True, lo=0)
    if popsize and popsize < 3:
        raise _err(file, "tune.baseline.popsize", f"0 (pycma's default) or >= 3, got {popsize}")
    per = _num(bl.get("batch", 1), file, "tune.baseline.batch", integer=True, lo=1)
    rollouts = _num(bl.get("rollouts", budget), file, "tune.baseline.rollouts", integer=True,
                    lo=1)
    if rollouts % per:
        raise _err(file, "tune.baseline.rollouts", f"the budget {rollouts} is not a multiple "
                   f"of tune.baseline.batch ({per} flights per candidate)")
    try:
        return tune.Baseline(
            method=method, popsize=popsize, batch=per, rollouts=rollouts,
            sigma0=_num(bl.get("sigma0", 0.5), file, "tune.baseline.sigma0", lo=0.0,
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


def start_gains(tc: TuneConfig):
    """The gains the run starts from (the point z = 0 of its gain space)."""
    if tc.start == "default":
        return get_controller(tc.controller).default_gains()
    return load_gains(tc.controller, tc.start)


def build_problem(tc: TuneConfig) -> tune.Problem:
    """The `qbjax.tune.Problem` of a tuning config."""
    sim, full = sim_configs(tc.study, tc.duration, tc.remat)
    space = tune.make_space(tc.controller, default=start_gains(tc), ratio=tc.ratio,
                            fields=tc.fields)
    return tune.Problem(
        controller=tc.controller, space=space, objective=tc.objective, sim=sim,
        eval_sim=full, nominal=tc.study.nominal().astype(jnp.dtype(sim.dtype)),
        sampler=stream(tc.train_study, tc.seed),
        validation=stream(tc.train_study, tc.val_seed)(0, tc.val_rollouts), batch=tc.batch)


def heldout_scenarios(tc: TuneConfig, n: int | None = None):
    """The held-out test set: the study's own rollouts 0 .. n - 1 (what a sweep flies)."""
    return stream(tc.study, tc.study.seed)(0, n or tc.test_rollouts)


# --- Results -----------------------------------------------------------------------------


def history_frame(history: Sequence[Mapping[str, Any]], controller: str,
                  method: str) -> pd.DataFrame:
    """The history rows as a dataframe, with the controller and the method as columns."""
    df = pd.DataFrame(list(history))
    df.insert(0, "method", method)
    df.insert(0, "controller", controller)
    return df


def write_history(df: pd.DataFrame, folder: str | os.PathLike, stem: str) -> None:
    from qbjax.atomic import write_csv, write_parquet

    folder = Path(folder)
    write_parquet(df, folder / f"{stem}.parquet")
    write_csv(df, folder / f"{stem}.csv")


def write_gains(tc: TuneConfig, gains, path: str | os.PathLike, meta: Mapping[str, Any]):
    return save_gains(tc.controller, jax.device_get(gains), path, meta=dict(meta))


def heldout_table(tc: TuneConfig, problem: tune.Problem, candidates: Mapping[str, Any],
                  scenarios=None, chunk: int = 100) -> pd.DataFrame:
    """Per-rollout metrics of each candidate's gains on the held-out test set (true laws).

    Args:
        tc: the tuning config.
        problem: its problem (for the evaluation config and the objective).
        candidates: label -> gains pytree (e.g. "default", "tuned", "baseline").
        scenarios: the test batch (`heldout_scenarios` if None).
        chunk: rollouts per compiled call.

    Returns:
        One row per (candidate, scenario): rmse, max_err, effort, crashed, cost, ...
    """
    sc = heldout_scenarios(tc) if scenarios is None else scenarios
    n = int(sc.init.shape[0])
    rows = []
    for label, gains in candidates.items():
        parts = []
        for s in range(0, n, chunk):
            sub = jax.tree.map(lambda v, s=s: v[s:s + chunk], sc)
            parts.append(tune.evaluate(problem, gains, sub))
        res = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        df = pd.DataFrame({
            "controller": tc.controller, "gains": label, "scenario": np.arange(n),
            "rmse": res["rmse"].astype(np.float64), "max_err": res["max_err"].astype(float),
            "max_tilt": res["max_tilt"].astype(float), "rate_rms": res["rate_rms"].astype(float),
            "effort": res["effort"].astype(float), "crashed": res["crashed"].astype(bool),
            "crash_time": res["crash_time"].astype(float),
            "flight_time": res["flight_time"].astype(float),
            "pf_rmse": res["pf_rmse"].astype(float), "cost": res["cost"].astype(float),
        })
        rows.append(df)
    return pd.concat(rows, ignore_index=True)


def compare(heldout: pd.DataFrame, a: str = "default", b: str = "tuned", *,
            confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0) -> dict:
    """Paired comparison of two candidates on the same held-out scenarios.

    RMSE statistics follow `qbjax.stats`: means over crash-free rollouts, each with a
    bootstrap interval; the difference b - a over the scenarios both flew crash-free, with a
    paired bootstrap interval (scenarios resampled together). Crash rates carry Wilson
    intervals; their paired difference a bootstrap interval over all scenarios.
    """
    from qbjax.stats import paired_bootstrap, wilson_interval

    A = heldout[heldout["gains"] == a].sort_values("scenario")
    B = heldout[heldout["gains"] == b].sort_values("scenario")
    if not np.array_equal(A["scenario"].to_numpy(), B["scenario"].to_numpy()):
        raise ValueError("the two candidates must fly the same scenarios")
    n = len(A)
    ra, rb = A["rmse"].to_numpy(), B["rmse"].to_numpy()
    ca, cb = A["crashed"].to_numpy(), B["crashed"].to_numpy()
    oka, okb = ~ca, ~cb
    both = oka & okb
    costa, costb = A["cost"].to_numpy(), B["cost"].to_numpy()
    ci = paired_bootstrap({
        "rmse_a": (ra, oka.astype(float)), "rmse_b": (rb, okb.astype(float)),
        "d_rmse": (rb - ra, both.astype(float)),
        "d_crash": (cb.astype(float) - ca.astype(float), np.ones(n)),
        "cost_a": (costa, np.ones(n)), "cost_b": (costb, np.ones(n)),
        "d_cost": (costb - costa, np.ones(n)),
    }, confidence=confidence, n_resamples=n_resamples, rng=seed)
    wa, wb = wilson_interval(int(ca.sum()), n, confidence), wilson_interval(int(cb.sum()), n,
                                                                           confidence)
    mean = lambda x, w: float(np.sum(x * w) / np.sum(w)) if np.sum(w) else math.nan  # noqa: E731
    return {
        "n": n, "a": a, "b": b,
        "rmse_a": mean(ra, oka), "rmse_a_lo": ci["rmse_a"][0], "rmse_a_hi": ci["rmse_a"][1],
        "rmse_b": mean(rb, okb), "rmse_b_lo": ci["rmse_b"][0], "rmse_b_hi": ci["rmse_b"][1],
        "d_rmse": mean(rb - ra, both), "d_rmse_lo": ci["d_rmse"][0],
        "d_rmse_hi": ci["d_rmse"][1], "n_both_crash_free": int(both.sum()),
        "crash_a": float(ca.mean()), "crash_a_lo": wa[0], "crash_a_hi": wa[1],
        "crash_b": float(cb.mean()), "crash_b_lo": wb[0], "crash_b_hi": wb[1],
        "d_crash": float(cb.mean() - ca.mean()), "d_crash_lo": ci["d_crash"][0],
        "d_crash_hi": ci["d_crash"][1],
        "cost_a": float(costa.mean()), "cost_b": float(costb.mean()),
        "d_cost": float((costb - costa).mean()), "d_cost_lo": ci["d_cost"][0],
        "d_cost_hi": ci["d_cost"][1],
        "b_better_rmse": float(np.mean(rb[both] < ra[both])) if both.any() else math.nan,
    }


def rollouts_to_reach(history: pd.DataFrame, target: float) -> float:
    """Training rollouts after which the validated loss first reaches `target` (NaN: never)."""
    v = history.dropna(subset=["val_loss"])
    hit = v[v["val_loss"] <= target]
    return float(hit["rollouts"].iloc[0]) if len(hit) else math.nan
