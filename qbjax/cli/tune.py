"""`qbjax tune CONFIG`: gradient-tuned gains for one controller (`qbjax.tune.run_job`).

Writes into the output folder: ``history.parquet`` / ``history.csv`` (one row per step:
training loss, gradient norm, tanh width, validated loss every few steps), ``gains.yaml``
(the best validated gains), ``resolved.yaml`` (every setting) and
``checkpoints/tune.pkl`` (parameters, optimiser state, step and history; ``--resume``
continues from it). Nothing outside the output folder changes unless ``--install`` asks:
then the held-out test runs (as with ``--test``) and the gains are installed where the
config's ``tune.gains`` says (by default ``configs/gains/<name>.yaml``, which sweeps and
``simulate`` load) only if they crash in no more held-out flights than the gains the run
started from (`qbjax.tune.install_if_safer`).
``--baseline`` also runs the gradient-free baseline on the same objective and budget;
``--set key.path=value`` overrides a field of the tuning file (``tune.steps=3``) or of its
study (``study.sim.duration=10``).
"""

from __future__ import annotations

import argparse

from qbjax.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "tune",
        help="tune a controller's gains by gradient through the simulator",
        description="Tune one controller's gains on a study's scenarios by differentiating "
        "through the batched rollout (Adam, clipped gradients, annealed smoothing); keep "
        "the gains that validate best with the true control laws.",
    )
    p.add_argument("config", help="tuning YAML (e.g. configs/tune_smc.yaml)")
    p.add_argument("--out", default=None, help="output folder (overrides tune.output)")
    p.add_argument("--steps", type=int, default=None, help="gradient steps (overrides)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in the output folder from its checkpoint")
    p.add_argument("--force", action="store_true",
                   help="start over even if the output folder holds a run")
    p.add_argument("--baseline", action="store_true",
                   help="also run the gradient-free baseline at the same rollout budget")
    p.add_argument("--test", action="store_true",
                   help="compare default and tuned gains on the held-out test set")
    p.add_argument("--test-n", type=int, default=None,
                   help="held-out rollouts (overrides tune.test.rollouts)")
    p.add_argument("--install", action="store_true",
                   help="after the held-out test, install the gains where tune.gains says "
                   "if they crash no more often than the starting gains")
    p.add_argument("--no-install", action="store_true", help=argparse.SUPPRESS)  # the default
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set",
                   help="override a field of the tuning file or its study, e.g. "
                   "--set tune.steps=3 --set study.sim.duration=10")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def install_if_safer(folder, target) -> tuple[bool, str]:
    """The gate of ``--install`` (`qbjax.tune.install_if_safer`; imported when called, so
    that the command line starts without JAX)."""
    from qbjax.tune import install_if_safer as gate

    return gate(folder, target)


def load_config(args):
    """The tuning config with ``--steps``, ``--out`` and ``--set`` applied (validated)."""
    from qbjax.tune import load_job

    return load_job(args.config, steps=args.steps, out=args.out, sets=args.set)


def run(args) -> int:
    from qbjax.tune import run_job

    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps: must be >= 1, got {args.steps}")
    tc = load_config(args)
    if args.test_n is not None and args.test_n < 1:
        raise ConfigError(f"--test-n: must be >= 1, got {args.test_n}")
    run_job(tc, resume=args.resume, force=args.force, baseline=args.baseline, test=args.test,
            test_n=args.test_n, install=args.install, quiet=args.quiet, log=print)
    return 0
