"""`qbjax sweep STUDY.yaml`: fly a Monte Carlo study, write its results folder, print the summary.

JAX is imported only when the command runs, so that ``--host-devices`` can still set the
number of CPU devices before the backend starts.
"""

from __future__ import annotations

import argparse
import os
import sys

from qbjax.errors import ConfigError


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = text.split("/")
        return int(i), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N such as 0/4, got {text!r}") from None


DESCRIPTION = (
    "Fly every controller of a study over the same sampled scenarios, in resumable chunks, "
    "and write rollouts.parquet, summary.parquet/.csv, paired differences, traces and "
    "manifest.json into the results folder. Rerunning an interrupted sweep resumes it."
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a Monte Carlo study (YAML) and write its rollouts and summary tables",
        description=DESCRIPTION,
    )
    _arguments(p)


def _arguments(p) -> None:
    p.add_argument("config", help="study YAML file (see qbjax.config)")
    p.add_argument("--out", default=None, help="results folder (overrides `output`)")
    p.add_argument("--n", type=int, default=None, help="rollouts per controller")
    p.add_argument("--chunk", type=int, default=None,
                   help="rollouts per compiled call (memory bound; results do not depend on it)")
    p.add_argument("--force", action="store_true",
                   help="replace the parts of a different study in the results folder")
    p.add_argument("--check", action="store_true",
                   help="validate the study and print its resolved config; write nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--group", default="all", help="summary group to print (default: all)")
    p.add_argument("--host-devices", type=int, default=None, metavar="K",
                   help="split the CPU into K JAX devices, each flying its share of a chunk "
                        "(default: one per core, up to 8, unless XLA_FLAGS sets a count or "
                        "JAX has already started)")
    p.add_argument("--devices", type=int, default=None, help="use the first K local devices")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="keep compiled programs in DIR, so that a rerun (another seed or --n "
                   "too) skips compiling (default: $QBJAX_COMPILE_CACHE, else "
                   "~/.cache/qbjax/jax)")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="neither read nor write the compile cache")
    p.add_argument("--shard", type=_shard, default=None, metavar="I/N",
                   help="fly only chunk c with c %% N == I (independent processes)")
    p.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() first (SLURM etc. auto-detected)")
    p.add_argument("--coordinator", default=None, help="coordinator HOST:PORT (--distributed)")
    p.add_argument("--num-processes", type=int, default=None, help="with --coordinator")
    p.add_argument("--process-id", type=int, default=None, help="with --coordinator")
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _default_host_devices() -> None:
    """One CPU device per core (up to 8): a sweep on a laptop then flies on every core.

    Only where it is still possible and nobody chose otherwise: not once the JAX backend has
    started (e.g. `qbjax.sweep` called from a program that used JAX), and not when XLA_FLAGS
    sets a host device count. Results do not depend on the device count.
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return
    import jax

    jax.config.update("jax_num_cpu_devices", max(1, min(os.cpu_count() or 1, 8)))


def _setup_backend(args) -> None:
    """CPU device count and jax.distributed, which must precede JAX's backend start.

    Importing parts of qbjax (and of other commands) may already have started the backend;
    then the command reruns itself as ``python -m qbjax.cli.sweep``, which imports nothing
    of JAX before this point.
    """
    if args.host_devices is None and not args.distributed:
        _default_host_devices()
        return
    if args.host_devices is not None and args.host_devices < 1:
        raise ConfigError(f"--host-devices: must be >= 1, got {args.host_devices}")
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        if os.environ.get("QBJAX_SWEEP_REEXEC"):
            raise RuntimeError("the JAX backend started before --host-devices/--distributed")
        os.environ["QBJAX_SWEEP_REEXEC"] = "1"
        argv = sys.argv[sys.argv.index("sweep") + 1:] if "sweep" in sys.argv else sys.argv[1:]
        os.execv(sys.executable, [sys.executable, "-m", "qbjax.cli.sweep", *argv])
    import jax

    if args.host_devices is not None:
        jax.config.update("jax_num_cpu_devices", args.host_devices)
    if args.distributed:
        kw = {}
        if args.coordinator is not None:
            kw = {"coordinator_address": args.coordinator, "num_processes": args.num_processes,
                  "process_id": args.process_id}
        jax.distributed.initialize(**kw)


def run(args) -> int:
    _setup_backend(args)
    if args.no_compile_cache and args.compile_cache:
        raise ConfigError("--compile-cache and --no-compile-cache: choose one")
    from qbjax.config import load_study

    study = load_study(args.config, rollouts=args.n, output=args.out)
    if args.check:
        import yaml

        print(yaml.safe_dump(study.resolved(), sort_keys=False, default_flow_style=None))
        return 0
    import jax

    from qbjax.sweep import format_summary, sweep

    result = sweep(study, chunk=args.chunk, force=args.force, progress=not args.no_progress,
                   shard=args.shard, devices=args.devices, stop_after=args.stop_after,
                   compile_cache=False if args.no_compile_cache else args.compile_cache)
    if result is None:
        print(f"qbjax sweep: shard {args.shard[0]}/{args.shard[1]} done; other shards "
              "remain (rerun without --shard to merge once they finish)", file=sys.stderr)
        return 0
    if jax.process_index() != 0:
        return 0
    tp = result.manifest.get("throughput", {})
    print(f"\n{study.name}: {study.rollouts} rollouts x {len(study.controllers)} controllers "
          f"-> {result.folder}")
    print(f"throughput {tp.get('rollouts_per_s', float('nan')):.1f} rollouts/s "
          f"({tp.get('drone_steps_per_s', float('nan')) / 1e6:.2f} M drone-steps/s)\n")
    print(format_summary(result.summary, args.group))
    return 0


def _standalone(argv=None) -> int:
    """``python -m qbjax.cli.sweep ...``: the sweep command alone (no other imports)."""
    p = argparse.ArgumentParser(prog="qbjax sweep", description=DESCRIPTION)
    _arguments(p)
    args = p.parse_args(argv)
    try:
        return int(run(args) or 0)
    except ConfigError as exc:
        print(f"qbjax sweep: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qbjax sweep: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(_standalone())
