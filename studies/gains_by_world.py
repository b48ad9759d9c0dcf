"""Calm-tuned against flight-tuned gains, flown in both worlds on the same scenarios.

Gains tuned in today's calm world (`configs/gains/`, `configs/tune_<c>.yaml`) and in the
calibrated world (`configs/gains_flight/`, `configs/tune_<c>_flight.yaml`: the same tuner,
schedule, seeds, objective and held-out gate on the calibrated twin of the study) fly the
same sampled scenarios, one sweep per controller and world with two entries (``<c>_calm``,
``<c>_flight``), so that the sweep's paired statistics (BCa interval of the RMSE difference,
Newcombe interval and exact McNemar test of the success difference) compare them scenario by
scenario:

    fault15, fault15_flight   the Chapter 5 fault study (configs/fault15*.yaml), all five
    noise, flight             the Chapter 4 square (configs/noise.yaml, configs/flight.yaml):
                              FLC, SMC, BSC

    python studies/gains_by_world.py write        # the study files, configs/gains_by_world/
    python studies/gains_by_world.py run          # the sweeps (skips finished ones; --only smc)
    python studies/gains_by_world.py table        # results/gains_by_world/results.csv, tables.md
    python studies/gains_by_world.py provenance   # completes configs/gains_flight/*.yaml's meta

A study is written only where both gains files exist (a controller whose flight tuning was
not installed has none to compare). Bulky outputs (rollouts.parquet, parts) stay git-ignored;
summary.csv, paired.csv and manifest.json of each sweep are small.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"
STUDY_DIR = CONFIGS / "gains_by_world"
OUT = REPO / "results" / "gains_by_world"
ROLLOUTS = 1000
WORLDS = {  # world -> (base study, controllers, kind of world)
    "fault15": ("fault15.yaml", ("smc", "bsc", "flc", "pftc", "aftc"), "calm"),
    "fault15_flight": ("fault15_flight.yaml", ("smc", "bsc", "flc", "pftc", "aftc"), "flight"),
    "noise": ("noise.yaml", ("smc", "bsc", "flc"), "calm"),
    "flight": ("flight.yaml", ("smc", "bsc", "flc"), "flight"),
}
GAINS = {"calm": "gains", "flight": "gains_flight"}


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def study_name(world: str, c: str) -> str:
    return f"{world}_{c}"


def write(rollouts: int = ROLLOUTS, single: bool = False) -> list[Path]:
    """The paired studies: each base study with two entries of one controller.

    `single`: also, for a controller without flight gains, its calm gains alone in the
    calibrated fault study (the world's effect on the calm gains, nothing paired)."""
    STUDY_DIR.mkdir(parents=True, exist_ok=True)
    written = []
    for world, (base, ctrls, kind) in WORLDS.items():
        raw = yaml.safe_load((CONFIGS / base).read_text())
        for c in ctrls:
            files = {k: CONFIGS / d / f"{c}.yaml" for k, d in GAINS.items()}
            have = [k for k, f in files.items() if f.is_file()]
            if have != list(GAINS) and not (single and kind == "flight" and "calm" in have
                                            and world.startswith("fault15")):
                print(f"{world} {c}: skipped (no {' '.join(set(GAINS) - set(have))} gains)")
                continue
            s = dict(raw)
            s.pop("gains_dir", None)  # explicit gains below
            s["name"] = study_name(world, c)
            s["rollouts"] = rollouts
            s["controllers"] = [{"name": c, "label": f"{c}_{k}", "gains": f"../{d}/{c}.yaml"}
                                for k, d in GAINS.items() if k in have]
            s["stats"] = {**(raw.get("stats") or {}), "baseline": f"{c}_calm"}
            s["record"] = {"rollouts": 0}
            s["output"] = f"results/gains_by_world/{study_name(world, c)}"
            if have != list(GAINS):
                header = (f"# {c.upper()} with its calm-tuned gains (configs/gains/{c}.yaml) "
                          f"alone\n# (no flight-tuned ones), on {rollouts} scenarios of "
                          f"{base}.\n# Written by `python studies/gains_by_world.py write "
                          "--single`.\n")
            else:
                header = (f"# {c.upper()} with its calm-tuned (configs/gains/{c}.yaml) and its "
                          f"flight-tuned (configs/gains_flight/{c}.yaml) gains,\n# paired on "
                          f"the same {rollouts} scenarios of {base} ({kind} world).\n# "
                          "Written by `python studies/gains_by_world.py write`.\n")
            path = STUDY_DIR / f"{study_name(world, c)}.yaml"
            path.write_text(header + yaml.safe_dump(s, sort_keys=False,
                                                    default_flow_style=None, width=96))
            written.append(path)
    return written


def run(only: list[str] | None = None) -> None:
    """Sweep every written study (finished ones, with a manifest, are skipped)."""
    for path in sorted(STUDY_DIR.glob("*.yaml")):
        raw = yaml.safe_load(path.read_text())
        c = raw["controllers"][0]["name"]
        if only and c not in only and raw["name"] not in only:
            continue
        if (REPO / raw["output"] / "manifest.json").is_file():
            print(f"{raw['name']}: done")
            continue
        print(f"{raw['name']}: sweeping ({dt.datetime.now(dt.UTC):%H:%M:%S})",
              flush=True)
        subprocess.run([sys.executable, "-m", "qbjax.cli.main", "sweep", str(path),
                        "--quiet"], cwd=REPO, check=False)


def _fmt_ci(m, lo, hi, scale=1.0, nd=2):
    return f"{scale * m:.{nd}f} [{scale * lo:.{nd}f}, {scale * hi:.{nd}f}]"


def table() -> pd.DataFrame:
    """results.csv (one row per world and controller and gains) and tables.md."""
    rows, pairs = [], []
    for world, (_, ctrls, kind) in WORLDS.items():
        for c in ctrls:
            folder = OUT / study_name(world, c)
            if not (folder / "manifest.json").is_file():
                continue
            summ = pd.read_csv(folder / "summary.csv")
            summ = summ[summ["group"] == "all"]
            for _, r in summ.iterrows():
                rows.append({"world": world, "kind": kind, **r.to_dict(),
                             "label": r["controller"], "controller": c,
                             "gains": r["controller"].split("_")[-1]})
            pr = pd.read_csv(folder / "paired.csv")
            pr = pr[pr["group"] == "all"]
            for _, r in pr.iterrows():
                pairs.append({"world": world, "controller": c, **r.to_dict()})
    df = pd.DataFrame(rows)
    pdf = pd.DataFrame(pairs)
    if df.empty:
        print("no finished sweeps")
        return df
    df.to_csv(OUT / "results.csv", index=False)
    pdf.to_csv(OUT / "paired.csv", index=False)
    md = ["| world | controller | gains | n | RMSE no crash [mm] | RMSE all [mm] | success [%] "
          "| crash [%] |", "|---|---|---|---:|---|---|---|---:|"]
    for _, r in df.iterrows():
        nc = [r[f"rmse_mean_nocrash{s}"] for s in ("", "_lo", "_hi")]
        al = [r[f"rmse_mean_all{s}"] for s in ("", "_lo", "_hi")]
        md.append(f"| {r['world']} | {r['controller']} | {r['gains']} | {r['n']} | "
                  f"{_fmt_ci(*nc, 1e3)} | {_fmt_ci(*al, 1e3)} | "
                  f"{_fmt_ci(r['success_rate'], r['success_lo'], r['success_hi'], 100, 1)} | "
                  f"{100 * r['crash_rate']:.1f} |")
    md += ["", "Paired: calm-tuned minus flight-tuned gains on the same scenarios (a = calm, "
           "b = flight; negative RMSE: the calm gains track better).", "",
           "| world | controller | dRMSE no crash [mm] | pairs | dRMSE all [mm] | dsuccess [pp] "
           "| calm only / flight only | McNemar p |", "|---|---|---|---:|---|---|---|---:|"]
    for (world, c), g in (pdf.groupby(["world", "controller"], sort=False)
                          if not pdf.empty else ()):
        m = g.set_index("metric")
        r, a, s = m.loc["rmse"], m.loc["rmse_all"], m.loc["success"]
        md.append(f"| {world} | {c} | {_fmt_ci(r['diff'], r['diff_lo'], r['diff_hi'], 1e3, 3)} "
                  f"| {int(r['n_pairs'])} | "
                  f"{_fmt_ci(a['diff'], a['diff_lo'], a['diff_hi'], 1e3, 2)} | "
                  f"{_fmt_ci(s['diff'], s['diff_lo'], s['diff_hi'], 100, 1)} | "
                  f"{int(s['a_only'])} / {int(s['b_only'])} | {s['p_value']:.3g} |")
    md += ["", gains_side_by_side()]
    (OUT / "tables.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return df


def _leaves(data, prefix=""):
    """(dotted field, list of numbers) of a gains file's data, meta left out."""
    for k, v in data.items():
        if k == "meta":
            continue
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", [float(x) for x in np.ravel(v)]  # matrices row by row


def gains_side_by_side() -> str:
    """Calm- and flight-tuned gains per field (per axis x, y, z, theta, phi, psi where the
    field has six entries), and their ratio flight / calm."""
    md = ["Tuned gains, calm (configs/gains/) and flight (configs/gains_flight/), per field "
          "and axis (x, y, z, theta, phi, psi); ratio = flight / calm.", ""]
    for f in sorted((CONFIGS / "gains_flight").glob("*.yaml")):
        c = f.stem
        calm = dict(_leaves(yaml.safe_load((CONFIGS / "gains" / f.name).read_text())))
        rough = dict(_leaves(yaml.safe_load(f.read_text())))
        md += [f"### {c.upper()}", "", "| field | calm | flight | ratio |", "|---|---|---|---|"]
        for k, v in rough.items():
            if k not in calm:
                continue
            a = calm[k]
            ratio = [b / x if x else float("nan") for x, b in zip(a, v, strict=True)]
            md.append(f"| {k} | {', '.join(f'{x:.4g}' for x in a)} | "
                      f"{', '.join(f'{x:.4g}' for x in v)} | "
                      f"{', '.join(f'{x:.2f}' for x in ratio)} |")
        md.append("")
    return "\n".join(md)


def provenance() -> None:
    """Complete the meta of each installed flight gains file: world, preset and hashes,
    starting gains, held-out gate, date (what `qbjax tune --install` does not write)."""
    preset = CONFIGS / "presets" / "flight.yaml"
    for f in sorted((CONFIGS / "gains_flight").glob("*.yaml")):
        c = f.stem
        tune_cfg = CONFIGS / f"tune_{c}_flight.yaml"
        tcfg = yaml.safe_load(tune_cfg.read_text())
        study = CONFIGS / tcfg["study"]
        data = yaml.safe_load(f.read_text())
        meta = data.get("meta") or {}
        tuned = REPO / "results" / "tuning_flight" / c
        held = pd.read_csv(tuned / "heldout_summary.csv").set_index("b").loc["tuned"]
        log = tuned.parent / f"{c}.log"
        when = dt.datetime.fromtimestamp((tuned / "gains.yaml").stat().st_mtime, dt.UTC)
        meta.update({
            "config": f"configs/tune_{c}_flight.yaml",
            "config_sha256": sha256(tune_cfg),
            "world": "flight",
            "study": f"configs/{tcfg['study']}",
            "study_sha256": sha256(study),
            "preset": "configs/presets/flight.yaml",
            "preset_sha256": sha256(preset),
            "start": tcfg["tune"].get("start", "default") + " (hand-chosen gains, as the calm "
                     f"tuning configs/tune_{c}.yaml)",
            "calm_twin": f"configs/gains/{c}.yaml",
            "heldout": {"rollouts": int(held["n"]), "crash_start": float(held["crash_a"]),
                        "crash_tuned": float(held["crash_b"])},
            "installed_by": f"qbjax tune configs/tune_{c}_flight.yaml --install",
            "tuned_at": when.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "log": str(log.relative_to(REPO)) if log.is_file() else None,
        })
        data = {"meta": meta, **{k: v for k, v in data.items() if k != "meta"}}
        f.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=96))
        print(f"{f}: provenance written")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("write", "run", "table", "provenance"))
    ap.add_argument("--only", nargs="*", default=None, help="controllers or study names")
    ap.add_argument("--n", type=int, default=ROLLOUTS, help="rollouts per entry (write)")
    ap.add_argument("--single", action="store_true",
                    help="write: also the calm gains alone where no flight gains exist")
    args = ap.parse_args(argv)
    if args.what == "write":
        for p in write(args.n, args.single):
            print(p.relative_to(REPO))
    elif args.what == "run":
        run(args.only)
    elif args.what == "table":
        table()
    else:
        provenance()


if __name__ == "__main__":
    main()
