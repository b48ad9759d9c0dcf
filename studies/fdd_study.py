"""The fault detector under fault15's full uncertainty: false alarms, misses, delay, ROC.

Scenarios are drawn from configs/fault15.yaml (parameter uncertainty, default sensor noise,
random gyroscopic disturbance) with wind and gusts added (`WIND`: a steady U(-0.2, 0.2)
m/s^2 per horizontal axis and a U(0, 0.3) m/s^2 gust per horizontal axis at U(0.1, 0.5)
Hz, the size of results/chapter5's "fault+dist" case).

1. False alarms: --healthy fault-free 84 s squares flown by AFTC-FDD with its default
   detector; a detection is a false alarm. With none in n flights the one-sided 95 % upper
   bound on the per-flight rate is 1 - 0.05^(1/n).
2. Misses and delay against magnitude (2-60 %) and shape (abrupt; incipient, a 5 s ramp;
   intermittent, 4 s period at 50 % duty), rotor 1..4 in turn, onset 20 s, flights of
   40 s: a miss is no detection by 40 s (20 s after the onset); delay = detection - onset.
   AFTC-FDD in closed loop with its default detector.
3. The threshold/persistence trade-off (ROC). Before its first detection AFTC flies exactly
   as SMC (its nominal law), so the detector's decisions for any threshold and persistence
   can be replayed offline on SMC flights: the estimator
   (`qbjax.core.controllers.fdd.update`) is run over each recorded flight, and the relative
   loss series decides. Healthy set: the first --roc fault-free flights of (1); faulty set:
   the same scenarios with 15 % abrupt loss of rotor 1..4 at 20 s, a detection counting if
   it falls within 1 s of the onset. For each persistence P, a flight is flagged at
   threshold h iff the P-period
   running minimum of some rotor's relative loss exceeds h; its largest such minimum is the
   flight's statistic, and sweeping h traces the ROC.

Writes results/fdd/: false_alarms.csv, detection.csv (per magnitude x shape), roc.csv,
summary.md, detection.png, roc.png.

Usage: python studies/fdd_study.py [--healthy 300] [--per-cell 16] [--roc 100]
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pandas as pd
import yaml

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from qbjax.core.controllers import (
    fdd,  # noqa: E402
    get_controller,  # noqa: E402
)
from qbjax.core.reference import Square  # noqa: E402
from qbjax.core.rollout import SimConfig, make_rollout  # noqa: E402
from qbjax.core.scenario import make_fault, no_fault  # noqa: E402
from qbjax.study import parse_study  # noqa: E402
from qbjax.study.sampling import sample_scenarios  # noqa: E402

STUDY = "configs/fault15.yaml"
WIND = {
    "wind_x": {"dist": "uniform", "low": -0.2, "high": 0.2},
    "wind_y": {"dist": "uniform", "low": -0.2, "high": 0.2},
    "gust_x": {"dist": "uniform", "low": 0.0, "high": 0.3},
    "gust_y": {"dist": "uniform", "low": 0.0, "high": 0.3},
    "gust_freq": {"dist": "uniform", "low": 0.1, "high": 0.5},
    "gust_phase": {"dist": "uniform", "low": 0.0, "high": 6.283185307179586},
}
MAGNITUDES = (0.02, 0.05, 0.08, 0.10, 0.15, 0.20, 0.30, 0.45, 0.60)
SHAPES = {"abrupt": {}, "incipient": {"ramp": 5.0}, "intermittent": {"period": 4.0, "duty": 0.5}}
ONSET = 20.0
PERSIST = (1, 3, 5, 10, 20, 40)
CHUNK = 50


def study_with_wind(path: str = STUDY):
    """fault15 with wind and gusts added (module docstring); the fault is set per flight."""
    raw = yaml.safe_load(Path(path).read_text())
    raw = copy.deepcopy(raw)
    raw["disturbance"] = {**raw.get("disturbance", {}), **WIND}
    return parse_study(raw, file=f"{path} + wind", base=Path(path).parent.resolve())


def healthy_scenarios(study, indices):
    scs, _ = sample_scenarios(study, np.asarray(indices))
    n = len(indices)
    return scs.replace(fault=jax.tree.map(lambda v: jnp.broadcast_to(v, (n, *v.shape)),
                                          no_fault()))


def with_fault(scs, rotors, k, shape, **kw):
    faults = [make_fault([k if r == i + 1 else 0.0 for i in range(4)], ONSET, shape, **kw)
              for r in rotors]
    return scs.replace(fault=jax.tree.map(lambda *v: jnp.stack(v), *faults))


def fly_aftc(cfg, study, scs):
    out = {}
    g = get_controller("aftc").default_gains()
    run = make_rollout(cfg, "aftc")
    n = scs.init.shape[0]
    for a in range(0, n, CHUNK):
        part = jax.tree.map(lambda v, a=a: v[a:a + CHUNK], scs)
        o = jax.tree.map(np.asarray, run(g, study.nominal(), part))
        for k, v in {**{k: o[k] for k in ("crashed", "pf_rmse", "max_err")},
                     **{k: o["ctrl"][k] for k in ("fdd_detected", "fdd_time", "fdd_rotor",
                                                   "fdd_k", "fdd_delay",
                                                   "fdd_false_alarm")}}.items():
            out.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in out.items()}


def _replay_statistic(study, cfg, scs, window):
    """Per flight and persistence P: the largest P-period running minimum of any rotor's
    relative loss while the estimator runs, inside `window` (t0, t1) [s]. SMC flights
    (what AFTC flies before a detection), estimator replayed offline."""
    prm = fdd.default_params()
    nominal = study.nominal()
    run = make_rollout(cfg.replace(record_every=1), "smc")
    g = get_controller("smc").default_gains()

    def replay(meas, F):
        def step(st, xs):
            m, f, t = xs
            st = fdd.update(prm, nominal, st, m, t, cfg.dt_control)
            live = m[4] > prm.z_gate
            return fdd.record_command(nominal, st, f), (fdd.loss_estimate(st), live)

        ts = jnp.arange(meas.shape[0], dtype=meas.dtype) * cfg.dt_control
        return jax.lax.scan(step, fdd.init(prm, nominal), (meas, F, ts))[1]

    replay = jax.jit(jax.vmap(replay))
    t = np.arange(cfg.n_control) * cfg.dt_control
    inside = (t >= window[0]) & (t < window[1])
    stats = []
    n = scs.init.shape[0]
    for a in range(0, n, CHUNK // 2):
        part = jax.tree.map(lambda v, a=a: v[a:a + CHUNK // 2], scs)
        rec = run(g, nominal, part)["record"]
        k_hat, live = jax.tree.map(np.asarray, replay(rec["meas"], rec["F_cmd"]))
        k_hat = np.where(live[..., None], k_hat, -np.inf)  # frozen: never over a threshold
        per = []
        for P in PERSIST:
            # running minimum over the last P periods (the count needs P in a row)
            win = np.lib.stride_tricks.sliding_window_view(k_hat, P, axis=1).min(axis=-1)
            t_end = t[P - 1:]
            ok = inside[P - 1:] & (t_end >= window[0])
            per.append(np.where(ok[None, :, None], win, -np.inf).max(axis=(1, 2)))
        stats.append(np.stack(per, axis=1))
    return np.concatenate(stats)  # (n, len(PERSIST))


def _table(df):
    cols = list(df.columns)
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in df.itertuples(index=False):
        out.append("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v)
                                     for v in r) + " |")
    return "\n".join(out)


def roc_study(study, n, magnitude, window, out_dir, suffix=""):
    """Part 3 of the module docstring: roc<suffix>.csv/.png and the summary's lines."""
    cfg_roc = SimConfig(square=Square(altitude=0.5))
    hs = healthy_scenarios(study, np.arange(n))
    stat_h = _replay_statistic(study, cfg_roc, hs, (0.0, cfg_roc.square.duration))
    dur = float(np.ceil(ONSET + window + 1.0))
    cfg_f = SimConfig(square=Square(altitude=0.5, duration=dur))
    fs = with_fault(hs, [1 + i % 4 for i in range(n)], magnitude, "abrupt")
    stat_f = _replay_statistic(study, cfg_f, fs, (ONSET, ONSET + window))
    thresholds = np.round(np.arange(0.01, 0.151, 0.005), 4)
    rows = []
    for j, P in enumerate(PERSIST):
        for thr in thresholds:
            rows.append({"persist": P, "threshold": thr,
                         "false_alarm_rate": float(np.mean(stat_h[:, j] > thr)),
                         "detection_rate": float(np.mean(stat_f[:, j] > thr))})
    roc = pd.DataFrame(rows)
    roc.to_csv(out_dir / f"roc{suffix}.csv", index=False)
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for P in PERSIST:
        s = roc[roc.persist == P]
        ax.plot(s.false_alarm_rate, s.detection_rate, "o-", ms=3, label=f"persist {P}")
    d0 = roc[(roc.persist == 10) & np.isclose(roc.threshold, 0.07)]
    ax.plot(d0.false_alarm_rate, d0.detection_rate, "k*", ms=12, label="default")
    ax.set(xlabel=f"false-alarm rate ({n} healthy 84 s flights)",
           ylabel=f"detected within {window:g} s ({100 * magnitude:g} % abrupt)",
           xlim=(-0.02, 1.02), ylim=(-0.02, 1.02))
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / f"roc{suffix}.png", dpi=120)
    plt.close(fig)
    best = []
    for P in PERSIST:
        s = roc[(roc.persist == P) & (roc.false_alarm_rate == 0.0)]
        if len(s):
            r = s.iloc[0]
            best.append({"persist": P, "threshold": r.threshold,
                         "detection_rate": r.detection_rate})
    return ["## Threshold and persistence (ROC)", "",
            f"Replayed offline on SMC flights (module docstring): {n} healthy 84 s flights "
            f"and the same {n} scenarios with {100 * magnitude:g} % abrupt loss (rotors 1-4 "
            f"in turn) at 20 s, detected within {window:g} s. Lowest threshold with no false "
            "alarm, per persistence, and its detection rate:", "", _table(pd.DataFrame(best)),
            "", f"![](roc{suffix}.png)"]


def detection_figure(det: pd.DataFrame, per_cell: int, path: Path) -> None:
    """Missed-detection rate and median delay against magnitude, one line per shape."""
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ticks = [100 * k for k in MAGNITUDES]
    for shape, style in zip(SHAPES, ("o-", "s--", "^:"), strict=True):
        s = det[det["shape"] == shape]
        ax[0].plot(100 * s.magnitude, s.miss_rate, style, label=shape)
        ax[1].plot(100 * s.magnitude, s.delay_median, style, label=shape)
    ax[0].set(ylabel="missed (no detection 20 s after onset)")
    ax[1].set(ylabel="median delay [s]", yscale="log")
    for a in ax:
        a.set_xscale("log")
        a.minorticks_off()
        a.set_xticks(ticks, [f"{t:g}" for t in ticks])
        a.set_xlabel("loss [%]")
    ax[0].legend()
    fig.suptitle(f"FDD: {per_cell} flights per point, rotors 1-4, fault15 + wind")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--healthy", type=int, default=300)
    ap.add_argument("--per-cell", type=int, default=16)
    ap.add_argument("--roc", type=int, default=100)
    ap.add_argument("--roc-magnitude", type=float, default=0.15,
                    help="loss of the faulty set of the ROC")
    ap.add_argument("--roc-window", type=float, default=1.0,
                    help="a detection counts within this long after the onset [s]")
    ap.add_argument("--only-roc", action="store_true",
                    help="only the ROC (writes roc_<magnitude>.csv/.png/.md)")
    ap.add_argument("--out", default="results/fdd")
    args = ap.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    study = study_with_wind()
    t0 = time.perf_counter()
    if args.only_roc:
        roc_md = roc_study(study, args.roc, args.roc_magnitude, args.roc_window, out_dir,
                           suffix=f"_{round(100 * args.roc_magnitude)}")
        (out_dir / f"roc_{round(100 * args.roc_magnitude)}.md").write_text(
            "\n".join(roc_md + ["", f"Wall time {time.perf_counter() - t0:.0f} s."]))
        print("\n".join(roc_md))
        return
    md = ["# The fault detector under fault15's uncertainty, noise, gyroscopic term and wind",
          "", f"`python studies/fdd_study.py --healthy {args.healthy} --per-cell "
          f"{args.per_cell} --roc {args.roc}`; scenarios of `{STUDY}` with wind and gusts "
          "added (module docstring of `studies/fdd_study.py`); default detector "
          f"(threshold {float(fdd.default_params().threshold):g}, persistence "
          f"{int(fdd.default_params().persist)} periods).", ""]

    # 1. False alarms over full healthy squares.
    cfg = SimConfig(square=Square(altitude=0.5))
    h = fly_aftc(cfg, study, healthy_scenarios(study, np.arange(args.healthy)))
    n_fa = int(h["fdd_detected"].sum())
    bound = 1.0 - 0.05 ** (1.0 / args.healthy)
    pd.DataFrame({"rollout": np.arange(args.healthy), "detected": h["fdd_detected"],
                  "fdd_time": h["fdd_time"], "crashed": h["crashed"],
                  "max_err": h["max_err"]}).to_csv(out_dir / "false_alarms.csv", index=False)
    md += ["## False alarms", "",
           f"{n_fa} detections in {args.healthy} fault-free 84 s flights "
           f"({int(h['crashed'].sum())} crashes). "
           + (f"95 % upper bound on the per-flight false-alarm rate: 1 - 0.05^(1/"
              f"{args.healthy}) = {100 * bound:.2f} %." if n_fa == 0 else ""), ""]
    print(md[-2], flush=True)

    # 2. Misses and delay against magnitude and shape.
    cfg40 = SimConfig(square=Square(altitude=0.5, duration=40.0))
    base = healthy_scenarios(study, 10_000 + np.arange(args.per_cell))
    rotors = [1 + i % 4 for i in range(args.per_cell)]
    rows = []
    for shape, kw in SHAPES.items():
        for k in MAGNITUDES:
            o = fly_aftc(cfg40, study, with_fault(base, rotors, k, shape, **kw))
            d = o["fdd_delay"]
            hit = np.isfinite(d)
            right = hit & (o["fdd_rotor"] == np.asarray(rotors))
            rows.append({"shape": shape, "magnitude": k, "flights": args.per_cell,
                         "missed": int((~hit).sum()), "miss_rate": float((~hit).mean()),
                         "isolated": int(right.sum()),
                         "false_alarms": int(o["fdd_false_alarm"].sum()),
                         "delay_median": float(np.median(d[hit])) if hit.any() else np.nan,
                         "delay_p90": float(np.quantile(d[hit], 0.9)) if hit.any() else np.nan,
                         "k_err_max": float(np.nanmax(np.abs(o["fdd_k"] - k)))
                         if shape != "intermittent" and hit.any() else np.nan,
                         "crashed": int(o["crashed"].sum())})
            print(rows[-1], flush=True)
    det = pd.DataFrame(rows)
    det.to_csv(out_dir / "detection.csv", index=False)

    detection_figure(det, args.per_cell, out_dir / "detection.png")

    roc_md = roc_study(study, args.roc, args.roc_magnitude, args.roc_window, out_dir)

    table = _table
    md += ["## Misses and delay against magnitude and shape", "",
           f"{args.per_cell} flights per point (rotors 1-4 in turn), onset 20 s, 40 s "
           "flights; a miss: no detection by 40 s. Incipient: 5 s ramp; intermittent: 4 s "
           "period, 50 % duty. k_err_max: largest |estimated - true loss| of the isolated "
           "rotor at the end of the flight.", "", table(det), "", "![](detection.png)", "",
           ]
    md += roc_md + ["", f"Wall time {time.perf_counter() - t0:.0f} s on a loaded 2-core CPU."]
    (out_dir / "summary.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
