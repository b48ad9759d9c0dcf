"""The side-by-side report: today's and the calibrated worlds flown beside the flight tests.

Each world is flown by every flight-test controller at its altitude (the studies' own first
scenarios, hand-chosen gains); per controller, axis and window the report gives the
flight's scatter and offset beside the simulated distribution's median and 5-95 % range
(`comparison_table`), checks the targets (`check_targets`) and draws the scatter figure.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import pandas as pd

from qbjax import atomic
from qbjax.calibrate.config import CalibConfig
from qbjax.calibrate.fit import fly_stats
from qbjax.calibrate.flight_tests import AXES, CHAPTER4, FAULT_ONSET, FlightTests, window_class
from qbjax.core.reference import WINDOW_NAMES
from qbjax.study import Study, parse_study
from qbjax.study.base import load_yaml
from qbjax.study.sampling import sample_scenarios
from qbjax.tune.config import controller_gains, sim_configs


def fly_world(study: Study, controller: str, n: int, duration: float = 75.0,
              gains: str = "default") -> dict[str, np.ndarray]:
    """As-measured window statistics of the study's first n scenarios (the sweep's own),
    flown by `controller` with `gains` (default: its hand-chosen ones) for `duration`."""
    sim, _ = sim_configs(study, min(duration, study.sim.duration))
    sc, _ = sample_scenarios(study, np.arange(n))
    nominal = study.nominal().astype(jnp.dtype(sim.dtype))
    return fly_stats(sim, controller, controller_gains(controller, gains), nominal, sc)


REPORT_CLASSES = ("constant", "after_corner", "fault")


def comparison_table(ft: FlightTests, flown: Mapping[str, Mapping[str, Mapping[str, Any]]],
                     controllers: Sequence[str]) -> pd.DataFrame:
    """Flight against each simulated world, per controller, axis and window.

    Args:
        ft: the flight tests.
        flown: ``{world: {controller: fly_world(...)}}``.
        controllers: the rows' controllers, in order.

    Returns:
        One row per (controller, axis, window, quantity) for the constant-reference and the
        after-corner windows: ``quantity`` "scatter" (sqrt of the variance [m]) or
        "offset" (mean minus reference [m]); ``flight``; per world ``<w>_median``,
        ``<w>_p05``, ``<w>_p95`` over the crash-free rollouts, ``<w>_log_ratio``
        (ln(median / flight), scatter only), ``<w>_inside`` (flight within [p05, p95]),
        ``<w>_n``.
    """
    rows = []
    for c in controllers:
        table_of = {ax: ft.table[ft.mask(controller=c, axis=ax)][0] for ax in AXES}
        for a, ax in enumerate(AXES):
            for k, w in enumerate(WINDOW_NAMES):
                cls = window_class(ax, w, fault_onset=FAULT_ONSET.get(table_of[ax]))
                if cls not in REPORT_CLASSES:
                    continue
                for q in ("scatter", "offset"):
                    fv = ft.scatter(c, ax, w) if q == "scatter" else ft.offset(c, ax, w)
                    row = {"controller": c, "table": table_of[ax], "axis": ax, "window": w,
                           "class": cls, "quantity": q, "flight": fv,
                           "usable": bool(np.isfinite(fv))}
                    for world, per in flown.items():
                        if c not in per:
                            continue
                        st = per[c]
                        ok = ~np.asarray(st["crashed"], bool)
                        vals = (np.sqrt(st["var"][ok, k, a]) if q == "scatter"
                                else st["off"][ok, k, a])
                        med = float(np.median(vals)) if len(vals) else math.nan
                        p05, p95 = ((float(np.quantile(vals, 0.05)),
                                     float(np.quantile(vals, 0.95))) if len(vals)
                                    else (math.nan, math.nan))
                        row[f"{world}_median"] = med
                        row[f"{world}_p05"] = p05
                        row[f"{world}_p95"] = p95
                        row[f"{world}_log_ratio"] = (math.log(med / fv) if q == "scatter"
                                                     and np.isfinite(fv) and med > 0
                                                     else math.nan)
                        row[f"{world}_inside"] = (bool(p05 <= fv <= p95) if np.isfinite(fv)
                                                  else None)
                        row[f"{world}_n"] = int(ok.sum())
                    rows.append(row)
    return pd.DataFrame(rows)


def check_targets(table: pd.DataFrame, world: str, fitted: str = "smc") -> dict[str, Any]:
    """The report's targets in `world` (constant-reference scatter rows, usable only):
    the fitted controller within a factor 1.5 of every flight value, the held-out ones
    within 2, and the flights' ranking of hover scatter (x and y, 5-15 s: `fitted` below
    every other Chapter 4 controller) reproduced by the medians."""
    t = table[(table["quantity"] == "scatter") & (table["class"] == "constant")
              & table["usable"]]
    col = f"{world}_log_ratio"
    out: dict[str, Any] = {}
    fit = t[t["controller"] == fitted]
    held = t[t["controller"] != fitted]
    out["fitted_max_factor"] = float(np.exp(np.abs(fit[col]).max())) if len(fit) else None
    out["fitted_within_1.5"] = bool((np.abs(fit[col]) <= math.log(1.5)).all())
    out["fitted_misses"] = fit.loc[np.abs(fit[col]) > math.log(1.5),
                                   ["axis", "window"]].values.tolist()
    out["heldout_within_2"] = bool((np.abs(held[col]) <= math.log(2.0)).all())
    out["heldout_misses"] = held.loc[np.abs(held[col]) > math.log(2.0),
                                     ["controller", "axis", "window"]].values.tolist()
    ranking = {}
    for ax in ("x", "y"):
        h = t[(t["axis"] == ax) & (t["window"] == "5-15")
              & t["controller"].isin(CHAPTER4)].set_index("controller")
        if fitted not in h.index:
            continue
        others = [c for c in h.index if c != fitted]
        ranking[ax] = {
            "flight": bool(all(h.loc[fitted, "flight"] < h.loc[c, "flight"] for c in others)),
            "sim": bool(all(h.loc[fitted, f"{world}_median"] < h.loc[c, f"{world}_median"]
                            for c in others)),
            "vs": others,
        }
    out["hover_ranking"] = ranking
    return out


def markdown_table(table: pd.DataFrame, worlds: Sequence[str], quantity: str = "scatter",
                   classes: Sequence[str] = ("constant",)) -> str:
    """The side-by-side table as Markdown, in millimetres."""
    t = table[(table["quantity"] == quantity) & table["class"].isin(classes)]
    head = ["controller", "axis", "window", "flight [mm]"]
    for w in worlds:
        head += [f"{w} median [5 %, 95 %] [mm]"]
        if quantity == "scatter":
            head += [f"{w} ln(sim/flight)"]
        head += [f"{w} inside?"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in t.iterrows():
        cells = [r["controller"].upper(), r["axis"], r["window"],
                 "flagged" if not r["usable"] else f"{1e3 * r['flight']:.1f}"]
        for w in worlds:
            if f"{w}_median" not in r or pd.isna(r.get(f"{w}_median")):
                cells += ["-"] * (3 if quantity == "scatter" else 2)
                continue
            cells.append(f"{1e3 * r[f'{w}_median']:.2f} [{1e3 * r[f'{w}_p05']:.2f}, "
                         f"{1e3 * r[f'{w}_p95']:.2f}]")
            if quantity == "scatter":
                lr = r[f"{w}_log_ratio"]
                cells.append("-" if pd.isna(lr) else f"{lr:+.2f}")
            ins = r[f"{w}_inside"]
            cells.append("-" if ins is None or pd.isna(ins) else ("yes" if ins else "no"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparison_figure(table: pd.DataFrame, flown: Mapping[str, Mapping[str, Any]],
                      controllers: Sequence[str], path: str | os.PathLike) -> None:
    """Per controller, the simulated scatter distribution of each world (box: 5-95 %,
    line: median) at every constant-reference window, the flight value as a red marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = list(flown)
    cells = [(a, ax, k, w) for a, ax in enumerate(AXES) for k, w in enumerate(WINDOW_NAMES)
             if window_class(ax, w) == "constant"]
    fig, axs = plt.subplots(len(controllers), 1, figsize=(10, 2.4 * len(controllers)),
                            squeeze=False, sharex=True)
    classes = {(r.controller, r.axis, r.window): r["class"] for _, r in table.iterrows()}
    colours = ["#9aa7b8", "#3b7dd8", "#2a9d5c"]
    for i, c in enumerate(controllers):
        axp = axs[i, 0]
        for j, world in enumerate(worlds):
            if c not in flown[world]:
                continue
            st = flown[world][c]
            ok = ~np.asarray(st["crashed"], bool)
            data = [1e3 * np.sqrt(st["var"][ok, k, a]) for a, _, k, _ in cells]
            pos = np.arange(len(cells)) + (j - (len(worlds) - 1) / 2) * 0.3
            axp.boxplot(data, positions=pos, widths=0.25, whis=(5, 95), showfliers=False,
                        patch_artist=True, boxprops={"facecolor": colours[j % 3]},
                        medianprops={"color": "k"})
        fv = [1e3 * table[(table.controller == c) & (table.axis == ax) & (table.window == w)
                          & (table.quantity == "scatter")]["flight"].iloc[0]
              for _, ax, _, w in cells]
        held = [classes.get((c, ax, w)) == "constant" for _, ax, _, w in cells]
        x = np.arange(len(cells))
        fv = np.asarray(fv)
        axp.plot(x[held], fv[held], "r*", ms=11, label="flight", zorder=5)
        axp.plot(x[~np.asarray(held)], fv[~np.asarray(held)], "r*", ms=11, mfc="none",
                 zorder=5)  # the fault's window of Chapter 5 (not a target)
        axp.set_yscale("log")
        axp.set_ylabel(f"{c.upper()}\nscatter [mm]")
        axp.grid(True, axis="y", alpha=0.3)
    axs[-1, 0].set_xticks(np.arange(len(cells)))
    axs[-1, 0].set_xticklabels([f"{ax} {w}" for _, ax, _, w in cells])
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[j % 3]) for j in range(len(worlds))]
    axs[0, 0].legend(handles + [axs[0, 0].lines[-1]], worlds + ["flight"], loc="upper left",
                     ncol=len(worlds) + 1, fontsize=8)
    fig.suptitle("Position scatter in the constant-reference windows: simulated (5-95 %) "
                 "against the flight tests")
    fig.tight_layout()
    atomic.write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def report_worlds(cc: CalibConfig, sections: Mapping[str, Any] | None
                  ) -> list[tuple[Study, Study | None, tuple[str, ...]]]:
    """(today's study, calibrated study or None, flight-test controllers it flies) for each
    generated study; the controllers are those of the flight tables at its altitude."""
    from qbjax.study import load_study

    out = []
    for g in cc.studies:
        today = load_study(g.base, check_registry=False)
        calib = None
        if sections is not None:
            raw = dict(load_yaml(Path(g.base)) or {})
            raw["noise"] = copy.deepcopy(dict(sections["noise"]))
            raw["disturbance"] = copy.deepcopy(dict(sections["disturbance"]))
            if g.controllers is not None:
                raw["controllers"] = list(g.controllers)
            calib = parse_study(raw, file=g.file, base=Path(g.base).parent,
                                check_registry=False)
        names = {c.name for c in (calib or today).controllers}
        chapter = CHAPTER4 if abs(today.sim.altitude - 0.4) < 1e-9 else (
            ("pftc", "aftc") if abs(today.sim.altitude - 0.5) < 1e-9 else ())
        out.append((today, calib, tuple(c for c in chapter if c in names)))
    return out


def _cached_fly(cache: Path | None, study: Study, controller: str, n: int, duration: float,
                gains: str) -> dict[str, np.ndarray]:
    """`fly_world`, kept in `cache` (one .npz per study, controller, n, duration, gains)."""
    if cache is None:
        return fly_world(study, controller, n, duration, gains)
    from qbjax.study import SCENARIO_KEYS, study_to_dict

    r = study_to_dict(study)
    blob = json.dumps({"s": {k: r[k] for k in SCENARIO_KEYS}, "c": controller, "n": n,
                       "d": duration, "g": gains}, sort_keys=True, default=str)
    path = cache / f"{controller}-{hashlib.sha256(blob.encode()).hexdigest()[:16]}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    out = fly_world(study, controller, n, duration, gains)

    def save(p):
        with open(p, "wb") as fh:  # a file object: np.savez would append .npz to a name
            np.savez(fh, **out)

    atomic.write(path, save)
    return out


def run_report(cc: CalibConfig, ft: FlightTests, sections: Mapping[str, Any] | None,
               n: int, gains: str = "default", progress=None, cache: Path | None = None,
               worlds: Sequence[str] = ("today", "calibrated")):
    """Fly today's and the calibrated worlds (n flights per controller and world, the
    studies' own first scenarios, `cc.duration` long) and tabulate them against the
    flights; flown statistics are kept in `cache` (a rerun flies only what is new).
    Returns ``(table, flown, controllers)``."""
    flown: dict[str, dict[str, Any]] = {"today": {}}
    if sections is not None:
        flown["calibrated"] = {}
    ctrls: list[str] = []
    for today, calib, names in report_worlds(cc, sections):
        for c in names:
            if c in ctrls:
                continue
            ctrls.append(c)
            if "today" in worlds:
                flown["today"][c] = _cached_fly(cache, today, c, n, cc.duration, gains)
            if progress:
                progress(f"today {c}")
            if calib is not None and "calibrated" in worlds:
                flown["calibrated"][c] = _cached_fly(cache, calib, c, n, cc.duration, gains)
                if progress:
                    progress(f"calibrated {c}")
    flown = {w: per for w, per in flown.items() if per}
    return comparison_table(ft, flown, ctrls), flown, ctrls
