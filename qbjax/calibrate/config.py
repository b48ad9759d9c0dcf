"""The calibration file, the preset and studies it generates, and the `Problem` it describes.

A calibration file names the study whose world is calibrated (its noise and disturbance
sections say which terms exist; the fitted parameters say which of their values are
free), and the fit's settings::

    study: noise.yaml              # path relative to this file, or an inline study mapping
    calibrate:
      controller: smc              # the flights fitted (their table rows), and who flies
      gains: default               # the controller's hand-chosen defaults, or a gains file
      tables: [4-1, 4-2, 4-3]      # the flight tables fitted (usable constant-reference
                                   # entries of `controller` only; the rest is held out)
      duration: 75.0               # flight [s]: the fitted windows end at 75 s
      steps: 60                    # gradient steps
      batch: 8                     # fresh rollouts per step
      seed: 4101                   # the calibration's scenario stream
      lr: 0.1                      # peak Adam step in the unconstrained space
      warmup: 3
      final_lr: 0.1
      clip: 1.0
      average: 0.25                # result: mean of the last quarter of the iterates
      weights: {variance: 1.0, offset: 0.25, prior: 0.02}
      params:                      # name: the study keys it sets, how, bounds, prior
        turb_xy: {keys: [disturbance.turb_force_sigma_x, disturbance.turb_force_sigma_y],
                  kind: value, init: 0.05, lo: 1.0e-3, hi: 2.0, unit: m/s^2,
                  prior: {median: 0.05, log_sd: 2.0}}
        bias_z: {keys: [noise.z.bias], kind: std, init: 0.003, lo: 1.0e-4, hi: 0.05}
      checkpoint_every: 5
      output: results/calibration  # relative to the working directory (--out overrides)
      preset: presets/flight.yaml  # the calibrated world (relative to this file)
      studies:                     # studies generated from the preset (relative to this file)
        - {base: noise.yaml, name: flight, file: flight.yaml, controllers: [flc, smc]}
      report: {rollouts: 200}      # flights per controller and world in the report

Every key is optional except ``study``, ``calibrate.controller`` and
``calibrate.params``. The file's form is `qbjax.calibrate.schema.CalibFile` (on
`qbjax.study.base`, as the study's and the tuning file's); unknown keys, wrong types,
infinite values, bad bounds, unknown study keys and correlation times outside 0.01..10 s
are `ConfigError`s naming the file and the field, raised before anything is written.

The preset holds the study's ``noise:`` and ``disturbance:`` sections with the fitted
values in place (a ``std`` parameter as ``{dist: normal, mean: 0, std: value}``); a
generated study is its base study with those two sections replaced by the preset's.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import yaml

from qbjax import atomic
from qbjax.calibrate.fit import Problem, Schedule
from qbjax.calibrate.flight_tests import TABLES, FlightTests
from qbjax.calibrate.loss import Weights, flight_targets
from qbjax.calibrate.schema import CalibFile, ParamSection
from qbjax.calibrate.world import LEAVES, CalibParam, Space
from qbjax.errors import ConfigError
from qbjax.study import Study, load_gains, parse_study
from qbjax.study.base import Where, did_you_mean, load_yaml, validate
from qbjax.tune.config import controller_gains, sim_configs, stream


@dataclasses.dataclass(frozen=True)
class StudyGen:
    base: str  # absolute path of the base study
    name: str
    file: str  # absolute path of the generated study
    controllers: tuple[str, ...] | None


@dataclasses.dataclass(frozen=True)
class CalibConfig:
    """A validated calibration file (module docstring)."""

    study_raw: dict
    study_base: str
    study: Study
    controller: str
    gains: str
    tables: tuple[str, ...]
    duration: float
    batch: int
    seed: int
    schedule: Schedule
    weights: Weights
    space: Space
    output: str
    preset: str
    studies: tuple[StudyGen, ...]
    report_rollouts: int
    source: str | None = None

    def resolved(self) -> dict[str, Any]:
        return {
            "study": self.study.resolved(),
            "calibrate": {
                "controller": self.controller, "gains": self.gains,
                "tables": list(self.tables), "duration": self.duration, "batch": self.batch,
                "seed": self.seed, **dataclasses.asdict(self.schedule),
                "weights": dataclasses.asdict(self.weights),
                "params": {p.name: {"keys": list(p.keys), "kind": p.kind, "init": p.init,
                                    "lo": p.lo, "hi": p.hi, "unit": p.unit,
                                    "prior": None if p.prior_median is None else
                                    {"median": p.prior_median, "log_sd": p.prior_log_sd}}
                           for p in self.space.params},
                "output": self.output, "preset": self.preset,
                "report": {"rollouts": self.report_rollouts},
            },
        }

    def run_hash(self) -> str:
        """Hash of what determines the run's steps (a resume must match it)."""
        r = self.resolved()
        c = {k: v for k, v in r["calibrate"].items() if k not in ("output", "preset",
                                                                  "report")}
        blob = json.dumps({"study": r["study"], "calibrate": c}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def load_calib_config(path: str | os.PathLike, *, steps: int | None = None,
                      output: str | os.PathLike | None = None,
                      gains: str | None = None) -> CalibConfig:
    """Read and validate a calibration file (`steps`, `output` and `gains` override it;
    a `gains` file is relative to the working directory)."""
    path = Path(path)
    raw = load_yaml(path)
    if gains is not None and isinstance(raw, Mapping) and isinstance(raw.get("calibrate"),
                                                                     Mapping):
        raw = dict(raw)
        raw["calibrate"] = dict(raw["calibrate"])
        raw["calibrate"]["gains"] = (gains if gains == "default"
                                     else str(Path(gains).resolve()))
    return parse_calib_config(raw, file=str(path), base=path.parent, steps=steps,
                              output=output)


def _set_key(raw: dict, key: str, value) -> None:
    """Set a dotted study key (``noise.x.sigma``, ``disturbance.wind_x``) in raw data."""
    parts = key.split(".")
    d = raw
    for p in parts[:-1]:
        if not isinstance(d.get(p), Mapping):
            d[p] = {} if d.get(p) is None else d[p]
        d[p] = dict(d[p])
        d = d[p]
    d[parts[-1]] = value


def _param(name: str, p: ParamSection, where: Where) -> CalibParam:
    for i, k in enumerate(p.keys):
        if k not in LEAVES:
            raise Where(where.file, f"{where.field}.keys[{i}]").error(
                f"{k!r} is no calibratable study key;{did_you_mean(k, sorted(LEAVES))} "
                f"known: {', '.join(sorted(LEAVES))}")
    prior = p.prior
    return CalibParam(name=name, keys=tuple(p.keys), kind=p.kind, init=p.init, lo=p.lo,
                      hi=p.hi, prior_median=None if prior is None else prior.median,
                      prior_log_sd=1.0 if prior is None else prior.log_sd, unit=p.unit)


def parse_calib_config(raw, *, file: str | None = None, base: Path | None = None,
                       steps: int | None = None,
                       output: str | os.PathLike | None = None) -> CalibConfig:
    """Validate a calibration config given as plain data."""
    base = Path(base) if base is not None else Path.cwd()
    cw = Where(file, "calibrate")
    top = validate(CalibFile, raw, file=file)
    c = top.calibrate
    controller = c.controller

    if isinstance(top.study, str):
        spath = (base / top.study).resolve()
        study_raw = load_yaml(spath) or {}
        study_base = spath.parent
        sfile = str(spath)
    else:
        study_raw, study_base, sfile = dict(top.study), base.resolve(), f"{file}: study"
    study_raw = dict(study_raw)
    study_raw.setdefault("controllers", [controller])
    study = parse_study(study_raw, file=sfile, base=study_base, check_registry=False)

    gains = c.gains
    if gains != "default":
        gains = str((base / gains).resolve())
        load_gains(controller, gains)  # refused now, not after compiling
    for i, t in enumerate(c.tables):
        if t not in TABLES:
            raise Where(file, f"calibrate.tables[{i}]").error(
                f"unknown table {t!r}; known: {', '.join(TABLES)}")
    dtc = study.sim.dt_control
    duration = min(75.0, study.sim.duration) if c.duration is None else c.duration
    if duration > study.sim.duration:
        raise cw["duration"].error(f"must be <= {study.sim.duration}, got {duration}")
    if abs(round(duration / dtc) * dtc - duration) > 1e-9 * max(1.0, duration):
        raise cw["duration"].error(f"not a whole number of control periods ({dtc} s)")
    n_steps = c.steps
    if steps is not None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise Where(None, "--steps").error(f"must be >= 1, got {steps}")
        n_steps = steps
    seed = study.seed + 101 if c.seed is None else c.seed
    if seed == study.seed:
        raise cw["seed"].error(f"must differ from the study's seed ({seed}): the report "
                               "flies the study's own scenarios, held out from the fit")
    try:
        sched = Schedule(steps=n_steps, lr=c.lr, warmup=c.warmup, final_lr=c.final_lr,
                         clip=c.clip, average=c.average, checkpoint_every=c.checkpoint_every)
    except ConfigError as exc:
        raise cw.error(str(exc)) from None
    try:
        weights = Weights(**{k: getattr(c.weights, k) for k in c.weights.model_fields_set})
    except ConfigError as exc:
        raise cw["weights"].error(str(exc)) from None
    params = tuple(_param(name, p, cw["params"][name]) for name, p in c.params.items())
    try:
        space = Space(params)
    except ConfigError as exc:
        raise cw["params"].error(str(exc)) from None
    out = output if output is not None else c.output
    preset = str((base / c.preset).resolve())
    gens = []
    for i, g in enumerate(c.studies):
        bpath = (base / g.base).resolve()
        if not bpath.is_file():
            raise Where(file, f"calibrate.studies[{i}].base").error(f"no such file: {bpath}")
        gens.append(StudyGen(str(bpath), g.name, str((base / g.file).resolve()),
                             None if g.controllers is None else tuple(g.controllers)))
    cc = CalibConfig(study_raw=study_raw, study_base=str(study_base), study=study,
                     controller=controller, gains=gains, tables=tuple(c.tables),
                     duration=duration, batch=c.batch, seed=seed, schedule=sched,
                     weights=weights, space=space, output=str(out), preset=preset,
                     studies=tuple(gens), report_rollouts=c.report.rollouts, source=file)
    unit_study(cc)  # every key is checked against the study format now
    return cc


# --- Studies of a calibration ------------------------------------------------------------


def _study_with(cc: CalibConfig, values: Mapping[str, float], unit: bool) -> dict:
    raw = copy.deepcopy(cc.study_raw)
    for p in cc.space.params:
        v = values[p.name]
        for k in p.keys:
            if p.kind == "std":
                _set_key(raw, k, {"dist": "normal", "mean": 0.0, "std": 1.0 if unit else v})
            else:
                _set_key(raw, k, float(v))
    return raw


def unit_study(cc: CalibConfig) -> Study:
    """The study the calibration samples from: fitted ``std`` factors ~ N(0, 1), fitted
    values at their starting values (both then set by the loss)."""
    raw = _study_with(cc, {p.name: p.init for p in cc.space.params}, unit=True)
    f = f"{cc.source}: calibrate.params (in the study)" if cc.source else "calibrate.params"
    return parse_study(raw, file=f, base=Path(cc.study_base), check_registry=False)


def calibrated_study(cc: CalibConfig, values: Mapping[str, float]) -> Study:
    """The calibration's study with the fitted values in place."""
    raw = _study_with(cc, values, unit=False)
    return parse_study(raw, file=cc.source, base=Path(cc.study_base), check_registry=False)


def preset_sections(cc: CalibConfig, values: Mapping[str, float]) -> dict[str, Any]:
    """The preset: the study's noise and disturbance sections with the fitted values."""
    raw = _study_with(cc, values, unit=False)
    return {"noise": copy.deepcopy(raw.get("noise") or {}),
            "disturbance": copy.deepcopy(raw.get("disturbance") or {})}


def _dump(data, header: str) -> str:
    lines = "".join(f"# {ln}\n" if ln else "#\n" for ln in header.splitlines())
    return lines + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=96)


def write_preset(path: str | os.PathLike, sections: Mapping[str, Any], header: str) -> None:
    atomic.write_text(_dump(dict(sections), header), path)


def generate_study(gen: StudyGen, sections: Mapping[str, Any], preset_path: str,
                   header: str) -> dict:
    """`gen`'s base study with its noise and disturbance sections replaced by the preset's;
    written to ``gen.file`` and returned (validated first: nothing is written if it fails).
    """
    from qbjax.atomic import write as _atomic

    raw = dict(load_yaml(Path(gen.base)) or {})
    base_study = parse_study(copy.deepcopy(raw), file=gen.base, base=Path(gen.base).parent)
    raw["name"] = gen.name
    raw["output"] = f"results/{gen.name}"
    # Gains per world: the study flies the gains tuned in its own world, gains_<preset>/
    # beside the base study. A controller not tuned there yet flies what the base study
    # flies (its calm-tuned gains), named as an explicit `gains:` so the file says so.
    raw["gains_dir"] = f"gains_{Path(preset_path).stem}"
    if gen.controllers is not None:
        raw["controllers"] = list(gen.controllers)
    raw["noise"] = copy.deepcopy(dict(sections["noise"]))
    raw["disturbance"] = copy.deepcopy(dict(sections["disturbance"]))
    study = parse_study(raw, file=gen.file, base=Path(gen.file).parent)
    world = Path(gen.base).parent / raw["gains_dir"]
    entries = []
    listed = raw.get("controllers") or [spec.name for spec in study.controllers]
    for entry, spec in zip(listed, study.controllers, strict=True):
        calm = base_study.gains_path(spec)
        if spec.gains is None and not (world / f"{spec.name}.yaml").is_file() and calm:
            entry = dict(entry) if isinstance(entry, Mapping) else {"name": entry}
            entry["gains"] = os.path.relpath(calm, Path(gen.file).parent)
        entries.append(entry)
    if entries:
        raw["controllers"] = entries
        parse_study(raw, file=gen.file, base=Path(gen.file).parent)
    rel = os.path.relpath(preset_path, Path(gen.file).parent)
    base_rel = os.path.relpath(gen.base, Path(gen.file).parent)
    text = _dump(raw, f"{header}\nGenerated by `qbjax calibrate` from {base_rel} and {rel}: "
                 "the base study's\nnoise and disturbance sections replaced by the "
                 "calibrated world's. Rerun the\ncalibration (or edit the preset and "
                 "regenerate) rather than edit this file.")
    _atomic(gen.file, lambda p: Path(p).write_text(text))
    return raw


def build_problem(cc: CalibConfig, ft: FlightTests) -> Problem:
    """The `qbjax.calibrate.Problem` of a calibration config."""
    study = unit_study(cc)
    sim, _ = sim_configs(study, cc.duration)
    targets = flight_targets(ft, [cc.controller], cc.tables, until=cc.duration)
    return Problem(controller=cc.controller, gains=controller_gains(cc.controller, cc.gains),
                   nominal=study.nominal().astype(jnp.dtype(sim.dtype)), sim=sim,
                   space=cc.space, targets=targets, weights=cc.weights,
                   sampler=stream(study, cc.seed), batch=cc.batch)
