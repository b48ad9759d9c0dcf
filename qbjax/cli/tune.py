"""`qbjax tune CONFIG`: gradient-tuned gains for one controller (see `qbjax.tune`).

Writes into the output folder: ``history.parquet`` / ``history.csv`` (one row per step:
training loss, gradient norm, tanh width, validated loss every few steps), ``gains.yaml``
(the best validated gains), ``resolved.yaml`` (every setting) and
``checkpoints/tune.pkl`` (parameters, optimiser state, step and history; ``--resume``
continues from it). Nothing outside the output folder changes unless ``--install`` asks:
then the held-out test runs (as with ``--test``) and the gains are installed where the
config's ``tune.gains`` says (by default ``configs/gains/<name>.yaml``, which sweeps and
``simulate`` load) only if they crash in no more held-out flights than the gains the run
started from (`install_if_safer`, the same gate ``studies/tune_all.py`` applies).
``--baseline`` also runs the gradient-free baseline on the same objective and budget;
``--set key.path=value`` overrides a field of the tuning file (``tune.steps=3``) or of its
study (``study.sim.duration=10``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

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


def install_if_safer(folder: str | Path, target: str | Path) -> tuple[bool, str]:
    """Install ``<folder>/gains.yaml`` as `target` unless the tuned gains crash more often.

    The gate reads the held-out test of the run (``<folder>/heldout_summary.csv``, written by
    ``qbjax tune --test``): tuned gains that crash in more held-out flights than the gains
    the run started from stay in the tuning folder only, and any gains installed at
    `target` before are removed, so that sweeps fly the hand-chosen ones.

    Returns:
        (installed, a sentence saying what was done).
    """
    import pandas as pd

    folder, target = Path(folder), Path(target)
    summary = folder / "heldout_summary.csv"
    if not summary.is_file():
        raise ConfigError(f"{summary}: missing; the held-out test (--test) decides whether "
                          "gains are installed")
    s = pd.read_csv(summary).set_index("b").loc["tuned"]
    n = int(s["n"])
    safer = round(float(s["crash_b"]) * n) <= round(float(s["crash_a"]) * n)
    if safer:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.tmp")
        tmp.write_text((folder / "gains.yaml").read_text())
        tmp.replace(target)
        return True, f"tuned gains installed as {target}"
    target.unlink(missing_ok=True)
    return False, (f"tuned gains NOT installed (held-out crash rate {float(s['crash_b']):.3f} "
                   f"against {float(s['crash_a']):.3f} hand-chosen)")


def load_config(args):
    """The tuning config with ``--steps``, ``--out`` and ``--set`` applied (validated)."""
    from qbjax import tune_io as tio

    if not args.set:
        return tio.load_tune_config(args.config, steps=args.steps, output=args.out)
    from qbjax.study import apply_overrides, blame_override, load_yaml, parse_overrides

    path = Path(args.config)
    raw = load_yaml(path) or {}
    ov = parse_overrides(args.set)
    if (isinstance(raw, dict) and isinstance(raw.get("study"), str)
            and any(k.startswith("study.") for k in ov)):
        # The study file is read in and inlined, so that its fields can be overridden too.
        spath = path.parent / raw["study"]
        if spath.resolve().parent != path.resolve().parent:
            raise ConfigError(f"--set {next(k for k in ov if k.startswith('study.'))}: the "
                              f"study {spath} lies in another folder than {path}; inline it "
                              "or copy it beside the tuning file")
        sraw = load_yaml(spath) or {}
        if isinstance(sraw, dict):
            sraw.setdefault("name", spath.stem)
        raw["study"] = sraw
    try:
        return tio.parse_tune_config(apply_overrides(raw, ov), file=str(path),
                                     base=path.parent, steps=args.steps, output=args.out)
    except ConfigError as exc:
        msg = str(exc).replace(f"{path}: study: ", f"{path}: study.", 1)
        raise blame_override(ConfigError(msg), ov, str(path)) from None


def _fmt(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def run(args) -> int:
    import jax
    from tqdm import tqdm

    from qbjax import tune
    from qbjax import tune_io as tio
    from qbjax.atomic import write_yaml

    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps: must be >= 1, got {args.steps}")
    tc = load_config(args)
    if args.install:
        args.test = True  # the held-out test decides whether the gains are installed
    if args.test_n is not None and args.test_n < 1:
        raise ConfigError(f"--test-n: must be >= 1, got {args.test_n}")
    out = Path(tc.output)
    ck = out / "checkpoints" / "tune.pkl"
    run_hash = tc.run_hash()
    state = None
    if ck.is_file():
        if args.resume:
            state, meta = tune.load_checkpoint(ck)
            if meta.get("run_hash") != run_hash:
                raise ConfigError(f"{ck}: written by a different config (hash "
                                  f"{meta.get('run_hash')}, this one {run_hash}); "
                                  "--force starts over")
        elif not args.force:
            raise ConfigError(f"{out}: holds a run; --resume continues it, --force starts over")
    ck.parent.mkdir(parents=True, exist_ok=True)
    write_yaml(tc.resolved(), out / "resolved.yaml")

    problem = tio.build_problem(tc)
    sched = tc.schedule
    t0 = time.perf_counter()
    if state is None:
        state = tune.init_state(problem, sched)
    v_start = state.history[0]["val_loss"]
    bar = tqdm(total=sched.steps, initial=state.step, desc=f"tune {tc.controller}",
               unit="step", disable=args.quiet, file=sys.stderr, dynamic_ncols=True)

    def progress(row):
        bar.update(1)
        bar.set_postfix_str(f"loss {_fmt(row['loss'])} |g| {_fmt(row['grad_norm'])} "
                            f"w {_fmt(row['smooth'])} val {_fmt(row['val_loss'])} "
                            f"best {_fmt(row['best_val'])}"
                            + (f" skipped {row['skipped']}" if row["skipped"] else "")
                            + (f" lr x{row['lr_scale']:g}" if row["lr_scale"] != 1 else ""))

    meta = {"run_hash": run_hash, "config": tc.source, "controller": tc.controller}
    try:
        state = tune.run(problem, sched, state, checkpoint=ck, meta=meta, callback=progress)
    finally:
        bar.close()

    hist = tio.history_frame(state.history, tc.controller, "gradient")
    tio.write_history(hist, out, "history")
    best = problem.space.gains(state.best_z)
    gmeta = {
        "tuned_by": "qbjax tune", "config": tc.source, "run_hash": run_hash,
        "steps": sched.steps, "rollouts": state.rollouts, "skipped_steps": state.skipped,
        "rollbacks": state.rollbacks,
        "best_step": state.best_step, "val_loss_start": v_start, "val_loss": state.best_val,
        "val_rollouts": tc.val_rollouts, "tuning_duration": tc.duration,
    }
    tio.write_gains(tc, best, out / "gains.yaml", gmeta)
    print(f"{tc.controller}: validated loss {v_start:.5f} -> {state.best_val:.5f} "
          f"(step {state.best_step}); {state.rollouts} training rollouts, "
          f"{state.skipped} steps skipped (non-finite or exploding gradient), "
          f"{state.rollbacks} rollbacks, "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"gains: {out / 'gains.yaml'}" + ("" if args.install else
          f" (not installed; --install installs them as {tio._rel(tc.gains)} after the "
          "held-out check)"))

    candidates = {"default": problem.space.default, "tuned": best}
    if args.baseline:
        per_gen = tc.baseline.population(problem.space.n_free()) * tc.baseline.batch
        bbar = tqdm(total=-(-tc.baseline.rollouts // per_gen),  # generations: an ETA
                    desc=f"{tc.baseline.method} {tc.controller}", unit="gen",
                    disable=args.quiet, file=sys.stderr, dynamic_ncols=True)

        def bprog(row):
            bbar.update(1)
            bbar.set_postfix_str(f"rollouts {row['rollouts']} loss {_fmt(row['loss'])} "
                                 f"val {_fmt(row['val_loss'])} best {_fmt(row['best_val'])}")

        try:
            bz, bhist = tune.run_baseline(problem, tc.baseline, callback=bprog)
        finally:
            bbar.close()
        bdf = tio.history_frame(bhist, tc.controller, tc.baseline.method)
        tio.write_history(bdf, out, "baseline_history")
        bgains = problem.space.gains(bz)
        tio.write_gains(tc, bgains, out / "baseline_gains.yaml",
                        {"tuned_by": f"qbjax tune --baseline ({tc.baseline.method})",
                         "config": tc.source, "rollouts": int(bdf["rollouts"].max()),
                         "val_loss": float(bdf["best_val"].iloc[-1])})
        candidates["baseline"] = bgains
        target = float(bdf["best_val"].iloc[-1])
        reach = tio.rollouts_to_reach(hist, target)
        print(f"{tc.baseline.method}: validated loss {target:.5f} after "
              f"{int(bdf['rollouts'].max())} rollouts; the gradient tuner reached it after "
              f"{_fmt(reach)} rollouts")

    if args.test:
        from qbjax.atomic import write_csv, write_parquet

        sc = tio.heldout_scenarios(tc, args.test_n)
        table = tio.heldout_table(tc, problem, jax.device_get(candidates), sc)
        write_parquet(table, out / "heldout.parquet")
        write_csv(table, out / "heldout.csv")
        import pandas as pd

        rows = [tio.compare(table, "default", b) for b in candidates if b != "default"]
        summary = pd.DataFrame(rows)
        write_csv(summary, out / "heldout_summary.csv")
        for r in rows:
            print(f"held-out ({r['n']} rollouts) {r['a']} -> {r['b']}: RMSE "
                  f"{r['rmse_a']:.4f} -> {r['rmse_b']:.4f} m (paired diff {r['d_rmse']:+.4f} "
                  f"[{r['d_rmse_lo']:+.4f}, {r['d_rmse_hi']:+.4f}]), crash rate "
                  f"{r['crash_a']:.3f} -> {r['crash_b']:.3f}")
    if args.install:
        _, msg = install_if_safer(out, tc.gains)
        print(f"{tc.controller}: {msg}")
    return 0
