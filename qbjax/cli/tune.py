"""`qbjax tune CONFIG`: gradient-tuned gains for one controller (see `qbjax.tune`).

Writes into the output folder: ``history.parquet`` / ``history.csv`` (one row per step:
training loss, gradient norm, tanh width, validated loss every few steps), ``gains.yaml``
(the best validated gains), ``resolved.yaml`` (every setting) and
``checkpoints/tune.pkl`` (parameters, optimiser state, step and history; ``--resume``
continues from it). The best gains are
installed where the config's ``tune.gains`` says (by default ``configs/gains/<name>.yaml``,
which sweeps and ``simulate`` load) unless ``--no-install``. ``--baseline`` also runs the
gradient-free baseline on the same objective and budget; ``--test`` compares the gains on
the held-out test set.
"""

from __future__ import annotations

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
    p.add_argument("--no-install", action="store_true",
                   help="write the gains only into the output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _fmt(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def run(args) -> int:
    import jax
    from tqdm import tqdm

    from qbjax import tune
    from qbjax import tune_io as tio
    from qbjax.io import write_yaml

    tc = tio.load_tune_config(args.config, steps=args.steps, output=args.out)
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
    installed = None
    if not args.no_install:
        installed = tio.write_gains(tc, best, tc.gains, gmeta)
    print(f"{tc.controller}: validated loss {v_start:.5f} -> {state.best_val:.5f} "
          f"(step {state.best_step}); {state.rollouts} training rollouts, "
          f"{state.skipped} steps skipped (non-finite or exploding gradient), "
          f"{state.rollbacks} rollbacks, "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"gains: {out / 'gains.yaml'}" + (f", installed as {installed}" if installed else ""))

    candidates = {"default": problem.space.default, "tuned": best}
    if args.baseline:
        bbar = tqdm(total=None, desc=f"{tc.baseline.method} {tc.controller}", unit="gen",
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
        from qbjax.io import write_csv, write_parquet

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
    return 0
