"""Regenerate the thesis' comparisons from a clean checkout: sweeps, then their reports.

    python studies/reproduce_thesis.py                 # the small default size (minutes)
    python studies/reproduce_thesis.py --n 2000        # paper size (a GPU is worth it)
    python studies/reproduce_thesis.py --only fault15 envelope

Four studies, each the shipped config in ``configs/``, flown by ``qbjax sweep`` and turned
into a report by ``qbjax report``:

    nominal    Chapter 4 nominal simulation (Tables 4-1..4-3 layout): FLC, SMC and BSC on
               the 0.4 m square, no drag, no disturbance, no noise; deterministic, 1 rollout
    noise      Chapter 4 robustness runs (§4.1.3): random drag and gyroscopic Omega, noise
               on every sensor channel; Monte Carlo over the same scenarios for all three
    fault15    Chapter 5 (§5.2, Tables 5-1..5-3 layout): a 15 % loss of rotor 4 at 20 s
               under parameter uncertainty, noise and disturbance; FLC, SMC, BSC, PFTC, AFTC
    envelope   survival envelope: a 0-60 % loss of a random rotor starting anywhere in
               10-70 s; success over fault magnitude x onset for all five

Sweeps go to ``<work>/<study>`` (default ``results/scratch/thesis``, ignored by git: the
parquet tables are bulky); reports to ``<out>/<study>`` (default ``results/reports``), whose
tables and key figures are small enough to commit. A controller named by a config but not
installed in this checkout is left out of its study, with a message. Rerunning with the
same size resumes the sweeps (finished ones cost nothing); another size starts them over.

Gains: by default each controller flies the tuned gains of ``configs/gains/<name>.yaml``
when the checkout has them (what ``qbjax sweep`` does), else its hand-chosen defaults;
``--default-gains`` ignores ``configs/gains`` so that the numbers are those of the defaults
whatever has been tuned. Every report names the gains each controller flew.

Default size: ``--n`` rollouts per controller for the Monte Carlo studies (``noise``,
``fault15``) and twice that for ``envelope`` (it spreads its rollouts over a 2-D grid);
``record`` keeps the trajectories of the first min(20, n) rollouts for the envelopes.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STUDIES = ("nominal", "noise", "fault15", "envelope")
SCALE = {"nominal": None, "noise": 1, "fault15": 1, "envelope": 2}
"""Rollouts per controller as a multiple of --n (None: the config's own, deterministic)."""


def installed(name: str) -> bool:
    """Whether the controller's module is present in this checkout."""
    from qbjax.core.controllers import REGISTRY

    return name in REGISTRY and importlib.util.find_spec(REGISTRY[name].module_name) is not None


def default_gains_files(folder: Path) -> dict[str, str]:
    """Each installed controller's default gains written to ``<folder>/<name>.yaml``.

    A study controller without a gains file of its own falls back to ``configs/gains``, so
    flying the defaults whatever has been tuned takes a file that holds them.
    """
    from qbjax.core.controllers import REGISTRY, get_controller
    from qbjax.study import save_gains

    out = {}
    for name in REGISTRY:
        if installed(name):
            path = folder / f"{name}.yaml"
            save_gains(name, get_controller(name).default_gains(), path,
                       meta={"source": "default_gains()"})
            out[name] = str(path)
    return out


def prepare(name: str, n: int, gains: dict[str, str] | None = None):
    """The study of ``configs/<name>.yaml`` at size `n`, with installed controllers only
    (each flying the gains file `gains` names for it, if given)."""
    import dataclasses

    from qbjax.study import load_study

    study = load_study(ROOT / "configs" / f"{name}.yaml", check_registry=False)
    if gains is not None:
        study = study.replace(controllers=tuple(
            dataclasses.replace(c, gains=gains.get(c.name, c.gains)) if c.gains is None else c
            for c in study.controllers))
    keep = tuple(c for c in study.controllers if installed(c.name))
    dropped = [c.label for c in study.controllers if c not in keep]
    if dropped:
        print(f"{name}: leaving out {', '.join(dropped)} (not installed in this checkout)")
    if not keep:
        raise SystemExit(f"{name}: none of its controllers is installed")
    study = study.replace(controllers=keep)
    if study.stats.baseline not in {c.label for c in keep}:
        study = study.replace(stats=dataclasses.replace(study.stats, baseline=None))
    scale = SCALE[name]
    if scale is not None:
        rollouts = scale * n
        study = study.replace(
            rollouts=rollouts,
            record=dataclasses.replace(study.record,
                                       rollouts=min(study.record.rollouts, rollouts)))
    return study


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=24,
                   help="rollouts per controller of the Monte Carlo studies (default 24; "
                   "envelope flies twice as many)")
    p.add_argument("--only", nargs="+", choices=STUDIES, default=list(STUDIES),
                   help="run only these studies")
    p.add_argument("--work", type=Path, default=ROOT / "results" / "scratch" / "thesis",
                   help="where the sweeps' results folders go")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "reports",
                   help="where the reports go (one folder per study)")
    p.add_argument("--formats", default="png", help="figure formats (png,pdf)")
    p.add_argument("--default-gains", action="store_true",
                   help="fly every controller's default gains, ignoring configs/gains")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.n < 1:
        p.error("--n must be >= 1")

    import tempfile

    from qbjax.report import build_report
    from qbjax.sweep import run as sweep

    tmp = tempfile.TemporaryDirectory(prefix="qbjax-")
    gains = None
    if args.default_gains:
        gains = default_gains_files(Path(tmp.name) / "default-gains")
    timings = {}
    for name in args.only:
        t0 = time.perf_counter()
        study = prepare(name, args.n, gains)
        folder = args.work / name
        print(f"\n== {name}: {study.rollouts} rollouts x "
              f"{', '.join(c.label for c in study.controllers)} -> {folder}", flush=True)
        res = sweep(study, out=folder, force=True, progress=not args.no_progress)
        t1 = time.perf_counter()
        rep = build_report(folder, args.out / name, args.formats.split(","))
        t2 = time.perf_counter()
        timings[name] = (t1 - t0, t2 - t1)
        print(res.table())
        print(f"report: {len(rep.figures)} figures, {len(rep.tables)} tables -> {rep.folder}")
        for fig, why in rep.notes.items():
            print(f"  left out {fig}: {why}")
    print("\nwall time [s]:  sweep   report")
    for name, (a, b) in timings.items():
        print(f"  {name:<10} {a:7.1f}  {b:7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
