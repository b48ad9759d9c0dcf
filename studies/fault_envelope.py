"""How large a single-rotor loss each controller survives on the square.

Every controller (SMC, PFTC, AFTC-oracle, AFTC-FDD, default gains) flies the Chapter 5 square
(altitude 0.5 m, nominal plant with drag, default sensor noise) with an abrupt loss k of one
rotor at 20 s, for k = 0, 0.02, ..., K_MAX on each of the four rotors and SEEDS noise seeds:
one batched rollout per controller.

A flight *survives* with bound b when it does not crash (tilt beyond 60 deg, a touchdown
faster than 1 m/s, a fly-away beyond 3 m, or a non-finite state) and its position error
stays under b for the whole flight. Two bounds: b = 0.5 m (a third of the square's side:
still flying the square) and b = 0.1 m (flying it well; the healthy flights stay under
2 cm). The survivable loss of a controller is the largest k of the grid such that every
flight with a loss of at most k, on every rotor and every seed, survives.

Writes under --out (default results/chapter5): ``envelope.csv`` (every flight),
``envelope.md`` (survivable loss per controller and rotor, both bounds) and
``envelope.png`` (peak error after the onset against k, worst over rotors and seeds).

``--world flight`` flies the grid in the calibrated world (`studies/flight_world.py`,
``configs/presets/flight.yaml``: the fitted sensor noise, turbulence, thrust noise and gain
errors, ground effect); default output then results/chapter5_flight.

Usage: python studies/fault_envelope.py [--out results/chapter5] [--seeds 2] [--step 0.02]
                                        [--plot-only] [--world calm|flight]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import matplotlib
import numpy as np
import pandas as pd

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from qbjax.core.controllers import get_controller  # noqa: E402
from qbjax.core.params import nominal_params  # noqa: E402
from qbjax.core.reference import Square  # noqa: E402
from qbjax.core.rollout import SimConfig, make_rollout  # noqa: E402
from qbjax.core.scenario import make_scenario, rotor_fault, stack  # noqa: E402
from qbjax.report.figures import STYLE  # noqa: E402
from qbjax.report.tables import to_markdown  # noqa: E402

try:  # run as a script (studies/ on sys.path) or imported as studies.fault_envelope
    from flight_world import add_world_args, load_world  # noqa: E402
except ImportError:  # pragma: no cover
    from studies.flight_world import add_world_args, load_world  # noqa: E402

CONTROLLERS = ("smc", "pftc", "aftc_oracle", "aftc")
LABELS = {"smc": "SMC", "pftc": "PFTC", "aftc_oracle": "AFTC-oracle", "aftc": "AFTC-FDD"}
BOUNDS = (0.5, 0.1)  # m
K_MAX = 0.8
ONSET = 20.0
CRASH_ERR = 3.0  # m, where a crashed flight is drawn (the rollout's fly-away limit)


def survivable(df: pd.DataFrame, bound: float) -> float:
    """Largest k with every flight at a loss <= k surviving (`df`: one controller/rotor set)."""
    ok = df.assign(ok=~df.crashed & (df.max_err <= bound)).groupby("k").ok.all()
    ks = ok.index.to_numpy()
    bad = ks[~ok.to_numpy()]
    below = ks[ks < bad.min()] if len(bad) else ks
    return float(below.max()) if len(below) else float("nan")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None,
                    help="default results/chapter5 (calm), results/chapter5_flight (flight)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--step", type=float, default=0.02)
    ap.add_argument("--plot-only", action="store_true", help="redraw from envelope.csv")
    add_world_args(ap)
    args = ap.parse_args(argv)
    out_dir = Path(args.out or ("results/chapter5" if args.world == "calm"
                                else f"results/chapter5_{args.world}"))
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.plot_only:
        figure(pd.read_csv(out_dir / "envelope.csv"), out_dir / "envelope.png")
        return

    nominal = nominal_params()
    ks = np.round(np.arange(0.0, K_MAX + 1e-9, args.step), 6)
    grid = [(r, float(k), s) for r in (1, 2, 3, 4) for k in ks for s in range(args.seeds)]
    world = load_world(args.world, args.preset)
    batch = stack([make_scenario(nominal, noise=world.noise, seed=1000 * r + s,
                                 fault=rotor_fault(r, k, ONSET), rough=world.rough)
                   for r, k, s in grid])
    cfg = SimConfig(square=Square(altitude=0.5))
    rows = []
    for c in CONTROLLERS:
        t0 = time.perf_counter()
        out = jax.tree.map(np.asarray, make_rollout(cfg, c)(
            get_controller(c).default_gains(), nominal, batch))
        print(f"{c}: {len(grid)} flights in {time.perf_counter() - t0:.1f} s")
        for j, (r, k, s) in enumerate(grid):
            row = {"controller": LABELS[c], "rotor": r, "k": k, "seed": s,
                   "crashed": bool(out["crashed"][j]), "crash_cause": int(out["crash_cause"][j]),
                   "crash_time": float(out["crash_time"][j]), "max_err": float(out["max_err"][j]),
                   "pf_max_err": float(out["pf_max_err"][j]), "pf_rmse": float(out["pf_rmse"][j]),
                   "pf_z_rmse": float(out["pf_z_rmse"][j]), "sat_time": float(out["sat_time"][j])}
            if "fdd_rotor" in out["ctrl"]:
                row["fdd_rotor"] = int(out["ctrl"]["fdd_rotor"][j])
                row["fdd_delay"] = float(out["ctrl"]["fdd_time"][j] - ONSET)
            rows.append(row)
    df = pd.DataFrame(rows)
    df.to_csv(out_dir / "envelope.csv", index=False)

    table = []
    for c in CONTROLLERS:
        d = df[df.controller == LABELS[c]]
        for b in BOUNDS:
            r = {"controller": LABELS[c], "bound [m]": b, "all rotors": survivable(d, b)}
            for rot in (1, 2, 3, 4):
                r[f"rotor {rot}"] = survivable(d[d.rotor == rot], b)
            table.append(r)
    tab = pd.DataFrame(table).set_index(["controller", "bound [m]"])
    md = ["# Survivable single-rotor loss on the square", "",
          f"Abrupt loss k of one rotor at {ONSET:g} s, k = 0 .. {K_MAX} in steps of "
          f"{args.step}, {args.seeds} noise seeds per point, "
          + ("default sensor noise" if args.world == "calm" else
             f"the calibrated world ({Path(args.preset).name})")
          + ", 0.5 m square. Survivable: the largest k such that every flight with a loss "
          "<= k (every "
          "rotor and seed in the column) is crash-free with its position error under the "
          "bound for the whole flight.", "", to_markdown(tab, sig=3), ""]
    fdd_rows = df[(df.controller == "AFTC-FDD") & (df.k >= 0.1)]
    if len(fdd_rows):
        wrong = fdd_rows[fdd_rows.fdd_rotor != fdd_rows.rotor]
        md += [f"AFTC-FDD isolation for k >= 0.1: {len(fdd_rows) - len(wrong)} of "
               f"{len(fdd_rows)} flights on the right rotor; median delay "
               f"{fdd_rows.fdd_delay.median():.3f} s, max {fdd_rows.fdd_delay.max():.3f} s.", ""]
    (out_dir / "envelope.md").write_text("\n".join(md))

    figure(df, out_dir / "envelope.png")
    print(tab.to_string())
    print("\n".join(md[-2:]))


def figure(df: pd.DataFrame, path: Path):
    """Worst peak error after the onset against k; a crash counts as the 3 m fly-away limit."""
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(7, 4))
        for i, c in enumerate(CONTROLLERS):
            d = df[df.controller == LABELS[c]]
            err = np.where(d.crashed, CRASH_ERR, d.pf_max_err)
            worst = pd.Series(err, index=d.k).groupby(level=0).max()
            crashed = d.groupby("k").crashed.any().to_numpy()
            ax.semilogy(worst.index, worst.to_numpy(), color=f"C{i}", label=LABELS[c],
                        linewidth=2.2 - 0.4 * i)
            ax.semilogy(worst.index[crashed], worst.to_numpy()[crashed], "x", color=f"C{i}")
        for b in BOUNDS:
            ax.axhline(b, color="k", linestyle=":", linewidth=0.8)
        ax.set_xlabel("loss of effectiveness k of one rotor")
        ax.set_ylabel("peak error after the onset [m]")
        ax.set_title("Worst over rotors and seeds; x: some flight crashed (drawn at 3 m); "
                     "dotted: bounds", fontsize=9)
        ax.legend(loc="upper left")
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)


if __name__ == "__main__":
    main()
