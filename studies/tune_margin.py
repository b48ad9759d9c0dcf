"""Crash rates of tuned gains on the study and beyond it: how much stability margin is left.

    python studies/tune_margin.py                    # pftc and aftc, 1000 flights a set
    python studies/tune_margin.py --only aftc --n 400 --gains "aftc:rate only=gains.yaml"

For each controller, the hand-chosen gains, the tuned ones
(``results/tuning/<name>/gains.yaml``) and any ``--gains controller:label=file`` fly three
sets of scenarios with the true laws: the study of ``configs/tune_<name>.yaml`` (its first n
rollouts, the held-out test), and the same study with the actuator bandwidth omega_act drawn
within +-25 % and +-30 % of nominal instead (the study: +-20 %). The slow-rotor corner is
where tuned attitude loops lose stability (``results/tuning/README.md``). Written:
``results/tuning/margin/margin.csv`` and ``margin.md`` (crashes with Wilson 95 % intervals,
the bandwidth range of the crashed flights, mean RMSE of the others, and their largest tilt
and RMS attitude rate). With ``--ringing LABEL``, the study's flights that crash with the
gains LABEL fly again with those and with the tuned gains, recorded: ``ringing_<name>.png``
(pitch rate against time) and ``ringing.md`` (when each crash came, and from when on the
vehicle rang: 2-s RMS pitch and roll rate above 0.4 rad/s).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from qbjax import tune  # noqa: E402
from qbjax import tune as tio  # noqa: E402
from qbjax.atomic import write_csv  # noqa: E402
from qbjax.core.rollout import make_rollout  # noqa: E402
from qbjax.stats import wilson_interval  # noqa: E402
from qbjax.study import Distribution, load_gains  # noqa: E402
from qbjax.study.sampling import make_sampler  # noqa: E402

OUT = ROOT / "results" / "tuning"
WIDTHS = (None, 25, 30)  # None: the study's own omega_act distribution


def scenario_sets(tc, n: int):
    """(label, scenarios) for the study and its widened-bandwidth variants."""
    nom = float(tc.study.nominal().omega_act)
    for pct in WIDTHS:
        study = tc.study
        label = "study"
        if pct is not None:
            lo, hi = nom * (1 - pct / 100), nom * (1 + pct / 100)
            wide = Distribution("uniform", low=lo, high=hi)
            study = study.replace(uncertainty={**study.uncertainty, "omega_act": wide})
            label = f"omega_act +-{pct} %"
        yield label, make_sampler(study)(jnp.arange(n, dtype=jnp.int32))[0]


def evaluate(name: str, n: int, extra: dict[str, Path], chunk: int = 250,
             ringing: str | None = None) -> list[dict]:
    """Rows of the table for controller `name`; `extra`: label -> gains file."""
    tc = tio.load_tune_config(ROOT / "configs" / f"tune_{name}.yaml")
    problem = tio.build_problem(tc)
    cands = {"hand-chosen": problem.space.default,
             "tuned": load_gains(name, OUT / name / "gains.yaml")}
    cands.update({k: load_gains(name, v) for k, v in extra.items()})
    rows = []
    for set_label, sc in scenario_sets(tc, n):
        om = np.asarray(sc.params.omega_act)
        for label, g in cands.items():
            parts = [tune.evaluate(problem, g, jax.tree.map(lambda v, s=s: v[s:s + chunk], sc))
                     for s in range(0, n, chunk)]
            out = {k: np.concatenate([p[k] for p in parts])
                   for k in ("crashed", "rmse", "max_tilt", "rate_rms")}
            cr = out["crashed"].astype(bool)
            lo, hi = wilson_interval(int(cr.sum()), n, 0.95)
            ok = ~cr
            rows.append({
                "controller": name, "scenarios": set_label, "gains": label, "n": n,
                "crashes": int(cr.sum()), "crash_lo": lo, "crash_hi": hi,
                "crash_omega_min": float(om[cr].min()) if cr.any() else np.nan,
                "crash_omega_max": float(om[cr].max()) if cr.any() else np.nan,
                "rmse_mm": 1e3 * float(out["rmse"][ok].mean()),
                "max_tilt_deg_p99": float(np.degrees(np.percentile(out["max_tilt"][ok], 99))),
                "rate_rms_median": float(np.median(out["rate_rms"][ok])),
            })
            print(f"{name} {set_label:>16} {label:>24}: {rows[-1]['crashes']:4d} crashes "
                  f"of {n}, RMSE {rows[-1]['rmse_mm']:.2f} mm", flush=True)
            if set_label == "study" and label == ringing and cr.any():
                ringing_figure(name, problem, sc, np.nonzero(cr)[0][:4],
                               {label: g, "tuned": cands["tuned"]})
    return rows


RING_RATE = 0.4  # [rad/s] 2-s RMS pitch and roll rate; the square's corners stay under it
RING_WINDOW = 2.0  # [s]


def ringing_figure(name: str, problem, sc, idx: np.ndarray, cands: dict) -> None:
    """Pitch rate of the flights `idx` with each of `cands`; writes the figure and table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qbjax.core import plant

    sub = jax.tree.map(lambda v: v[idx], sc)
    cfg = problem.eval_sim.replace(record_every=2, block=2)
    per = int(round(RING_WINDOW / (2 * cfg.dt_control)))  # recorded samples per window
    fig, axes = plt.subplots(len(idx), 1, figsize=(8.0, 1.9 * len(idx)), sharex=True,
                             squeeze=False)
    lines = [f"### {name.upper()}", "",
             f"{RING_WINDOW:g}-s RMS pitch and roll rate, over the windows that start at least "
             f"{RING_WINDOW:g} s after the fault onset (its transient apart) and end before "
             "any crash.", "",
             "| scenario | omega_act [rad/s] | gains | crash time [s] | largest 2-s RMS "
             f"rate [rad/s] | above {RING_RATE:g} rad/s from [s] |", "|---|---|---|---|---|---|"]
    onset = float(np.asarray(sc.fault.onset)[idx[0]])
    for label, g in cands.items():
        out = jax.device_get(make_rollout(cfg, name)(g, problem.nominal, sub))
        rec = out["record"]
        for j, i in enumerate(idx):
            t, st = rec["t"][j], rec["state"][j]
            ct = float(out["crash_time"][j])
            n_win = len(t) // per
            tw = t[: n_win * per].reshape(n_win, per)
            r2 = (st[:, plant.THD] ** 2 + st[:, plant.PHD] ** 2)[: n_win * per]
            w = np.sqrt(r2.reshape(n_win, per).mean(1))
            use = (tw[:, 0] >= onset + RING_WINDOW) & (tw[:, -1] < ct)
            above = np.nonzero(use & (w > RING_RATE))[0]
            ring = f"{tw[above[0], 0]:.0f}" if above.size else "never"
            crash = f"{ct:.1f}" if np.isfinite(ct) else "no crash"
            om = float(np.asarray(sc.params.omega_act)[i])
            lines.append(f"| {int(i)} | {om:.2f} | {label} | {crash} | "
                         f"{w[use].max():.2f} | {ring} |")
            flying = t < ct
            ax = axes[j, 0]
            ax.plot(t[flying], np.degrees(st[flying, plant.THD]), lw=0.6, label=label,
                    zorder=3 if label == list(cands)[0] else 2)
            ax.set_ylabel("pitch rate [deg/s]", fontsize=8)
            ax.set_title(f"scenario {int(i)}, omega_act {om:.2f} rad/s", fontsize=8)
    for ax in axes[:, 0]:
        ax.axvline(onset, color="r", lw=0.8, alpha=0.5)
        ax.set_ylim(-100, 100)
        ax.legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{name.upper()}: the study's flights that crash with the "
                 f"{list(cands)[0]} gains (red: fault onset)", fontsize=9)
    fig.tight_layout()
    fig.savefig(OUT / "margin" / f"ringing_{name}.png", dpi=120)
    plt.close(fig)
    with open(OUT / "margin" / "ringing.md", "a") as f:
        f.write("\n".join(lines) + "\n\n")


def markdown(df: pd.DataFrame) -> str:
    lines = ["| controller | scenarios | gains | crashes [95 % interval] | omega_act of the "
             "crashed [rad/s] | RMSE of the others [mm] | p99 largest tilt [deg] | median RMS "
             "attitude rate [rad/s] |", "|---|---|---|---|---|---|---|---|"]
    for r in df.itertuples():
        om = (f"{r.crash_omega_min:.2f}-{r.crash_omega_max:.2f}" if r.crashes else "-")
        lines.append(f"| {r.controller} | {r.scenarios} | {r.gains} | {r.crashes} / {r.n} "
                     f"[{100 * r.crash_lo:.1f}, {100 * r.crash_hi:.1f} %] | {om} | "
                     f"{r.rmse_mm:.2f} | {r.max_tilt_deg_p99:.1f} | {r.rate_rms_median:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=["pftc", "aftc"])
    ap.add_argument("--n", type=int, default=1000, help="flights per set of scenarios")
    ap.add_argument("--gains", action="append", default=[], metavar="CTRL:LABEL=FILE",
                    help="more gains of controller CTRL to compare (repeatable)")
    ap.add_argument("--ringing", metavar="LABEL",
                    help="record the study's flights that crash with the gains LABEL")
    args = ap.parse_args(argv)
    extra: dict[str, dict[str, Path]] = {name: {} for name in args.only}
    for item in args.gains:
        head, sep, path = item.partition("=")
        name, colon, label = head.partition(":")
        if not (sep and colon and label) or name not in extra or not Path(path).is_file():
            ap.error(f"--gains {item!r}: expected CTRL:LABEL=FILE, CTRL one of {args.only}, "
                     "and an existing file")
        extra[name][label] = Path(path)
    (OUT / "margin").mkdir(parents=True, exist_ok=True)
    (OUT / "margin" / "ringing.md").unlink(missing_ok=True)
    rows = [r for name in args.only
            for r in evaluate(name, args.n, extra[name], ringing=args.ringing)]
    df = pd.DataFrame(rows)
    write_csv(df, OUT / "margin" / "margin.csv")
    (OUT / "margin" / "margin.md").write_text(markdown(df))
    print(markdown(df))
    return 0


if __name__ == "__main__":
    sys.exit(main())
