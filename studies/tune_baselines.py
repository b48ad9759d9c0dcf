"""The gradient tuner against CMA-ES and a random-search floor, over seeds, at equal budget.

    nice python studies/tune_baselines.py --only smc bsc aftc      # run missing cells, report
    python studies/tune_baselines.py --report                     # only rebuild the report

For each controller's tuning file (`configs/tune_<name>.yaml`) and each seed k (0, 1, 2 by
default) three methods tune from the same starting gains, in the same unconstrained gain
space z, on the same objective:

- ``gradient``: `qbjax.tune.run` with the file's schedule (120 steps of 4 flights: 480
  training flights);
- ``cmaes``: pycma's CMA-ES with its default population (4 + floor(3 ln n) for n tuned
  gains) and adaptation, from z = 0 with step size ``baseline.sigma0``;
- ``random``: i.i.d. Gaussian samples z ~ N(0, sigma0^2 I) around the starting gains, the
  best by training loss kept (a floor: CMA-ES without its adaptation).

Seed k is one training stream for all three methods (the file's ``tune.seed`` + 1000 k,
flown in the same order) and the seed of the two searches' own samples
(``baseline.seed`` + 1000 k). All three spend exactly the gradient run's training flights
(CMA-ES and random search: one flight per candidate, the candidates of a generation on the
same scenario), and all validate on the file's fixed validation set (true control laws,
full flight) after every 20 training flights; validation flights are not counted in the
budget of any method, and every method keeps its best validated point. The loss reported
against flights flown is that best validated loss so far.

Writes ``results/tuning/baselines/``: ``<name>/<method>_s<k>.csv`` (the history of one
cell) and ``<name>/<method>_s<k>_gains.yaml`` (its best gains); ``curves.csv`` (the best
validated loss of every cell on a grid of flights, with the median, min and max over
seeds), ``final.csv`` (final losses per cell), ``summary.md`` (tables: the final losses, and
the loss after 20 to 480 flights) and ``loss.png``
(median line and min-max band per method, one panel per controller). A cell whose history
exists is not run again (a killed batch resumes where it stopped; the gradient cells also
from their checkpoint). A gradient cell not finished when the report is made enters it
as ``<name>/gradient_s<k>.partial.csv`` (its history up to its last checkpoint), drawn
dashed and left out of the medians.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from qbjax import tune  # noqa: E402
from qbjax import tune as tio  # noqa: E402
from qbjax.atomic import write_csv  # noqa: E402

CONTROLLERS = ("smc", "bsc", "aftc", "flc", "pftc")  # in order of priority
METHODS = ("gradient", "cmaes", "random")
LABELS = {"gradient": "gradient (Adam)", "cmaes": "CMA-ES (pycma defaults)",
          "random": "random search"}
OUT = ROOT / "results" / "tuning" / "baselines"
SEED_STRIDE = 1000


def cell_config(name: str, k: int) -> tio.TuneConfig:
    """The tuning config of seed k: the file's, with training and search seeds moved."""
    tc = tio.load_tune_config(ROOT / "configs" / f"tune_{name}.yaml")
    seed = tc.seed + SEED_STRIDE * k
    if seed in (tc.val_seed, tc.study.seed):
        raise SystemExit(f"{name}: seed {k} gives training seed {seed}, a held-out stream's")
    base = dataclasses.replace(tc.baseline, seed=tc.baseline.seed + SEED_STRIDE * k,
                               rollouts=tc.schedule.steps * tc.batch,
                               val_every=tc.schedule.val_every * tc.batch)
    return dataclasses.replace(tc, seed=seed, baseline=base)


@functools.cache
def _problem(name: str) -> tune.Problem:
    return tio.build_problem(cell_config(name, 0))


def _run_hash(resolved: dict) -> str:
    """`TuneConfig.run_hash` of a resolved config read back from its YAML."""
    r = {"study": dict(resolved["study"]), "tune": dict(resolved["tune"])}
    # Written before these keys existed: their defaults are the behaviour of that code
    # (no rate term, no training uncertainty).
    r["tune"]["objective"] = {"rate_weight": 0.0, **r["tune"]["objective"]}
    r["tune"]["uncertainty"] = r["tune"].get("uncertainty") or {}
    for k in ("output", "gains", "test", "baseline", "checkpoint_every", "remat"):
        r["tune"].pop(k, None)
    r["study"] = {k: v for k, v in r["study"].items()
                  if k not in ("output", "execution", "record", "rollouts", "groups",
                               "stats", "success", "controllers", "gains_dir", "name")}
    return tune.config_hash(r)


def reuse_tuning(name: str) -> bool:
    """Take ``results/tuning/<name>/`` (made by `studies/tune_all.py`) as the gradient cell
    of seed 0 when its resolved config hashes as that cell's (the same run)."""
    import shutil

    import yaml

    src = ROOT / "results" / "tuning" / name
    dst = OUT / name / "gradient_s0.csv"
    if dst.is_file() or not (src / "history.csv").is_file():
        return False
    tc = cell_config(name, 0)
    if _run_hash(yaml.safe_load((src / "resolved.yaml").read_text())) != tc.run_hash():
        return False
    df = pd.read_csv(src / "history.csv")
    df.insert(2, "seed", 0)
    df.insert(3, "train_seed", tc.seed)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "gains.yaml", OUT / name / "gradient_s0_gains.yaml")
    write_csv(df, dst)
    print(f"{name} gradient seed 0: taken from {src.relative_to(ROOT)} (same config hash)")
    return True


def run_cell(name: str, method: str, k: int) -> float:
    """Run one (controller, method, seed) cell unless its history exists; wall seconds."""
    folder = OUT / name
    stem = f"{method}_s{k}"
    if (folder / f"{stem}.csv").is_file():
        return 0.0
    folder.mkdir(parents=True, exist_ok=True)
    tc = cell_config(name, k)
    # One problem per controller, its training stream swapped per seed: the compiled
    # rollouts are cached on the gain space, so the cells share them.
    problem = dataclasses.replace(_problem(name), sampler=tio.stream(tc.train_study, tc.seed))
    t0 = time.perf_counter()
    if method == "gradient":
        ck = folder / "checkpoints" / f"{stem}.pkl"
        ck.parent.mkdir(exist_ok=True)
        run_hash = tc.run_hash()
        state = None
        if ck.is_file():
            state, meta = tune.load_checkpoint(ck)
            if meta.get("run_hash") != run_hash:
                state = None
        state = tune.run(problem, tc.schedule, state, checkpoint=ck,
                         meta={"run_hash": run_hash})
        best_z, history = state.best_z, state.history
    else:
        best_z, history = tune.run_baseline(problem, dataclasses.replace(tc.baseline,
                                                                         method=method))
    df = tio.history_frame(history, name, method)
    df.insert(2, "seed", k)
    df.insert(3, "train_seed", tc.seed)
    tio.write_gains(tc, problem.space.gains(best_z), folder / f"{stem}_gains.yaml",
                    {"tuned_by": f"studies/tune_baselines.py ({method}, seed {k})",
                     "train_seed": tc.seed, "val_loss": float(df["best_val"].iloc[-1])})
    write_csv(df, folder / f"{stem}.csv")  # last: its presence marks the cell done
    (folder / f"{stem}.partial.csv").unlink(missing_ok=True)
    if method == "gradient":
        (folder / "checkpoints" / f"{stem}.pkl").unlink(missing_ok=True)
    return time.perf_counter() - t0


# --- Report ------------------------------------------------------------------------------


def load_cells(names) -> pd.DataFrame:
    """Every finished cell's history (``complete``), and the checkpointed history of a
    gradient cell still running or stopped (``complete`` False: flown up to its last
    checkpoint)."""
    frames = []
    for n in names:
        for p in sorted((OUT / n).glob("*_s*.csv")):
            if not p.name.endswith(".partial.csv"):
                frames.append(pd.read_csv(p).assign(complete=True))
        for p in sorted((OUT / n / "checkpoints").glob("gradient_s*.pkl")):
            k = int(p.stem.split("_s")[-1])
            if (OUT / n / f"gradient_s{k}.csv").is_file():
                continue
            state, _ = tune.load_checkpoint(p)
            df = tio.history_frame(state.history, n, "gradient")
            df.insert(2, "seed", k)
            df.insert(3, "train_seed", cell_config(n, k).seed)
            # Kept beside the results (checkpoints are not): the report can be rebuilt.
            write_csv(df, OUT / n / f"gradient_s{k}.partial.csv")
        for p in sorted((OUT / n).glob("*.partial.csv")):
            if not (OUT / n / p.name.replace(".partial", "")).is_file():
                frames.append(pd.read_csv(p).assign(complete=False))
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def best_so_far(h: pd.DataFrame, grid: np.ndarray) -> np.ndarray:
    """Best validated loss after each number of training flights in `grid` (a step
    function of the validations made so far)."""
    v = h.dropna(subset=["val_loss"]).sort_values("rollouts")
    r = v["rollouts"].to_numpy()
    b = np.minimum.accumulate(v["val_loss"].to_numpy())
    idx = np.searchsorted(r, grid, side="right") - 1
    return np.where(idx >= 0, b[np.clip(idx, 0, None)], np.nan)


def curves(cells: pd.DataFrame, step: int = 1) -> pd.DataFrame:
    rows = []
    for (name, method), g in cells.groupby(["controller", "method"], sort=False):
        budget = int(cells[cells["controller"] == name]["rollouts"].max())
        grid = np.arange(0, budget + 1, step)
        per_seed, partial = {}, {}
        for k, h in g.groupby("seed"):
            v = best_so_far(h, grid)
            if h["complete"].all():
                per_seed[int(k)] = v
            else:  # flown only up to its last validation
                v[grid > h.dropna(subset=["val_loss"])["rollouts"].max()] = np.nan
                partial[int(k)] = v
        if not per_seed:
            continue
        mat = np.vstack(list(per_seed.values()))
        df = pd.DataFrame({"controller": name, "method": method, "flights": grid,
                           "n_seeds": mat.shape[0], "median": np.median(mat, axis=0),
                           "min": mat.min(axis=0), "max": mat.max(axis=0)})
        for k, v in per_seed.items():
            df[f"seed{k}"] = v
        for k, v in partial.items():
            df[f"seed{k}_partial"] = v
        rows.append(df)
    return pd.concat(rows, ignore_index=True)


def flights_to_reach(h: pd.DataFrame, target: float) -> float:
    """Training flights after which the best validated loss is first <= target (NaN:
    never)."""
    return tio.rollouts_to_reach(h, target)


def finals(cells: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (name, method, k), h in cells.groupby(["controller", "method", "seed"], sort=False):
        rows.append({"controller": name, "method": method, "seed": int(k),
                     "train_seed": int(h["train_seed"].iloc[0]),
                     "complete": bool(h["complete"].all()),
                     "flights": int(h["rollouts"].max()),
                     "validations": int(h["val_loss"].notna().sum()),
                     "val_start": float(h["val_loss"].iloc[0]),
                     "val_final": float(h["best_val"].iloc[-1]),
                     "wall_s": float(h["wall"].max())})
    df = pd.DataFrame(rows)
    df["cmaes_median_final"] = np.nan
    df["flights_to_cmaes_median"] = np.nan
    # Flights each cell needed to reach the CMA-ES cells' median final loss.
    for name, g in df.groupby("controller"):
        cm = g[(g["method"] == "cmaes") & g["complete"]]["val_final"]
        if cm.empty:
            continue
        target = float(np.median(cm))
        for i in g.index:
            h = cells[(cells["controller"] == name) & (cells["method"] == df.at[i, "method"])
                      & (cells["seed"] == df.at[i, "seed"])]
            df.loc[i, "cmaes_median_final"] = target
            df.loc[i, "flights_to_cmaes_median"] = flights_to_reach(h, target)
    return df


def _mm(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x * 1e3:.3f}"


def markdown(fin: pd.DataFrame) -> str:
    lines = [
        "Best validated loss [mm of the objective] after the budget, per seed, and its "
        "median [min, max] over seeds; flights: training flights after which a run's best "
        "validated loss first reached the median final loss of the CMA-ES runs (never: "
        "not within the budget).",
        "",
        "| controller | method | seeds | budget [flights] | start | final loss per seed | "
        "median [min, max] | flights to CMA-ES median final, per seed | median |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    partial_note = False
    for (name, method), g in fin.groupby(["controller", "method"], sort=False):
        g = g.sort_values("seed")
        done = g[g["complete"]]
        v = done["val_final"].to_numpy()
        per_seed = [_mm(x) for x in v]
        per_seed += [f"({_mm(r['val_final'])} at {r['flights']})*"
                     for _, r in g[~g["complete"]].iterrows()]
        partial_note |= bool((~g["complete"]).any())
        reach = g["flights_to_cmaes_median"].to_numpy()
        no_target = bool(g["cmaes_median_final"].isna().all())  # no finished CMA-ES cell
        rs = "no CMA-ES run" if no_target else ", ".join("never" if not math.isfinite(r) and c else
                       "not yet*" if not math.isfinite(r) else str(int(r))
                       for r, c in zip(reach, g["complete"], strict=True))
        rd = done["flights_to_cmaes_median"].to_numpy()
        med = np.median(np.where(np.isfinite(rd), rd, np.inf)) if len(rd) else math.nan
        med_s = ("-" if no_target or not math.isfinite(med) and med != math.inf
                 else "never" if med == math.inf else f"{med:.0f}")
        stat = (f"{_mm(float(np.median(v)))} [{_mm(float(v.min()))}, {_mm(float(v.max()))}]"
                if len(v) else "-")
        lines.append(
            f"| {name} | {LABELS.get(method, method)} | {len(done)} | {int(g['flights'].max())} "
            f"| {_mm(float(g['val_start'].iloc[0]))} | {', '.join(per_seed)} "
            f"| {stat} | {rs} | {med_s} |")
    if partial_note:
        lines += ["", "\\* a gradient run stopped before its budget (time on a shared CPU): "
                  "its best validated loss at the flights it reached; it enters neither the "
                  "medians nor the seed counts."]
    return "\n".join(lines) + "\n"


def along_the_way(cur: pd.DataFrame, at=(20, 60, 120, 240, 480)) -> str:
    """The loss against flights flown as a table: median [min, max] over the finished seeds
    of the best validated loss after each of `at` training flights."""
    lines = ["Best validated loss [mm] after a number of training flights: median [min, max] "
             "over the finished seeds (the curves of `loss.png`, `curves.csv`).", "",
             "| controller | method | seeds | " + " | ".join(f"{a} flights" for a in at) + " |",
             "|---|---|---|" + "---|" * len(at)]
    for (name, method), c in cur.groupby(["controller", "method"], sort=False):
        c = c.set_index("flights")
        cells = []
        for a in at:
            if a not in c.index:
                cells.append("-")
                continue
            r = c.loc[a]
            cells.append(f"{_mm(r['median'])} [{_mm(r['min'])}, {_mm(r['max'])}]"
                         if r["n_seeds"] > 1 else _mm(r["median"]))
        lines.append(f"| {name} | {LABELS.get(method, method)} | {int(c['n_seeds'].iloc[0])} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure(cur: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    names = list(dict.fromkeys(cur["controller"]))
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.2), squeeze=False)
    colours = {"gradient": "C0", "cmaes": "C3", "random": "C7"}
    for ax, name in zip(axes[0], names, strict=True):
        for method in METHODS:
            c = cur[(cur["controller"] == name) & (cur["method"] == method)]
            if c.empty:
                continue
            col = colours[method]
            ax.step(c["flights"], c["median"] * 1e3, where="post", color=col, lw=1.4,
                    label=f"{LABELS[method]} (median of {int(c['n_seeds'].iloc[0])})")
            ax.fill_between(c["flights"], c["min"] * 1e3, c["max"] * 1e3, step="post",
                            color=col, alpha=0.2, lw=0)
            # (the concatenated curves carry every partial column: only this cell's count)
            for k in [x for x in c.columns if x.endswith("_partial") and c[x].notna().any()]:
                ax.step(c["flights"], c[k] * 1e3, where="post", color=col, lw=0.8, ls="--",
                        label=f"{LABELS[method]}, {k[:-8]} (stopped early)")
        ax.set_title(name.upper())
        if ax is not axes[0][0] and any(ln.get_linestyle() == "--" for ln in ax.get_lines()):
            ax.legend(fontsize=6)  # a run stopped early: say which, where it is drawn
        ax.set_xlabel("training flights flown")
        ax.set_yscale("log")
        fmt = matplotlib.ticker.FormatStrFormatter("%.3g")
        ax.yaxis.set_major_formatter(fmt)
        ax.yaxis.set_minor_formatter(fmt)
        ax.tick_params(axis="y", which="minor", labelsize=6)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("best validated loss [mm]")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Best validated loss against training flights; band: min-max over seeds",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def report(names) -> None:
    cells = load_cells(names)
    if cells.empty:
        print("no finished cells to report")
        return
    order = {n: i for i, n in enumerate(names)}
    cells = cells.sort_values(["controller", "method", "seed", "step"],
                              key=lambda s: s.map(order) if s.name == "controller" else s)
    cur = curves(cells)
    fin = finals(cells)
    write_csv(cur, OUT / "curves.csv")
    write_csv(fin, OUT / "final.csv")
    md = markdown(fin) + "\n" + along_the_way(cur)
    (OUT / "summary.md").write_text(md)
    figure(cur, OUT / "loss.png")
    print(md)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--seeds", type=int, default=3, help="seeds per method (0 .. n - 1)")
    ap.add_argument("--only-seeds", type=int, nargs="+", default=None,
                    help="run only these seeds (e.g. to spread cells over processes)")
    ap.add_argument("--report", action="store_true", help="only rebuild the report")
    ap.add_argument("--no-reuse", action="store_true",
                    help="fly the gradient cell of seed 0 even if results/tuning/<name>/ "
                    "holds the same run")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    if not args.report:
        for name in args.only:
            if "gradient" in args.methods and not args.no_reuse:
                reuse_tuning(name)
            # The searches (forward flights only) first, then the gradient runs (forward and
            # backward, several times dearer), seed by seed.
            for method in sorted(args.methods, key=lambda m: m == "gradient"):
                for k in args.only_seeds or range(args.seeds):
                    wall = run_cell(name, method, k)
                    if wall:
                        print(f"{name} {method} seed {k}: {wall:.0f} s", flush=True)
    report([n for n in CONTROLLERS if (OUT / n).is_dir()])
    return 0


if __name__ == "__main__":
    sys.exit(main())
