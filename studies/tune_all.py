"""Tune all five controllers, run the gradient-free baseline, and write the tuning report.

The baseline is the tuning file's ``tune.baseline`` (pycma's CMA-ES at the gradient run's
flight budget), one seed; `studies/tune_baselines.py` compares the methods over seeds.

    python studies/tune_all.py                 # tune smc, flc, bsc, pftc, aftc, then report
    python studies/tune_all.py --only smc flc  # some of them
    python studies/tune_all.py --report        # only rebuild the report from the folders

Each controller runs `qbjax.tune.run_job` on ``configs/tune_<name>.yaml`` with the baseline
and the held-out test (what `qbjax tune --baseline --install` runs), into
``results/tuning/<name>/``, and installs its gains in
``configs/gains/<name>.yaml`` if, on the held-out test, they crash no more often than the
hand-chosen gains (else any installed gains file is removed: sweeps fly the defaults).
The report (``results/tuning/``):

- ``summary.csv`` / ``summary.md``: per controller, held-out mean RMSE and crash rate with
  the hand-chosen, the gradient-tuned and the baseline's gains (95 % intervals; paired
  differences), the validated losses, and the rollouts each method needed;
- ``history.png``: the gradient tuner's validated and training loss against training
  rollouts (the comparison with gradient-free search, over seeds, is
  `studies/tune_baselines.py`; the one-seed baseline columns of ``summary.md`` are marked
  superseded there);
- ``tracking_<name>.png``: one held-out flight with the hand-chosen and the tuned gains.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from qbjax import atomic, tune  # noqa: E402
from qbjax.atomic import write_csv  # noqa: E402
from qbjax.core.rollout import rollout_one  # noqa: E402
from qbjax.errors import ConfigError  # noqa: E402
from qbjax.study import load_gains  # noqa: E402

CONTROLLERS = ("smc", "flc", "bsc", "pftc", "aftc")
OUT = ROOT / "results" / "tuning"


def run_one(name: str) -> float:
    """Tune `name` as ``qbjax tune configs/tune_<name>.yaml --baseline --install`` does
    (`qbjax.tune.run_job`): the gains are installed where sweeps load them unless they crash
    in more held-out flights than the hand-chosen ones (`qbjax.tune.install_if_safer`)."""
    t0 = time.perf_counter()
    cfg = ROOT / "configs" / f"tune_{name}.yaml"
    try:
        tune.run_job(cfg, out=OUT / name, force=True, baseline=True, install=True)
    except ConfigError as exc:
        raise SystemExit(f"qbjax tune {cfg}: {exc}") from None
    return time.perf_counter() - t0


def _interval(x, lo, hi, digits=4, scale=1.0):
    return f"{x * scale:.{digits}f} [{lo * scale:.{digits}f}, {hi * scale:.{digits}f}]"


def summary(names) -> pd.DataFrame:
    rows = []
    for name in names:
        folder = OUT / name
        if not (folder / "heldout_summary.csv").is_file():
            continue
        s = pd.read_csv(folder / "heldout_summary.csv").set_index("b")
        h = pd.read_csv(folder / "history.csv")
        bh = pd.read_csv(folder / "baseline_history.csv")
        t, b = s.loc["tuned"], s.loc["baseline"]
        base_final = float(bh["best_val"].iloc[-1])
        reach = tune.rollouts_to_reach(h, base_final)
        rows.append({
            "controller": name, "n_test": int(t["n"]),
            "rmse_default": t["rmse_a"], "rmse_default_lo": t["rmse_a_lo"],
            "rmse_default_hi": t["rmse_a_hi"],
            "rmse_tuned": t["rmse_b"], "rmse_tuned_lo": t["rmse_b_lo"],
            "rmse_tuned_hi": t["rmse_b_hi"],
            "d_rmse": t["d_rmse"], "d_rmse_lo": t["d_rmse_lo"], "d_rmse_hi": t["d_rmse_hi"],
            "tuned_better_share": t["b_better_rmse"],
            "crash_default": t["crash_a"], "crash_default_lo": t["crash_a_lo"],
            "crash_default_hi": t["crash_a_hi"],
            "crash_tuned": t["crash_b"], "crash_tuned_lo": t["crash_b_lo"],
            "crash_tuned_hi": t["crash_b_hi"],
            "d_crash": t["d_crash"], "d_crash_lo": t["d_crash_lo"],
            "d_crash_hi": t["d_crash_hi"],
            "cost_default": t["cost_a"], "cost_tuned": t["cost_b"],
            "rmse_baseline": b["rmse_b"], "rmse_baseline_lo": b["rmse_b_lo"],
            "rmse_baseline_hi": b["rmse_b_hi"], "crash_baseline": b["crash_b"],
            "cost_baseline": b["cost_b"],
            "val_default": float(h["val_loss"].iloc[0]),
            "val_tuned": float(h["best_val"].iloc[-1]),
            "val_baseline": base_final,
            "rollouts_gradient": int(h["rollouts"].max()),
            "rollouts_baseline": int(bh["rollouts"].max()),
            "rollouts_to_baseline_final": reach,
            "fraction_of_baseline_budget": reach / float(bh["rollouts"].max()),
            "wall_gradient_s": float(h["wall"].max()),
            "wall_baseline_s": float(bh["wall"].max()),
            "skipped_steps": int(h["skipped"].max()),
        })
    return pd.DataFrame(rows)


SUPERSEDED = (
    "Held-out results of the installed gains, made by `python studies/tune_all.py`. The "
    "columns `baseline RMSE`, the third validated loss and `rollouts to baseline's final "
    "loss` are the **former comparison, superseded**: they come from a hand-written CMA-ES "
    "that ran 5-7 generations of 66-90 flights with its step size barely moving "
    "(0.5 -> 0.41-0.59), one seed (`<ctrl>/baseline_history.csv`). They do not measure what "
    "a gradient-free tuner reaches; the comparison against pycma's CMA-ES with its defaults "
    "and a random search, over seeds, is `baselines/summary.md`.")
"""The note atop ``summary.md``: its baseline columns are kept, and said to be superseded."""


def markdown(df: pd.DataFrame) -> str:
    lines = [
        SUPERSEDED,
        "",
        "| controller | held-out flights | held-out RMSE, hand-chosen [mm] | tuned [mm] | "
        "paired diff [mm] | crashes hand-chosen | tuned | baseline RMSE [mm] | validated loss "
        "hand / tuned / baseline | rollouts to baseline's final loss |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in df.iterrows():
        def iv(key, digits, scale=1.0, r=r):
            return _interval(r[key], r[f"{key}_lo"], r[f"{key}_hi"], digits, scale)

        frac = r["fraction_of_baseline_budget"]
        reach = ("never" if math.isnan(r["rollouts_to_baseline_final"]) else
                 f"{int(r['rollouts_to_baseline_final'])} of {int(r['rollouts_baseline'])} "
                 f"({frac:.0%})")
        n = int(r["n_test"])

        def crashes(key, r=r, n=n):
            return (f"{round(r[key] * n)} ({100 * r[key]:.1f} % [{100 * r[key + '_lo']:.1f}, "
                    f"{100 * r[key + '_hi']:.1f}])")

        lines.append(
            f"| {r['controller']} | {n} | {iv('rmse_default', 2, 1e3)} "
            f"| {iv('rmse_tuned', 2, 1e3)} "
            f"| {iv('d_rmse', 2, 1e3)} | {crashes('crash_default')} | {crashes('crash_tuned')} "
            f"| {iv('rmse_baseline', 2, 1e3)} "
            f"| {r['val_default'] * 1e3:.3f} / {r['val_tuned'] * 1e3:.3f} / "
            f"{r['val_baseline'] * 1e3:.3f} "
            f"| {reach} |")
    return "\n".join(lines) + "\n"


def history_figure(names) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in names if (OUT / n / "history.csv").is_file()]
    if not names:
        return
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.0), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        h = pd.read_csv(OUT / name / "history.csv")
        v = h.dropna(subset=["val_loss"])
        ax.plot(v["rollouts"], v["val_loss"] * 1e3, "o-", ms=3, label="gradient (validated)")
        tr = h.dropna(subset=["loss"])
        ax.plot(tr["rollouts"], tr["loss"] * 1e3, "-", alpha=0.35, lw=0.8,
                label="gradient (training batch)")
        # The one-seed baseline of each folder is not drawn: the comparison with gradient-free
        # search over seeds is `studies/tune_baselines.py` (baselines/loss.png).
        ax.set_title(name.upper())
        ax.set_xlabel("training rollouts")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("loss [mm]")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    atomic.write(OUT / "history.png", lambda p: fig.savefig(p, dpi=130, format="png"))
    plt.close(fig)


def tracking_figure(name: str, scenario: int = 0) -> None:
    """One held-out flight, hand-chosen against tuned gains: x-y path and |e|(t)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tc = tune.load_tune_config(ROOT / "configs" / f"tune_{name}.yaml")
    problem = tune.build_problem(tc)
    sc = jax.tree.map(lambda v: v[scenario], tune.heldout_scenarios(tc, scenario + 1))
    cfg = problem.eval_sim.replace(record_every=10)
    tuned = load_gains(name, OUT / name / "gains.yaml")
    recs = {}
    for label, g in (("hand-chosen", problem.space.default), ("tuned", tuned)):
        out = rollout_one(cfg, name, g, problem.nominal, sc)
        recs[label] = jax.tree.map(np.asarray, out["record"]), float(out["rmse"])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.0, 3.4))
    rec0 = recs["hand-chosen"][0]
    a1.plot(rec0["ref"][:, 0], rec0["ref"][:, 1], "k--", lw=1, label="reference")
    for label, (rec, rmse) in recs.items():
        pos = rec["state"][:, [0, 2, 4]]
        a1.plot(pos[:, 0], pos[:, 1], lw=1, label=f"{label} (RMSE {rmse * 1e3:.1f} mm)")
        err = np.linalg.norm(rec["ref"] - pos, axis=1)
        a2.plot(rec["t"], err * 1e3, lw=0.9, label=label)
    a1.set_xlabel("x [m]")
    a1.set_ylabel("y [m]")
    a1.set_aspect("equal", adjustable="datalim")
    a1.legend(fontsize=7)
    a2.set_xlabel("t [s]")
    a2.set_ylabel("|position error| [mm]")
    a2.set_yscale("log")
    a2.set_ylim(bottom=0.05)  # the flight starts on the reference: |e| = 0 at t = 0
    a2.legend(fontsize=7)
    onset = float(sc.fault.onset)
    if math.isfinite(onset):
        a2.axvline(onset, color="r", lw=0.8, alpha=0.5)
    fig.suptitle(f"{name.upper()}: held-out scenario {scenario} of {tc.study.name}")
    fig.tight_layout()
    atomic.write(OUT / f"tracking_{name}.png",
                 lambda p: fig.savefig(p, dpi=130, format="png"))
    plt.close(fig)


def report(names) -> None:
    df = summary(names)
    if df.empty:
        print("no finished tunings to report")
        return
    write_csv(df, OUT / "summary.csv")
    atomic.write_text(markdown(df), OUT / "summary.md")
    history_figure(names)
    for name in df["controller"]:
        tracking_figure(name)
    print(markdown(df))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument("--report", action="store_true", help="only rebuild the report")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    if not args.report:
        for name in args.only:
            wall = run_one(name)
            print(f"{name}: {wall:.0f} s", flush=True)
    report(CONTROLLERS)
    return 0


if __name__ == "__main__":
    sys.exit(main())
