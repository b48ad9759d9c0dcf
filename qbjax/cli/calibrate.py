"""`qbjax calibrate CONFIG`: fit the disturbance and sensor model to the flight tests.

Fits the parameters the config names by gradient through the rollout
(`qbjax.calibrate.run_job`),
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


def run(args) -> int:
    from qbjax.calibrate import run_job

    if args.report_n is not None and args.report_n < 1:
        raise ConfigError(f"--report-n: must be >= 1, got {args.report_n}")
    run_job(args.config, out=args.out, steps=args.steps, gains=args.gains, stop=args.stop,
            resume=args.resume, force=args.force, install=not args.no_install,
            report=args.report, report_only=args.report_only, report_n=args.report_n,
            worlds=[w.strip() for w in args.worlds.split(",")], quiet=args.quiet, log=print)
    return 0
