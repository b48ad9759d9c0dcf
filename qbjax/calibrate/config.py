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
``calibrate.params``; unknown keys, wrong types, bad bounds, unknown study keys and
correlation times outside 0.01..10 s are `ConfigError`s naming the file and the field,
raised before anything is written.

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

from qbjax.calibrate.fit import Problem, Schedule
from qbjax.calibrate.flight_tests import TABLES, FlightTests
from qbjax.calibrate.loss import Weights, flight_targets
from qbjax.calibrate.world import KINDS, LEAVES, CalibParam, Space
from qbjax.config import Study, _read_yaml, load_gains, parse_study
from qbjax.core.controllers import get_controller
from qbjax.errors import ConfigError
from qbjax.tune.config import _err, _map, _num, _str, controller_gains, sim_configs, stream

CALIB_KEYS = ("controller", "gains", "tables", "duration", "steps", "batch", "seed", "lr",
              "warmup", "final_lr", "clip", "average", "weights", "params",
              "checkpoint_every", "output", "preset", "studies", "report")
PARAM_KEYS = ("keys", "kind", "init", "lo", "hi", "prior", "unit")
STUDY_GEN_KEYS = ("base", "name", "file", "controllers")
TAU_KEYS = ("disturbance.turb_force_tau", "disturbance.turb_torque_tau",
            "disturbance.rotor_noise_tau")
TAU_BOUNDS = (0.01, 10.0)
_SCHEDULE = Schedule()
DEFAULT_BATCH = Problem.batch  # rollouts per step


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
    raw = _read_yaml(path)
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


def _parse_param(name, spec, file) -> CalibParam:
    f = f"calibrate.params.{name}"
    s = _map(spec, file, f, PARAM_KEYS)
    for k in ("keys", "init", "lo", "hi"):
        if k not in s:
            raise _err(file, f"{f}.{k}", "required")
    keys = s["keys"]
    if isinstance(keys, str):
        keys = [keys]
    if not isinstance(keys, list) or not keys:
        raise _err(file, f"{f}.keys", "expected a study key or a non-empty list of them")
    keys = tuple(_str(k, file, f"{f}.keys[{i}]") for i, k in enumerate(keys))
    for i, k in enumerate(keys):
        if k not in LEAVES:
            raise _err(file, f"{f}.keys[{i}]", f"{k!r} is no calibratable study key; known: "
                       f"{', '.join(sorted(LEAVES))}")
    kind = _str(s.get("kind", "value"), file, f"{f}.kind")
    if kind not in KINDS:
        raise _err(file, f"{f}.kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    init = _num(s["init"], file, f"{f}.init", lo=0.0, lo_open=True)
    lo = _num(s["lo"], file, f"{f}.lo", lo=0.0, lo_open=True)
    hi = _num(s["hi"], file, f"{f}.hi", lo=0.0, lo_open=True)
    if not lo < init < hi:
        raise _err(file, f, f"need lo < init < hi, got lo={lo}, init={init}, hi={hi}")
    if any(k in TAU_KEYS for k in keys):
        if kind != "value":
            raise _err(file, f"{f}.kind", "a correlation time is a value, not a std")
        if lo < TAU_BOUNDS[0] or hi > TAU_BOUNDS[1]:
            raise _err(file, f, f"a correlation time's bounds must lie within "
                       f"{TAU_BOUNDS[0]}..{TAU_BOUNDS[1]} s, got {lo}..{hi}")
    prior = _map(s.get("prior"), file, f"{f}.prior", ("median", "log_sd"))
    med = None
    if prior:
        if "median" not in prior:
            raise _err(file, f"{f}.prior.median", "required for a prior")
        med = _num(prior["median"], file, f"{f}.prior.median", lo=0.0, lo_open=True)
    log_sd = _num(prior.get("log_sd", 1.0), file, f"{f}.prior.log_sd", lo=0.0, lo_open=True)
    unit = _str(s.get("unit", ""), file, f"{f}.unit")
    return CalibParam(name=name, keys=keys, kind=kind, init=init, lo=lo, hi=hi,
                          prior_median=med, prior_log_sd=log_sd, unit=unit)


def parse_calib_config(raw, *, file: str | None = None, base: Path | None = None,
                       steps: int | None = None,
                       output: str | os.PathLike | None = None) -> CalibConfig:
    """Validate a calibration config given as plain data."""
    base = Path(base) if base is not None else Path.cwd()
    top = _map(raw, file, "", ("study", "calibrate"))
    if "study" not in top:
        raise _err(file, "study", "required: a study file or an inline study mapping")
    c = _map(top.get("calibrate"), file, "calibrate", CALIB_KEYS)
    if "controller" not in c:
        raise _err(file, "calibrate.controller", "required")
    controller = _str(c["controller"], file, "calibrate.controller")
    try:
        get_controller(controller)
    except ConfigError as exc:
        raise _err(file, "calibrate.controller", str(exc)) from None

    s_raw = top["study"]
    if isinstance(s_raw, str):
        spath = (base / s_raw).resolve()
        study_raw = _read_yaml(spath) or {}
        study_base = spath.parent
        sfile = str(spath)
    elif isinstance(s_raw, Mapping):
        study_raw, study_base, sfile = dict(s_raw), base.resolve(), f"{file}: study"
    else:
        raise _err(file, "study", f"expected a file name or a mapping, got {s_raw!r}")
    study_raw = dict(study_raw)
    study_raw.setdefault("controllers", [controller])
    study = parse_study(study_raw, file=sfile, base=study_base, check_registry=False)

    gains = _str(c.get("gains", "default"), file, "calibrate.gains")
    if gains != "default":
        gains = str((base / gains).resolve())
        load_gains(controller, gains)  # refused now, not after compiling
    tables = c.get("tables", ["4-1", "4-2", "4-3"])
    if not isinstance(tables, list) or not tables:
        raise _err(file, "calibrate.tables", "expected a non-empty list of table names")
    for i, t in enumerate(tables):
        if t not in TABLES:
            raise _err(file, f"calibrate.tables[{i}]", f"unknown table {t!r}; known: "
                       f"{', '.join(TABLES)}")
    dtc = study.sim.dt_control
    duration = _num(c.get("duration", min(75.0, study.sim.duration)), file,
                    "calibrate.duration", lo=0.0, lo_open=True, hi=study.sim.duration)
    if abs(round(duration / dtc) * dtc - duration) > 1e-9 * max(1.0, duration):
        raise _err(file, "calibrate.duration", f"not a whole number of control periods "
                   f"({dtc} s)")
    n_steps = _num(c.get("steps", _SCHEDULE.steps), file, "calibrate.steps", integer=True, lo=1)
    if steps is not None:
        n_steps = _num(steps, None, "--steps", integer=True, lo=1)
    batch = _num(c.get("batch", DEFAULT_BATCH), file, "calibrate.batch", integer=True, lo=1)
    seed = _num(c.get("seed", study.seed + 101), file, "calibrate.seed", integer=True, lo=0,
                hi=2**31 - 1)
    if seed == study.seed:
        raise _err(file, "calibrate.seed", f"must differ from the study's seed ({seed}): the "
                   "report flies the study's own scenarios, held out from the fit")
    try:
        sched = Schedule(
            steps=n_steps,
            lr=_num(c.get("lr", _SCHEDULE.lr), file, "calibrate.lr", lo=0.0, lo_open=True),
            warmup=_num(c.get("warmup", _SCHEDULE.warmup), file, "calibrate.warmup",
                        integer=True, lo=0),
            final_lr=_num(c.get("final_lr", _SCHEDULE.final_lr), file, "calibrate.final_lr",
                          lo=0.0, lo_open=True, hi=1.0),
            clip=_num(c.get("clip", _SCHEDULE.clip), file, "calibrate.clip", lo=0.0, lo_open=True),
            average=_num(c.get("average", _SCHEDULE.average), file, "calibrate.average", lo=0.0,
                         lo_open=True, hi=1.0),
            checkpoint_every=_num(c.get("checkpoint_every", _SCHEDULE.checkpoint_every), file,
                                  "calibrate.checkpoint_every", integer=True, lo=0))
    except ConfigError as exc:
        raise _err(file, "calibrate", str(exc)) from None
    w = _map(c.get("weights"), file, "calibrate.weights", ("variance", "offset", "prior"))
    try:
        weights = Weights(**{k: _num(v, file, f"calibrate.weights.{k}", lo=0.0)
                             for k, v in w.items()})
    except ConfigError as exc:
        raise _err(file, "calibrate.weights", str(exc)) from None
    praw = c.get("params")
    if not isinstance(praw, Mapping) or not praw:
        raise _err(file, "calibrate.params", "required: a mapping of the fitted parameters")
    params = tuple(_parse_param(_str(k, file, "calibrate.params"), v, file)
                   for k, v in praw.items())
    try:
        space = Space(params)
    except ConfigError as exc:
        raise _err(file, "calibrate.params", str(exc)) from None
    out = output if output is not None else c.get("output", "results/calibration")
    out = _str(str(out) if isinstance(out, os.PathLike) else out, file, "calibrate.output")
    preset = str((base / _str(c.get("preset", "presets/flight.yaml"), file,
                              "calibrate.preset")).resolve())
    gens = []
    sg = c.get("studies", [])
    if not isinstance(sg, list):
        raise _err(file, "calibrate.studies", "expected a list")
    for i, g in enumerate(sg):
        f = f"calibrate.studies[{i}]"
        g = _map(g, file, f, STUDY_GEN_KEYS)
        for k in ("base", "name", "file"):
            if k not in g:
                raise _err(file, f"{f}.{k}", "required")
        bpath = (base / _str(g["base"], file, f"{f}.base")).resolve()
        if not bpath.is_file():
            raise _err(file, f"{f}.base", f"no such file: {bpath}")
        ctrls = g.get("controllers")
        if ctrls is not None and (not isinstance(ctrls, list) or not ctrls):
            raise _err(file, f"{f}.controllers", "expected a non-empty list")
        gens.append(StudyGen(str(bpath), _str(g["name"], file, f"{f}.name"),
                             str((base / _str(g["file"], file, f"{f}.file")).resolve()),
                             None if ctrls is None else tuple(ctrls)))
    rep = _map(c.get("report"), file, "calibrate.report", ("rollouts",))
    rep_n = _num(rep.get("rollouts", 200), file, "calibrate.report.rollouts", integer=True,
                 lo=1)
    cc = CalibConfig(study_raw=study_raw, study_base=str(study_base), study=study,
                     controller=controller, gains=gains, tables=tuple(tables),
                     duration=duration, batch=batch, seed=seed, schedule=sched,
                     weights=weights, space=space, output=out, preset=preset,
                     studies=tuple(gens), report_rollouts=rep_n, source=file)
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
    from qbjax.io import _atomic

    text = _dump(dict(sections), header)
    _atomic(path, lambda p: Path(p).write_text(text))


def generate_study(gen: StudyGen, sections: Mapping[str, Any], preset_path: str,
                   header: str) -> dict:
    """`gen`'s base study with its noise and disturbance sections replaced by the preset's;
    written to ``gen.file`` and returned (validated first: nothing is written if it fails).
    """
    from qbjax.io import _atomic

    raw = dict(_read_yaml(Path(gen.base)) or {})
    raw["name"] = gen.name
    raw["output"] = f"results/{gen.name}"
    if gen.controllers is not None:
        raw["controllers"] = list(gen.controllers)
    raw["noise"] = copy.deepcopy(dict(sections["noise"]))
    raw["disturbance"] = copy.deepcopy(dict(sections["disturbance"]))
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
