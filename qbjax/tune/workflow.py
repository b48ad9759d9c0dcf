"""A tuning job from Python: `run_job` does what ``qbjax tune CONFIG`` does, and says what it did.

    from qbjax import tune
    res = tune.run_job("configs/tune_smc.yaml", baseline=True, install=True)
    res.state.best_val, res.installed, res.summary

A job writes into its output folder (``tune.output``, or `out`): ``history.parquet`` /
``history.csv`` (one row per step: training loss, gradient norm, tanh width, validated loss
every few steps), ``gains.yaml`` (the best validated gains), ``resolved.yaml`` (every
setting) and ``checkpoints/tune.pkl`` (parameters, optimiser state, step and history;
`resume` continues from it). `baseline` adds the gradient-free baseline on the same
objective and budget (``baseline_history.*``, ``baseline_gains.yaml``); `test` the held-out
comparison (``heldout.*``, ``heldout_summary.csv``). Nothing outside the folder changes
unless `install` asks: then the held-out test runs and the gains are installed where
``tune.gains`` says only if they crash in no more held-out flights than the gains the run
started from (`install_if_safer`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import pandas as pd

from qbjax import atomic
from qbjax.errors import ConfigError
from qbjax.tune import heldout as ho
from qbjax.tune.baseline import run_baseline
from qbjax.tune.config import TuneConfig, _rel, build_problem, load_tune_config, parse_tune_config
from qbjax.tune.gradient import TuneState, init_state, resume_state, run

Log = Callable[[str], None]


# --- Results folder ----------------------------------------------------------------------


def history_frame(history: Sequence[Mapping[str, Any]], controller: str,
                  method: str) -> pd.DataFrame:
    """The history rows as a dataframe, with the controller and the method as columns."""
    df = pd.DataFrame(list(history))
    df.insert(0, "method", method)
    df.insert(0, "controller", controller)
    return df


def write_history(df: pd.DataFrame, folder: str | os.PathLike, stem: str) -> None:
    folder = Path(folder)
    atomic.write_parquet(df, folder / f"{stem}.parquet")
    atomic.write_csv(df, folder / f"{stem}.csv")


def write_gains(tc: TuneConfig, gains, path: str | os.PathLike, meta: Mapping[str, Any]):
    from qbjax.study import save_gains

    return save_gains(tc.controller, jax.device_get(gains), path, meta=dict(meta))


def install_if_safer(folder: str | Path, target: str | Path) -> tuple[bool, str]:
    """Install ``<folder>/gains.yaml`` as `target` unless the tuned gains crash more often.

    The gate reads the held-out test of the run (``<folder>/heldout_summary.csv``, written by
    ``qbjax tune --test``): tuned gains that crash in more held-out flights than the gains
    the run started from stay in the tuning folder only, and any gains installed at
    `target` before are removed, so that sweeps fly the hand-chosen ones.

    Returns:
        (installed, a sentence saying what was done).
    """
    folder, target = Path(folder), Path(target)
    summary = folder / "heldout_summary.csv"
    if not summary.is_file():
        raise ConfigError(f"{summary}: missing; the held-out test (--test) decides whether "
                          "gains are installed")
    s = pd.read_csv(summary).set_index("b").loc["tuned"]
    n = int(s["n"])
    safer = round(float(s["crash_b"]) * n) <= round(float(s["crash_a"]) * n)
    if safer:
        atomic.copy_file(folder / "gains.yaml", target)
        return True, f"tuned gains installed as {target}"
    target.unlink(missing_ok=True)
    return False, (f"tuned gains NOT installed (held-out crash rate {float(s['crash_b']):.3f} "
                   f"against {float(s['crash_a']):.3f} hand-chosen)")


# --- The job -----------------------------------------------------------------------------


def load_job(config: str | os.PathLike, *, steps: int | None = None,
             out: str | os.PathLike | None = None, sets: Sequence[str] = ()) -> TuneConfig:
    """The tuning config with `steps`, `out` and ``--set`` overrides (`sets`, ``KEY=VALUE``
    of the tuning file, ``tune.steps=3``, or of its study, ``study.sim.duration=10``)
    applied and validated."""
    if not sets:
        return load_tune_config(config, steps=steps, output=out)
    from qbjax.study.base import apply_overrides, blame_override, load_yaml, parse_overrides

    path = Path(config)
    raw = load_yaml(path) or {}
    ov = parse_overrides(list(sets))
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
        return parse_tune_config(apply_overrides(raw, ov), file=str(path), base=path.parent,
                                 steps=steps, output=out)
    except ConfigError as exc:
        msg = str(exc).replace(f"{path}: study: ", f"{path}: study.", 1)
        raise blame_override(ConfigError(msg), ov, str(path)) from None


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What a tuning job did.

    Attributes:
        config: the validated config it ran.
        folder: its output folder.
        state: the gradient tuner's final state (`best_z`, `best_val`, `history`, ...).
        gains: the best validated gains (written as ``gains.yaml``).
        history: the gradient tuner's history, as written.
        baseline_history, baseline_gains: the baseline's (None without `baseline`).
        heldout: per-rollout held-out metrics of each candidate (None without the test).
        summary: the paired comparisons against the starting gains (``heldout_summary.csv``).
        installed: whether the gains were installed (None without `install`).
    """

    config: TuneConfig
    folder: Path
    state: TuneState
    gains: Any
    history: pd.DataFrame
    baseline_history: pd.DataFrame | None = None
    baseline_gains: Any = None
    heldout: pd.DataFrame | None = None
    summary: pd.DataFrame | None = None
    installed: bool | None = None


def fmt(x: float) -> str:
    """A number for a progress bar ("-" for None or NaN)."""
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def progress_bar(total: int | None, initial: int, desc: str, unit: str, quiet: bool):
    """A tqdm bar on stderr (disabled when `quiet`)."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=quiet,
                file=sys.stderr, dynamic_ncols=True)


def run_job(config: str | os.PathLike | TuneConfig, *, out: str | os.PathLike | None = None,
            steps: int | None = None, sets: Sequence[str] = (), resume: bool = False,
            force: bool = False, baseline: bool = False, test: bool = False,
            test_n: int | None = None, install: bool = False, quiet: bool = False,
            log: Log | None = print) -> TuneResult:
    """Tune one controller as its tuning file says (module docstring).

    Args:
        config: the tuning file (or a config already validated: `out`, `steps` and `sets`
            then do not apply).
        out, steps, sets: override ``tune.output``, ``tune.steps`` and fields (`load_job`).
        resume: continue the run in the output folder from its checkpoint (refused when the
            checkpoint was written by another config).
        force: start over even if the output folder holds a run (else that is refused).
        baseline: also run the gradient-free baseline at the same flight budget.
        test: compare the starting and the tuned (and baseline) gains on the held-out set.
        test_n: held-out rollouts (default ``tune.test.rollouts``).
        install: run the held-out test, then install the gains if they crash no more often
            than the starting gains (`install_if_safer`).
        quiet: no progress bars.
        log: called with each line of the report (None: silent).

    Raises:
        ConfigError: a bad config or override, or an output folder that holds a run.
    """
    say = log or (lambda _: None)
    tc = config if isinstance(config, TuneConfig) else load_job(config, steps=steps, out=out,
                                                                 sets=sets)
    test = test or install  # the held-out test decides whether the gains are installed
    if test_n is not None and test_n < 1:
        raise ConfigError(f"test_n: must be >= 1, got {test_n}")
    folder = Path(tc.output)
    ck = folder / "checkpoints" / "tune.pkl"
    run_hash = tc.run_hash()
    state = resume_state(ck, run_hash, resume=resume, force=force, folder=folder)
    ck.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_yaml(tc.resolved(), folder / "resolved.yaml")

    problem = build_problem(tc)
    sched = tc.schedule
    t0 = time.perf_counter()
    if state is None:
        state = init_state(problem, sched)
    v_start = state.history[0]["val_loss"]
    bar = progress_bar(sched.steps, state.step, f"tune {tc.controller}", "step", quiet)

    def progress(row):
        bar.update(1)
        bar.set_postfix_str(f"loss {fmt(row['loss'])} |g| {fmt(row['grad_norm'])} "
                            f"w {fmt(row['smooth'])} val {fmt(row['val_loss'])} "
                            f"best {fmt(row['best_val'])}"
                            + (f" skipped {row['skipped']}" if row["skipped"] else "")
                            + (f" lr x{row['lr_scale']:g}" if row["lr_scale"] != 1 else ""))

    meta = {"run_hash": run_hash, "config": tc.source, "controller": tc.controller}
    try:
        state = run(problem, sched, state, checkpoint=ck, meta=meta, callback=progress)
    finally:
        bar.close()

    hist = history_frame(state.history, tc.controller, "gradient")
    write_history(hist, folder, "history")
    best = problem.space.gains(state.best_z)
    gmeta = {
        "tuned_by": "qbjax tune", "config": tc.source, "run_hash": run_hash,
        "steps": sched.steps, "rollouts": state.rollouts, "skipped_steps": state.skipped,
        "rollbacks": state.rollbacks,
        "best_step": state.best_step, "val_loss_start": v_start, "val_loss": state.best_val,
        "val_rollouts": tc.val_rollouts, "tuning_duration": tc.duration,
    }
    write_gains(tc, best, folder / "gains.yaml", gmeta)
    say(f"{tc.controller}: validated loss {v_start:.5f} -> {state.best_val:.5f} "
        f"(step {state.best_step}); {state.rollouts} training rollouts, "
        f"{state.skipped} steps skipped (non-finite or exploding gradient), "
        f"{state.rollbacks} rollbacks, "
        f"{time.perf_counter() - t0:.0f} s")
    say(f"gains: {folder / 'gains.yaml'}" + ("" if install else
        f" (not installed; --install installs them as {_rel(tc.gains)} after the "
        "held-out check)"))
    res = TuneResult(config=tc, folder=folder, state=state, gains=best, history=hist)

    candidates = {"default": problem.space.default, "tuned": best}
    if baseline:
        base = tc.baseline
        per_gen = base.population(problem.space.n_free()) * base.batch
        bbar = progress_bar(-(-base.rollouts // per_gen),  # generations: an ETA
                    0, f"{base.method} {tc.controller}", "gen", quiet)

        def bprog(row):
            bbar.update(1)
            bbar.set_postfix_str(f"rollouts {row['rollouts']} loss {fmt(row['loss'])} "
                                 f"val {fmt(row['val_loss'])} best {fmt(row['best_val'])}")

        try:
            bz, bhist = run_baseline(problem, base, callback=bprog)
        finally:
            bbar.close()
        bdf = history_frame(bhist, tc.controller, base.method)
        write_history(bdf, folder, "baseline_history")
        bgains = problem.space.gains(bz)
        write_gains(tc, bgains, folder / "baseline_gains.yaml",
                    {"tuned_by": f"qbjax tune --baseline ({base.method})",
                     "config": tc.source, "rollouts": int(bdf["rollouts"].max()),
                     "val_loss": float(bdf["best_val"].iloc[-1])})
        candidates["baseline"] = bgains
        target = float(bdf["best_val"].iloc[-1])
        reach = ho.rollouts_to_reach(hist, target)
        say(f"{base.method}: validated loss {target:.5f} after "
            f"{int(bdf['rollouts'].max())} rollouts; the gradient tuner reached it after "
            f"{fmt(reach)} rollouts")
        res = dataclasses.replace(res, baseline_history=bdf, baseline_gains=bgains)

    if test:
        sc = ho.heldout_scenarios(tc, test_n)
        table = ho.heldout_table(tc, problem, jax.device_get(candidates), sc)
        atomic.write_parquet(table, folder / "heldout.parquet")
        atomic.write_csv(table, folder / "heldout.csv")
        rows = [ho.compare(table, "default", b) for b in candidates if b != "default"]
        summary = pd.DataFrame(rows)
        atomic.write_csv(summary, folder / "heldout_summary.csv")
        for r in rows:
            say(f"held-out ({r['n']} rollouts) {r['a']} -> {r['b']}: RMSE "
                f"{r['rmse_a']:.4f} -> {r['rmse_b']:.4f} m (paired diff {r['d_rmse']:+.4f} "
                f"[{r['d_rmse_lo']:+.4f}, {r['d_rmse_hi']:+.4f}]), crash rate "
                f"{r['crash_a']:.3f} -> {r['crash_b']:.3f}")
        res = dataclasses.replace(res, heldout=table, summary=summary)
    if install:
        installed, msg = install_if_safer(folder, tc.gains)
        say(f"{tc.controller}: {msg}")
        res = dataclasses.replace(res, installed=installed)
    return res
