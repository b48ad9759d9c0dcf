"""A calibration job from Python: `run_job` does what ``qbjax calibrate CONFIG`` does.

    from qbjax import calibrate
    res = calibrate.run_job("configs/calibrate.yaml", report=True)
    res.values, res.targets

The fit writes into the output folder (``calibrate.output``, or `out`): ``history.parquet``
/ ``history.csv`` (one row per step: loss terms, gradient norm, every parameter, the
log-ratio of every target), ``fitted.yaml`` (the values, with the run's provenance),
``preset.yaml``, ``resolved.yaml`` and ``checkpoints/calibrate.pkl`` (`resume` continues
from it). The calibrated world is installed as the preset file and the generated studies
the config names unless `install` is False. `report` then flies today's and the calibrated
worlds beside the flights (``report/comparison.csv``, ``comparison.md``, ``targets.json``,
``scatter.png``); `report_only` skips the fit and reports today's world (and the installed
preset's, when it exists).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from qbjax.atomic import write_csv, write_json, write_parquet, write_text, write_yaml
from qbjax.calibrate import report as rp
from qbjax.calibrate.config import (
    CalibConfig,
    generate_study,
    load_calib_config,
    preset_sections,
    write_preset,
)
from qbjax.calibrate.config import build_problem as _build_problem
from qbjax.calibrate.fit import State, result, run
from qbjax.calibrate.flight_tests import FlightTests, load_flight_tests
from qbjax.errors import ConfigError
from qbjax.tune.gradient import resume_state
from qbjax.tune.workflow import fmt, progress_bar

Log = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class CalibResult:
    """What a calibration job did.

    Attributes:
        config: the validated config it ran.
        folder: its output folder.
        state: the fit's final state (None with `report_only`).
        values: the fitted values by parameter name (None with `report_only`).
        sections: the calibrated world's ``noise`` and ``disturbance`` sections (the
            installed preset's with `report_only`; None if there is none).
        table: the side-by-side comparison (None without a report).
        targets: per world, the report's target checks (None without a report).
    """

    config: CalibConfig
    folder: Path
    state: State | None = None
    values: dict[str, float] | None = None
    sections: dict[str, Any] | None = None
    table: pd.DataFrame | None = None
    targets: dict[str, Any] | None = None


def history_frame(history: Sequence[Mapping[str, Any]]) -> pd.DataFrame:
    return pd.DataFrame(list(history))


def fit_job(cc: CalibConfig, ft: FlightTests, *, stop: int | None = None,
            resume: bool = False, force: bool = False, install: bool = True,
            quiet: bool = False, log: Log | None = print) -> CalibResult:
    """The fit of `cc` and what it writes (module docstring)."""
    say = log or (lambda _: None)
    out = Path(cc.output)
    ck = out / "checkpoints" / "calibrate.pkl"
    run_hash = cc.run_hash()
    state = resume_state(ck, run_hash, resume=resume, force=force, folder=out, kind=State)
    problem = _build_problem(cc, ft)
    ck.parent.mkdir(parents=True, exist_ok=True)
    write_yaml(cc.resolved(), out / "resolved.yaml")
    sched = cc.schedule
    t0 = time.perf_counter()
    bar = progress_bar(sched.steps, 0 if state is None else state.step,
                       f"calibrate ({cc.controller})", "step", quiet)

    def progress(row):
        bar.update(1)
        bar.set_postfix_str(f"loss {fmt(row['loss'])} var {fmt(row['var_loss'])} "
                            f"off {fmt(row['off_loss'])} |g| {fmt(row['grad_norm'])}")

    meta = {"run_hash": run_hash, "config": cc.source}
    try:
        state = run(problem, sched, state, stop=stop, checkpoint=ck, meta=meta,
                    callback=progress)
    finally:
        bar.close()
    hist = history_frame(state.history)
    write_parquet(hist, out / "history.parquet")
    write_csv(hist, out / "history.csv")
    values = result(problem, state, sched)
    stopped = state.step < sched.steps
    fitted = {"values": values,
              "units": {p.name: p.unit for p in cc.space.params},
              "controller": cc.controller, "gains": cc.gains, "tables": list(cc.tables),
              "steps": state.step, "scheduled_steps": sched.steps, "batch": cc.batch,
              "rollouts": state.step * cc.batch,
              "averaged_steps": (max(1, math.ceil(sched.average * state.step)) if stopped
                                 else sched.n_average()),
              "run_hash": run_hash, "config": cc.source,
              "final_loss": state.history[-1]["loss"] if state.history else None}
    write_yaml(fitted, out / "fitted.yaml")
    sections = preset_sections(cc, values)
    header = (f"The calibrated world: `qbjax calibrate {cc.source}` (fit on "
              f"{cc.controller.upper()}, Tables {', '.join(cc.tables)}, gains: "
              f"{'hand-chosen defaults' if cc.gains == 'default' else cc.gains}).\n"
              + "\n".join(f"{k} = {v:.6g} {cc.space.params[i].unit}".rstrip()
                          for i, (k, v) in enumerate(values.items())))
    write_preset(out / "preset.yaml", sections, header)
    if install:
        write_preset(cc.preset, sections, header)
        for g in cc.studies:
            generate_study(g, sections, cc.preset, f"Study {g.name}.")
    say(f"calibrated in {time.perf_counter() - t0:.0f} s ({state.step} steps x "
        f"{cc.batch} rollouts): " + ", ".join(f"{k} = {v:.4g}" for k, v in values.items()))
    if install:
        say(f"preset: {cc.preset}")
    return CalibResult(config=cc, folder=out, state=state, values=values, sections=sections)


def installed_sections(cc: CalibConfig) -> dict[str, Any] | None:
    """The ``noise`` and ``disturbance`` sections of the installed preset (None if none)."""
    preset = Path(cc.preset)
    if not preset.is_file():
        return None
    data = yaml.safe_load(preset.read_text()) or {}
    return {"noise": data.get("noise") or {}, "disturbance": data.get("disturbance") or {}}


def report_job(cc: CalibConfig, ft: FlightTests, sections: Mapping[str, Any] | None, n: int,
               *, worlds: Sequence[str] = ("today", "calibrated"), quiet: bool = False,
               log: Log | None = print) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Fly the worlds beside the flights (`n` flights per controller and world, every
    controller with its hand-chosen gains) and write the report into
    ``<output>/report``. Returns ``(table, targets)``."""
    out = Path(cc.output)
    bar = progress_bar(None, 0, "report", "world", quiet)
    try:
        table, flown, ctrls = rp.run_report(
            cc, ft, sections, n, gains="default",  # every controller: hand-chosen gains
            progress=lambda s: bar.update(1), cache=out / "report" / "cache",
            worlds=tuple(worlds))
    finally:
        bar.close()
    rep = out / "report"
    write_csv(table, rep / "comparison.csv")
    names = list(flown)
    md = [f"# Flight tests against simulation ({n} flights per controller and world, "
          "hand-chosen gains)", "",
          "## Position scatter (sqrt of the window variance), constant-reference windows", "",
          rp.markdown_table(table, names), "",
          "## After-corner windows (reported, not targets)", "",
          rp.markdown_table(table, names, classes=("after_corner",)), "",
          "## Chapter 5: the window of the fault (rotor 4 at 20 s; reported, not targets)",
          "", rp.markdown_table(table, names, classes=("fault",)), "",
          "## Mean offsets (window mean minus the reference's)", "",
          rp.markdown_table(table, names, quantity="offset"), ""]
    targets = {w: rp.check_targets(table, w, cc.controller) for w in names}
    md += ["## Targets", "", "```", json.dumps(targets, indent=1), "```", ""]
    write_text("\n".join(md), rep / "comparison.md")
    write_json(targets, rep / "targets.json")
    rp.comparison_figure(table, flown, ctrls, rep / "scatter.png")
    if log is not None:
        log("\n".join(md))
    return table, targets


def run_job(config: str | os.PathLike | CalibConfig, *, out: str | os.PathLike | None = None,
            steps: int | None = None, gains: str | None = None, stop: int | None = None,
            resume: bool = False, force: bool = False, install: bool = True,
            report: bool = False, report_only: bool = False, report_n: int | None = None,
            worlds: Sequence[str] = ("today", "calibrated"), quiet: bool = False,
            log: Log | None = print) -> CalibResult:
    """Calibrate as the file says, then (with `report`) fly the worlds beside the flights.

    Args:
        config: the calibration file (or a config already validated: `out`, `steps` and
            `gains` then do not apply).
        out, steps, gains: override ``calibrate.output``, ``.steps`` and ``.gains`` (a
            gains file relative to the working directory, or "default").
        stop: stop after this many steps of the schedule and finish there (the result
            averages the last steps taken).
        resume, force: continue the run in the output folder, or start over (a folder
            that holds a run is refused without one of them).
        install: write the preset and the generated studies where the config says (False:
            only into the output folder).
        report: after the fit, fly today's and the calibrated worlds beside the flights.
        report_only: no fit: report today's world (and the installed preset's).
        report_n: flights per controller and world (default ``calibrate.report``).
        worlds: the worlds the report flies.
        quiet: no progress bars.
        log: called with each line of the report (None: silent).
    """
    cc = (config if isinstance(config, CalibConfig)
          else load_calib_config(config, steps=steps, output=out, gains=gains))
    n_rep = cc.report_rollouts if report_n is None else report_n
    if n_rep < 1:
        raise ConfigError(f"report_n: must be >= 1, got {n_rep}")
    ft = load_flight_tests()
    if report_only:
        res = CalibResult(config=cc, folder=Path(cc.output), sections=installed_sections(cc))
    else:
        res = fit_job(cc, ft, stop=stop, resume=resume, force=force, install=install,
                      quiet=quiet, log=log)
        if not report:
            return res
    table, targets = report_job(cc, ft, res.sections, n_rep, worlds=worlds, quiet=quiet,
                                log=log)
    return dataclasses.replace(res, table=table, targets=targets)
