"""Calibration configs, presets, generated studies and the side-by-side report (host side).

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
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import pandas as pd
import yaml

from qbjax import calibrate as cal
from qbjax.core.controllers import get_controller
from qbjax.core.reference import WINDOW_NAMES
from qbjax.errors import ConfigError
from qbjax.flight_tests import (
    AXES,
    CHAPTER4,
    FAULT_ONSET,
    TABLES,
    FlightTests,
    window_class,
)
from qbjax.study import Study, load_gains, load_yaml, parse_study
from qbjax.study.sampling import make_sampler, sample_scenarios

CALIB_KEYS = ("controller", "gains", "tables", "duration", "steps", "batch", "seed", "lr",
              "warmup", "final_lr", "clip", "average", "weights", "params",
              "checkpoint_every", "output", "preset", "studies", "report")
PARAM_KEYS = ("keys", "kind", "init", "lo", "hi", "prior", "unit")
STUDY_GEN_KEYS = ("base", "name", "file", "controllers")
TAU_KEYS = ("disturbance.turb_force_tau", "disturbance.turb_torque_tau",
            "disturbance.rotor_noise_tau")
TAU_BOUNDS = (0.01, 10.0)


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
    schedule: cal.Schedule
    weights: cal.Weights
    space: cal.Space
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


def _err(file, field, reason) -> ConfigError:
    return ConfigError(f"{file + ': ' if file else ''}{field}: {reason}")


def _map(raw, file, field, allowed) -> dict:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise _err(file, field, f"expected a mapping, got {type(raw).__name__}")
    for k in raw:
        if k not in allowed:
            raise _err(file, f"{field}.{k}" if field else str(k),
                       f"unknown key; known: {', '.join(allowed)}")
    return dict(raw)


def _num(raw, file, field, *, integer=False, lo=None, hi=None, lo_open=False):
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise _err(file, field, f"expected a number, got {raw!r}")
    if integer and not float(raw).is_integer():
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


def _parse_param(name, spec, file) -> cal.CalibParam:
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
        if k not in cal.LEAVES:
            raise _err(file, f"{f}.keys[{i}]", f"{k!r} is no calibratable study key; known: "
                       f"{', '.join(sorted(cal.LEAVES))}")
    kind = _str(s.get("kind", "value"), file, f"{f}.kind")
    if kind not in cal.KINDS:
        raise _err(file, f"{f}.kind", f"must be one of {', '.join(cal.KINDS)}, got {kind!r}")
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
    return cal.CalibParam(name=name, keys=keys, kind=kind, init=init, lo=lo, hi=hi,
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
        study_raw = load_yaml(spath) or {}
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
    n_steps = _num(c.get("steps", 60), file, "calibrate.steps", integer=True, lo=1)
    if steps is not None:
        n_steps = _num(steps, None, "--steps", integer=True, lo=1)
    batch = _num(c.get("batch", 8), file, "calibrate.batch", integer=True, lo=1)
    seed = _num(c.get("seed", study.seed + 101), file, "calibrate.seed", integer=True, lo=0,
                hi=2**31 - 1)
    if seed == study.seed:
        raise _err(file, "calibrate.seed", f"must differ from the study's seed ({seed}): the "
                   "report flies the study's own scenarios, held out from the fit")
    try:
        sched = cal.Schedule(
            steps=n_steps,
            lr=_num(c.get("lr", 0.1), file, "calibrate.lr", lo=0.0, lo_open=True),
            warmup=_num(c.get("warmup", 3), file, "calibrate.warmup", integer=True, lo=0),
            final_lr=_num(c.get("final_lr", 0.1), file, "calibrate.final_lr", lo=0.0,
                          lo_open=True, hi=1.0),
            clip=_num(c.get("clip", 1.0), file, "calibrate.clip", lo=0.0, lo_open=True),
            average=_num(c.get("average", 0.25), file, "calibrate.average", lo=0.0,
                         lo_open=True, hi=1.0),
            checkpoint_every=_num(c.get("checkpoint_every", 5), file,
                                  "calibrate.checkpoint_every", integer=True, lo=0))
    except ConfigError as exc:
        raise _err(file, "calibrate", str(exc)) from None
    w = _map(c.get("weights"), file, "calibrate.weights", ("variance", "offset", "prior"))
    try:
        weights = cal.Weights(**{k: _num(v, file, f"calibrate.weights.{k}", lo=0.0)
                                 for k, v in w.items()})
    except ConfigError as exc:
        raise _err(file, "calibrate.weights", str(exc)) from None
    praw = c.get("params")
    if not isinstance(praw, Mapping) or not praw:
        raise _err(file, "calibrate.params", "required: a mapping of the fitted parameters")
    params = tuple(_parse_param(_str(k, file, "calibrate.params"), v, file)
                   for k, v in praw.items())
    try:
        space = cal.Space(params)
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
    from qbjax.atomic import write as _atomic

    text = _dump(dict(sections), header)
    _atomic(path, lambda p: Path(p).write_text(text))


def generate_study(gen: StudyGen, sections: Mapping[str, Any], preset_path: str,
                   header: str) -> dict:
    """`gen`'s base study with its noise and disturbance sections replaced by the preset's;
    written to ``gen.file`` and returned (validated first: nothing is written if it fails).
    """
    from qbjax.atomic import write as _atomic

    raw = dict(load_yaml(Path(gen.base)) or {})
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


def controller_gains(controller: str, gains: str = "default"):
    return (get_controller(controller).default_gains() if gains == "default"
            else load_gains(controller, gains))


def build_problem(cc: CalibConfig, ft: FlightTests) -> cal.Problem:
    """The `qbjax.calibrate.Problem` of a calibration config."""
    from qbjax.tune_io import sim_configs

    study = unit_study(cc)
    sim, _ = sim_configs(study, cc.duration)
    f = make_sampler(study.replace(seed=cc.seed))

    def sampler(start: int, n: int):
        return f(jnp.arange(start, start + n, dtype=jnp.int32))[0]

    targets = cal.flight_targets(ft, [cc.controller], cc.tables, until=cc.duration)
    return cal.Problem(controller=cc.controller, gains=controller_gains(cc.controller, cc.gains),
                       nominal=study.nominal().astype(jnp.dtype(sim.dtype)), sim=sim,
                       space=cc.space, targets=targets, weights=cc.weights, sampler=sampler,
                       batch=cc.batch)


def history_frame(history: Sequence[Mapping[str, Any]]) -> pd.DataFrame:
    return pd.DataFrame(list(history))


# --- The report ----------------------------------------------------------------------------


def fly_world(study: Study, controller: str, n: int, duration: float = 75.0,
              gains: str = "default") -> dict[str, np.ndarray]:
    """As-measured window statistics of the study's first n scenarios (the sweep's own),
    flown by `controller` with `gains` (default: its hand-chosen ones) for `duration`."""
    from qbjax.tune_io import sim_configs

    sim, _ = sim_configs(study, min(duration, study.sim.duration))
    sc, _ = sample_scenarios(study, np.arange(n))
    nominal = study.nominal().astype(jnp.dtype(sim.dtype))
    return cal.fly_stats(sim, controller, controller_gains(controller, gains), nominal, sc)


REPORT_CLASSES = ("constant", "after_corner", "fault")


def comparison_table(ft: FlightTests, flown: Mapping[str, Mapping[str, Mapping[str, Any]]],
                     controllers: Sequence[str]) -> pd.DataFrame:
    """Flight against each simulated world, per controller, axis and window.

    Args:
        ft: the flight tests.
        flown: ``{world: {controller: fly_world(...)}}``.
        controllers: the rows' controllers, in order.

    Returns:
        One row per (controller, axis, window, quantity) for the constant-reference and the
        after-corner windows: ``quantity`` "scatter" (sqrt of the variance [m]) or
        "offset" (mean minus reference [m]); ``flight``; per world ``<w>_median``,
        ``<w>_p05``, ``<w>_p95`` over the crash-free rollouts, ``<w>_log_ratio``
        (ln(median / flight), scatter only), ``<w>_inside`` (flight within [p05, p95]),
        ``<w>_n``.
    """
    rows = []
    for c in controllers:
        table_of = {ax: ft.table[ft.mask(controller=c, axis=ax)][0] for ax in AXES}
        for a, ax in enumerate(AXES):
            for k, w in enumerate(WINDOW_NAMES):
                cls = window_class(ax, w, fault_onset=FAULT_ONSET.get(table_of[ax]))
                if cls not in REPORT_CLASSES:
                    continue
                for q in ("scatter", "offset"):
                    fv = ft.scatter(c, ax, w) if q == "scatter" else ft.offset(c, ax, w)
                    row = {"controller": c, "table": table_of[ax], "axis": ax, "window": w,
                           "class": cls, "quantity": q, "flight": fv,
                           "usable": bool(np.isfinite(fv))}
                    for world, per in flown.items():
                        if c not in per:
                            continue
                        st = per[c]
                        ok = ~np.asarray(st["crashed"], bool)
                        vals = (np.sqrt(st["var"][ok, k, a]) if q == "scatter"
                                else st["off"][ok, k, a])
                        med = float(np.median(vals)) if len(vals) else math.nan
                        p05, p95 = ((float(np.quantile(vals, 0.05)),
                                     float(np.quantile(vals, 0.95))) if len(vals)
                                    else (math.nan, math.nan))
                        row[f"{world}_median"] = med
                        row[f"{world}_p05"] = p05
                        row[f"{world}_p95"] = p95
                        row[f"{world}_log_ratio"] = (math.log(med / fv) if q == "scatter"
                                                     and np.isfinite(fv) and med > 0
                                                     else math.nan)
                        row[f"{world}_inside"] = (bool(p05 <= fv <= p95) if np.isfinite(fv)
                                                  else None)
                        row[f"{world}_n"] = int(ok.sum())
                    rows.append(row)
    return pd.DataFrame(rows)


def check_targets(table: pd.DataFrame, world: str, fitted: str = "smc") -> dict[str, Any]:
    """The report's targets in `world` (constant-reference scatter rows, usable only):
    the fitted controller within a factor 1.5 of every flight value, the held-out ones
    within 2, and the flights' ranking of hover scatter (x and y, 5-15 s: `fitted` below
    every other Chapter 4 controller) reproduced by the medians."""
    t = table[(table["quantity"] == "scatter") & (table["class"] == "constant")
              & table["usable"]]
    col = f"{world}_log_ratio"
    out: dict[str, Any] = {}
    fit = t[t["controller"] == fitted]
    held = t[t["controller"] != fitted]
    out["fitted_max_factor"] = float(np.exp(np.abs(fit[col]).max())) if len(fit) else None
    out["fitted_within_1.5"] = bool((np.abs(fit[col]) <= math.log(1.5)).all())
    out["fitted_misses"] = fit.loc[np.abs(fit[col]) > math.log(1.5),
                                   ["axis", "window"]].values.tolist()
    out["heldout_within_2"] = bool((np.abs(held[col]) <= math.log(2.0)).all())
    out["heldout_misses"] = held.loc[np.abs(held[col]) > math.log(2.0),
                                     ["controller", "axis", "window"]].values.tolist()
    ranking = {}
    for ax in ("x", "y"):
        h = t[(t["axis"] == ax) & (t["window"] == "5-15")
              & t["controller"].isin(CHAPTER4)].set_index("controller")
        if fitted not in h.index:
            continue
        others = [c for c in h.index if c != fitted]
        ranking[ax] = {
            "flight": bool(all(h.loc[fitted, "flight"] < h.loc[c, "flight"] for c in others)),
            "sim": bool(all(h.loc[fitted, f"{world}_median"] < h.loc[c, f"{world}_median"]
                            for c in others)),
            "vs": others,
        }
    out["hover_ranking"] = ranking
    return out


def markdown_table(table: pd.DataFrame, worlds: Sequence[str], quantity: str = "scatter",
                   classes: Sequence[str] = ("constant",)) -> str:
    """The side-by-side table as Markdown, in millimetres."""
    t = table[(table["quantity"] == quantity) & table["class"].isin(classes)]
    head = ["controller", "axis", "window", "flight [mm]"]
    for w in worlds:
        head += [f"{w} median [5 %, 95 %] [mm]"]
        if quantity == "scatter":
            head += [f"{w} ln(sim/flight)"]
        head += [f"{w} inside?"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in t.iterrows():
        cells = [r["controller"].upper(), r["axis"], r["window"],
                 "flagged" if not r["usable"] else f"{1e3 * r['flight']:.1f}"]
        for w in worlds:
            if f"{w}_median" not in r or pd.isna(r.get(f"{w}_median")):
                cells += ["-"] * (3 if quantity == "scatter" else 2)
                continue
            cells.append(f"{1e3 * r[f'{w}_median']:.2f} [{1e3 * r[f'{w}_p05']:.2f}, "
                         f"{1e3 * r[f'{w}_p95']:.2f}]")
            if quantity == "scatter":
                lr = r[f"{w}_log_ratio"]
                cells.append("-" if pd.isna(lr) else f"{lr:+.2f}")
            ins = r[f"{w}_inside"]
            cells.append("-" if ins is None or pd.isna(ins) else ("yes" if ins else "no"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparison_figure(table: pd.DataFrame, flown: Mapping[str, Mapping[str, Any]],
                      controllers: Sequence[str], path: str | os.PathLike) -> None:
    """Per controller, the simulated scatter distribution of each world (box: 5-95 %,
    line: median) at every constant-reference window, the flight value as a red marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = list(flown)
    cells = [(a, ax, k, w) for a, ax in enumerate(AXES) for k, w in enumerate(WINDOW_NAMES)
             if window_class(ax, w) == "constant"]
    fig, axs = plt.subplots(len(controllers), 1, figsize=(10, 2.4 * len(controllers)),
                            squeeze=False, sharex=True)
    classes = {(r.controller, r.axis, r.window): r["class"] for _, r in table.iterrows()}
    colours = ["#9aa7b8", "#3b7dd8", "#2a9d5c"]
    for i, c in enumerate(controllers):
        axp = axs[i, 0]
        for j, world in enumerate(worlds):
            if c not in flown[world]:
                continue
            st = flown[world][c]
            ok = ~np.asarray(st["crashed"], bool)
            data = [1e3 * np.sqrt(st["var"][ok, k, a]) for a, _, k, _ in cells]
            pos = np.arange(len(cells)) + (j - (len(worlds) - 1) / 2) * 0.3
            axp.boxplot(data, positions=pos, widths=0.25, whis=(5, 95), showfliers=False,
                        patch_artist=True, boxprops={"facecolor": colours[j % 3]},
                        medianprops={"color": "k"})
        fv = [1e3 * table[(table.controller == c) & (table.axis == ax) & (table.window == w)
                          & (table.quantity == "scatter")]["flight"].iloc[0]
              for _, ax, _, w in cells]
        held = [classes.get((c, ax, w)) == "constant" for _, ax, _, w in cells]
        x = np.arange(len(cells))
        fv = np.asarray(fv)
        axp.plot(x[held], fv[held], "r*", ms=11, label="flight", zorder=5)
        axp.plot(x[~np.asarray(held)], fv[~np.asarray(held)], "r*", ms=11, mfc="none",
                 zorder=5)  # the fault's window of Chapter 5 (not a target)
        axp.set_yscale("log")
        axp.set_ylabel(f"{c.upper()}\nscatter [mm]")
        axp.grid(True, axis="y", alpha=0.3)
    axs[-1, 0].set_xticks(np.arange(len(cells)))
    axs[-1, 0].set_xticklabels([f"{ax} {w}" for _, ax, _, w in cells])
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[j % 3]) for j in range(len(worlds))]
    axs[0, 0].legend(handles + [axs[0, 0].lines[-1]], worlds + ["flight"], loc="upper left",
                     ncol=len(worlds) + 1, fontsize=8)
    fig.suptitle("Position scatter in the constant-reference windows: simulated (5-95 %) "
                 "against the flight tests")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)




def report_worlds(cc: CalibConfig, sections: Mapping[str, Any] | None
                  ) -> list[tuple[Study, Study | None, tuple[str, ...]]]:
    """(today's study, calibrated study or None, flight-test controllers it flies) for each
    generated study; the controllers are those of the flight tables at its altitude."""
    from qbjax.study import load_study

    out = []
    for g in cc.studies:
        today = load_study(g.base, check_registry=False)
        calib = None
        if sections is not None:
            raw = dict(load_yaml(Path(g.base)) or {})
            raw["noise"] = copy.deepcopy(dict(sections["noise"]))
            raw["disturbance"] = copy.deepcopy(dict(sections["disturbance"]))
            if g.controllers is not None:
                raw["controllers"] = list(g.controllers)
            calib = parse_study(raw, file=g.file, base=Path(g.base).parent,
                                check_registry=False)
        names = {c.name for c in (calib or today).controllers}
        chapter = CHAPTER4 if abs(today.sim.altitude - 0.4) < 1e-9 else (
            ("pftc", "aftc") if abs(today.sim.altitude - 0.5) < 1e-9 else ())
        out.append((today, calib, tuple(c for c in chapter if c in names)))
    return out


def _cached_fly(cache: Path | None, study: Study, controller: str, n: int, duration: float,
                gains: str) -> dict[str, np.ndarray]:
    """`fly_world`, kept in `cache` (one .npz per study, controller, n, duration, gains)."""
    if cache is None:
        return fly_world(study, controller, n, duration, gains)
    from qbjax.study import SCENARIO_KEYS, study_to_dict

    r = study_to_dict(study)
    blob = json.dumps({"s": {k: r[k] for k in SCENARIO_KEYS}, "c": controller, "n": n,
                       "d": duration, "g": gains}, sort_keys=True, default=str)
    path = cache / f"{controller}-{hashlib.sha256(blob.encode()).hexdigest()[:16]}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    out = fly_world(study, controller, n, duration, gains)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.npz")
    np.savez(tmp, **out)
    os.replace(tmp, path)
    return out


def run_report(cc: CalibConfig, ft: FlightTests, sections: Mapping[str, Any] | None,
               n: int, gains: str = "default", progress=None, cache: Path | None = None,
               worlds: Sequence[str] = ("today", "calibrated")):
    """Fly today's and the calibrated worlds (n flights per controller and world, the
    studies' own first scenarios, `cc.duration` long) and tabulate them against the
    flights; flown statistics are kept in `cache` (a rerun flies only what is new).
    Returns ``(table, flown, controllers)``."""
    flown: dict[str, dict[str, Any]] = {"today": {}}
    if sections is not None:
        flown["calibrated"] = {}
    ctrls: list[str] = []
    for today, calib, names in report_worlds(cc, sections):
        for c in names:
            if c in ctrls:
                continue
            ctrls.append(c)
            if "today" in worlds:
                flown["today"][c] = _cached_fly(cache, today, c, n, cc.duration, gains)
            if progress:
                progress(f"today {c}")
            if calib is not None and "calibrated" in worlds:
                flown["calibrated"][c] = _cached_fly(cache, calib, c, n, cc.duration, gains)
                if progress:
                    progress(f"calibrated {c}")
    flown = {w: per for w, per in flown.items() if per}
    return comparison_table(ft, flown, ctrls), flown, ctrls
