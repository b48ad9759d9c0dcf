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
        i, n = int(i), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N such as 0/4, got {text!r}") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"expected 0 <= I < N, got {text!r}")
    return i, n


def _check_flags(args, study) -> None:
    """Every flag checked before anything is compiled or written (also under --check)."""
    for flag, v in (("--n", args.n), ("--chunk", args.chunk), ("--devices", args.devices),
                    ("--num-processes", args.num_processes)):
        if v is not None and v < 1:
            raise ConfigError(f"{flag}: must be >= 1, got {v}")
    if args.process_id is not None and args.process_id < 0:
        raise ConfigError(f"--process-id: must be >= 0, got {args.process_id}")
    if args.coordinator is not None and not args.distributed:
        raise ConfigError("--coordinator: only with --distributed")
    groups = ["all", *(g.name for g in study.groups)]
    if args.group not in groups:
        raise ConfigError(f"--group: the study has no group {args.group!r}; its groups: "
                          f"{', '.join(groups)}")


def gains_sources(study) -> list[tuple[str, str]]:
    """(label, the gains file each controller will fly, or "defaults")."""
    out = []
    for spec in study.controllers:
        path = study.gains_path(spec)
        out.append((spec.label, str(path) if path is not None else "defaults"))
    return out


DESCRIPTION = (
    "Fly every controller of a study over the same sampled scenarios, in resumable chunks, "
    "and write rollouts.parquet, summary.parquet/.csv, paired differences, traces and "
    "manifest.json into the results folder. Rerunning an interrupted sweep resumes it: "
    "Ctrl-C and SIGTERM stop between parts and print the command that resumes; damaged "
    "parts are flown again. One sweep writes a folder at a time (shards of one run share "
    "it). Clusters: docs/cluster.md."
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a Monte Carlo study (YAML) and write its rollouts and summary tables",
        description=DESCRIPTION, formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _arguments(p)


def _arguments(p) -> None:
    p.add_argument("config", help="study YAML file (see qbjax.study)")
    p.add_argument("--out", default=None, help="results folder (overrides `output`)")
    p.add_argument("--n", type=int, default=None, help="rollouts per controller")
    p.add_argument("--chunk", type=int, default=None,
                   help="rollouts per compiled call (memory bound; results do not depend on it)")
    p.add_argument("--force", action="store_true",
                   help="replace the parts of a different study in the results folder")
    p.add_argument("--check", action="store_true",
                   help="validate the study and print its resolved config; write nothing")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set",
                   help="override one field of the study (a dotted key, a YAML value), e.g. "
                   "--set fault.magnitude=0.3 --set seed=7; checked as the file is")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.add_argument("--no-progress", action="store_true", dest="quiet", help=argparse.SUPPRESS)
    p.add_argument("--group", default="all", help="summary group to print")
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
                   help="fly only chunk c with c %% N == I, 0 <= I < N (independent "
                   "processes, e.g. a job array; the last to finish, or any rerun, merges)")
    p.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() first (SLURM etc. auto-detected); "
                        "the processes split the chunks and process 0 merges")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="coordinator of a distributed run (implies --distributed; needs "
                        "--num-processes and --process-id)")
    p.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="processes of the distributed run (with --coordinator)")
    p.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's index, 0..N-1 (with --coordinator)")
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _default_host_devices() -> None:
    """One CPU device per core (up to 8): a sweep on a laptop then flies on every core.

    Only where it is still possible and nobody chose otherwise: not once the JAX backend has
    started (e.g. `qbjax.sweep.run` called from a program that used JAX), and not when XLA_FLAGS
    sets a host device count. Results do not depend on the device count.
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return
    import jax

    jax.config.update("jax_num_cpu_devices", max(1, min(os.cpu_count() or 1, 8)))


def _check_process_flags(args) -> None:
    """No flag of a split run is ignored: the coordinator flags imply --distributed.

    Raises:
        ConfigError: some but not all of --coordinator/--num-processes/--process-id, a
            process index out of range, or --shard together with a distributed run.
    """
    given = {flag: v for flag, v in (("--coordinator", args.coordinator),
                                     ("--num-processes", args.num_processes),
                                     ("--process-id", args.process_id)) if v is not None}
    if given:
        missing = [f for f in ("--coordinator", "--num-processes", "--process-id")
                   if f not in given]
        if missing:
            raise ConfigError(f"{', '.join(given)}: needs {' and '.join(missing)} too (every "
                              "process of a distributed run names the coordinator, the "
                              "number of processes and its own index)")
        if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
            raise ConfigError(f"--process-id: expected 0..{args.num_processes - 1} with "
                              f"--num-processes {args.num_processes}, got {args.process_id}")
        args.distributed = True
    if args.shard is not None and args.distributed:
        raise ConfigError("--shard: not with --distributed/--coordinator (the processes of a "
                          "distributed run split the chunks by their index)")


def resume_command(args) -> str:
    """The command that resumes this sweep (the same one, less --force and test flags)."""
    import shlex

    words = ["qbjax", "sweep", args.config]
    for flag, value in (("--out", args.out), ("--n", args.n), ("--chunk", args.chunk),
                        ("--host-devices", args.host_devices), ("--devices", args.devices),
                        ("--compile-cache", args.compile_cache),
                        ("--coordinator", args.coordinator),
                        ("--num-processes", args.num_processes),
                        ("--process-id", args.process_id)):
        if value is not None:
            words += [flag, str(value)]
    if args.shard is not None:
        words += ["--shard", f"{args.shard[0]}/{args.shard[1]}"]
    if args.no_compile_cache:
        words.append("--no-compile-cache")
    if args.distributed and args.coordinator is None:
        words.append("--distributed")
    if args.group != "all":
        words += ["--group", args.group]
    for item in args.set:
        words += ["--set", item]
    if args.quiet:
        words.append("--quiet")
    return shlex.join(words)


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
        try:
            jax.distributed.initialize(**kw)
        except ValueError as exc:  # no cluster found, nothing given
            raise ConfigError(f"--distributed: {exc}; outside SLURM and the other clusters "
                              "JAX detects, give --coordinator HOST:PORT, --num-processes N "
                              "and --process-id I") from None
        print(f"qbjax sweep: process {jax.process_index()} of {jax.process_count()} "
              f"(jax.distributed): flies chunks c with c % {jax.process_count()} == "
              f"{jax.process_index()}", file=sys.stderr)


def run(args) -> int:
    _check_process_flags(args)
    _setup_backend(args)
    if args.no_compile_cache and args.compile_cache:
        raise ConfigError("--compile-cache and --no-compile-cache: choose one")
    from qbjax.study import load_study

    if args.n is not None and args.n < 1:
        raise ConfigError(f"--n: must be >= 1, got {args.n}")
    study = load_study(args.config, rollouts=args.n, output=args.out, overrides=args.set)
    _check_flags(args, study)
    if args.check:
        import yaml

        print(yaml.safe_dump(study.resolved(), sort_keys=False, default_flow_style=None))
        print("# gains each controller flies:")
        for label, src in gains_sources(study):
            print(f"#   {label}: {src}")
        return 0
    import jax

    from qbjax.sweep import (
        SweepInterrupted,
        SweepOutputError,
        SweepPartError,
        format_summary,
    )
    from qbjax.sweep import run as sweep

    if args.shard is not None:
        i, k = args.shard
        print(f"qbjax sweep: shard {i} of {k}: flies chunks c with c % {k} == {i}",
              file=sys.stderr)
    try:
        result = sweep(study, chunk=args.chunk, force=args.force,
                       progress=not args.quiet, shard=args.shard, devices=args.devices,
                       stop_after=args.stop_after,
                       compile_cache=False if args.no_compile_cache else args.compile_cache)
    except SweepInterrupted as exc:
        left = "" if exc.remaining is None else f", {exc.remaining} still to fly"
        print(f"qbjax sweep: stopped by {exc.name}: {exc.written} part(s) written by this run"
              f"{left}; nothing half-written is left. Resume with:\n  "
              f"{resume_command(args)}", file=sys.stderr)
        return exc.exit_code
    except (SweepOutputError, SweepPartError) as exc:
        print(f"qbjax sweep: error: {exc}", file=sys.stderr)
        return 1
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
    p = argparse.ArgumentParser(prog="qbjax sweep", description=DESCRIPTION,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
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
