"""`qbjax calibrate CONFIG`: fit the disturbance and sensor model to the flight tests.

Fits the parameters the config names by gradient through the rollout (`qbjax.calibrate`),
on the fitted controller's rows of the flight tables (default: SMC, Tables 4-1..4-3),
flying the controller's hand-chosen gains unless the config names a gains file. Writes into
the output folder: ``history.parquet`` / ``history.csv`` (one row per step: loss terms,
gradient norm, every parameter, the log-ratio of every target), ``fitted.yaml`` (the
values, with the run's provenance), ``resolved.yaml`` and ``checkpoints/calibrate.pkl``
(``--resume`` continues from it). The calibrated world is installed as the preset file
and the generated studies the config names (``--no-install``: only into the output
folder). ``--report`` then flies today's and the calibrated worlds (``--report-n`` flights
per controller and world) beside the flights: ``comparison.csv``, ``comparison.md``,
``targets.json`` and ``scatter.png``. ``--report-only`` skips the fit and reports today's
world (and the installed preset's, when it exists).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from qbjax.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit the disturbance and sensor model to the thesis' flight tests",
        description="Fit turbulence, thrust noise and sensor parameters by gradient through "
        "the simulator so that simulated per-window position statistics match the flight "
        "tests' (Tables 4-1..4-3); write the calibrated world as a preset.",
    )
    p.add_argument("config", help="calibration YAML (e.g. configs/calibrate.yaml)")
    p.add_argument("--out", default=None, help="output folder (overrides calibrate.output)")
    p.add_argument("--steps", type=int, default=None, help="gradient steps (overrides)")
    p.add_argument("--gains", default=None,
                   help="gains file the fitted controller flies (overrides calibrate.gains; "
                   "'default': its hand-chosen gains)")
    p.add_argument("--stop", type=int, default=None,
                   help="stop after this many steps of the schedule and finish there (the "
                   "result averages the last steps taken); with --resume and the "
                   "checkpoint's step, finish a run without flying more")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in the output folder from its checkpoint")
    p.add_argument("--force", action="store_true",
                   help="start over even if the output folder holds a run")
    p.add_argument("--no-install", action="store_true",
                   help="write the preset and the generated studies only into the output "
                   "folder")
    p.add_argument("--report", action="store_true",
                   help="after the fit, fly today's and the calibrated worlds beside the "
                   "flights")
    p.add_argument("--report-only", action="store_true",
                   help="no fit: report today's world (and the installed preset's)")
    p.add_argument("--report-n", type=int, default=None,
                   help="flights per controller and world (overrides calibrate.report)")
    p.add_argument("--worlds", default="today,calibrated",
                   help="worlds the report flies (comma separated: today, calibrated)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def run(args) -> int:
    import json

    import yaml
    from tqdm import tqdm

    from qbjax import calibrate as cal
    from qbjax import calibrate_io as cio
    from qbjax.atomic import write_csv, write_json, write_parquet, write_yaml
    from qbjax.flight_tests import load_flight_tests

    cc = cio.load_calib_config(args.config, steps=args.steps, output=args.out,
                               gains=args.gains)
    n_rep = cc.report_rollouts if args.report_n is None else args.report_n
    if n_rep < 1:
        raise ConfigError(f"--report-n: must be >= 1, got {n_rep}")
    ft = load_flight_tests()
    out = Path(cc.output)
    sections = None
    if not args.report_only:
        ck = out / "checkpoints" / "calibrate.pkl"
        run_hash = cc.run_hash()
        state = None
        if ck.is_file():
            if args.resume:
                state, meta = cal.load_checkpoint(ck)
                if meta.get("run_hash") != run_hash:
                    raise ConfigError(f"{ck}: written by a different config (hash "
                                      f"{meta.get('run_hash')}, this one {run_hash}); "
                                      "--force starts over")
            elif not args.force:
                raise ConfigError(f"{out}: holds a run; --resume continues it, --force "
                                  "starts over")
        problem = cio.build_problem(cc, ft)
        ck.parent.mkdir(parents=True, exist_ok=True)
        write_yaml(cc.resolved(), out / "resolved.yaml")
        sched = cc.schedule
        t0 = time.perf_counter()
        bar = tqdm(total=sched.steps, initial=0 if state is None else state.step,
                   desc=f"calibrate ({cc.controller})", unit="step", disable=args.quiet,
                   file=sys.stderr, dynamic_ncols=True)

        def progress(row):
            bar.update(1)
            bar.set_postfix_str(f"loss {_fmt(row['loss'])} var {_fmt(row['var_loss'])} "
                                f"off {_fmt(row['off_loss'])} |g| {_fmt(row['grad_norm'])}")

        meta = {"run_hash": run_hash, "config": cc.source}
        try:
            state = cal.run(problem, sched, state, stop=args.stop, checkpoint=ck,
                            meta=meta, callback=progress)
        finally:
            bar.close()
        hist = cio.history_frame(state.history)
        write_parquet(hist, out / "history.parquet")
        write_csv(hist, out / "history.csv")
        values = cal.result(problem, state, sched)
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
        sections = cio.preset_sections(cc, values)
        header = (f"The calibrated world: `qbjax calibrate {cc.source}` (fit on "
                  f"{cc.controller.upper()}, Tables {', '.join(cc.tables)}, gains: "
                  f"{'hand-chosen defaults' if cc.gains == 'default' else cc.gains}).\n"
                  + "\n".join(f"{k} = {v:.6g} {cc.space.params[i].unit}".rstrip()
                              for i, (k, v) in enumerate(values.items())))
        cio.write_preset(out / "preset.yaml", sections, header)
        if not args.no_install:
            cio.write_preset(cc.preset, sections, header)
            for g in cc.studies:
                cio.generate_study(g, sections, cc.preset, f"Study {g.name}.")
        print(f"calibrated in {time.perf_counter() - t0:.0f} s ({state.step} steps x "
              f"{cc.batch} rollouts): " + ", ".join(f"{k} = {v:.4g}"
                                                   for k, v in values.items()))
        if not args.no_install:
            print(f"preset: {cc.preset}")
        if not args.report:
            return 0
    else:
        preset = Path(cc.preset)
        if preset.is_file():
            data = yaml.safe_load(preset.read_text()) or {}
            sections = {"noise": data.get("noise") or {},
                        "disturbance": data.get("disturbance") or {}}

    bar = tqdm(total=None, desc="report", unit="world", disable=args.quiet, file=sys.stderr)
    try:
        table, flown, ctrls = cio.run_report(
            cc, ft, sections, n_rep, gains="default",  # every controller: hand-chosen gains
            progress=lambda s: bar.update(1), cache=out / "report" / "cache",
            worlds=tuple(w.strip() for w in args.worlds.split(",")))
    finally:
        bar.close()
    rep = out / "report"
    write_csv(table, rep / "comparison.csv")
    worlds = list(flown)
    md = [f"# Flight tests against simulation ({n_rep} flights per controller and world, "
          "hand-chosen gains)", "",
          "## Position scatter (sqrt of the window variance), constant-reference windows", "",
          cio.markdown_table(table, worlds), "",
          "## After-corner windows (reported, not targets)", "",
          cio.markdown_table(table, worlds, classes=("after_corner",)), "",
          "## Chapter 5: the window of the fault (rotor 4 at 20 s; reported, not targets)",
          "", cio.markdown_table(table, worlds, classes=("fault",)), "",
          "## Mean offsets (window mean minus the reference's)", "",
          cio.markdown_table(table, worlds, quantity="offset"), ""]
    targets = {w: cio.check_targets(table, w, cc.controller) for w in worlds}
    md += ["## Targets", "", "```", json.dumps(targets, indent=1), "```", ""]
    (rep / "comparison.md").write_text("\n".join(md))
    write_json(targets, rep / "targets.json")
    cio.comparison_figure(table, flown, ctrls, rep / "scatter.png")
    print("\n".join(md))
    return 0
