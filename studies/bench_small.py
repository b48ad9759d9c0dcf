"""Small batches in rounds: qbjax (this checkout and, with `--before`, another), plain JAX and
crazyflow, each in its own process, alternating within every round.

A flight of a batch of one lasts a tenth of a second, so one measurement moves by tens of
per cent with whatever else the machine does; `studies/bench.py --peers` runs each peer
once. Here every round measures all of them one after another (SMC, float32, noise and
metrics on, one device, the full 84 s square, best of `--reps` flights per process), and
the report gives each round's rates and ratios and their range over the rounds.

    python studies/bench_small.py --before ../qbjax-main     # results/bench/small.md
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))

import bench  # noqa: E402


def specs(args, B: int) -> list[tuple[str, dict]]:
    out = []
    for c in args.controllers:
        jax = {"impl": "jax", "controller": c, "batch": B, "devices": 1, "noise": True,
               "duration": args.duration, "reps": args.reps}
        tag = "" if c == "smc" else f" {c}"
        out.append((f"qbjax{tag}", {**jax, "before": str(ROOT)}))
        if args.before:
            out.append((f"qbjax before{tag}",
                        {**jax, "before": str(Path(args.before).resolve())}))
    out.append(("plain JAX", {"impl": "plain", "batch": B, "duration": args.duration,
                              "reps": args.reps, "devices": 1, "before": str(ROOT)}))
    if args.crazyflow_py:
        out.append(("crazyflow", {"impl": "crazyflow", "batch": B, "duration": args.duration,
                                  "reps": args.reps, "devices": 1,
                                  "python": args.crazyflow_py}))
    return out


def _found(res: list[dict], variant: str, B: int, r: int) -> dict | None:
    """The measurement of `variant` at batch B in round r, if it gave a rate."""
    return next((x for x in res if x["variant"] == variant and x["batch"] == B
                 and x["round"] == r and "rate" in x), None)


def report(res: list[dict], args, when: str) -> str:
    names = [n for n, _ in specs(args, 1)
             if not n.startswith("qbjax") or n in ("qbjax", "qbjax before")]
    L = [f"# Small batches in rounds ({when})", "",
         f"`python studies/bench_small.py {' '.join(args.argv)}`: SMC, float32, noise and "
         f"metrics on, one device, {args.duration:g} s flights, best of {args.reps} flights "
         f"per process; every round runs {', '.join(names)} one after another, each in its "
         f"own process. Load average {args.load_start} at the start, {args.load_end} at the "
         f"end. qbjax before: {args.before or 'not run'}. crazyflow: {args.crazyflow_note}.",
         ""]
    ref = [n for n in names if n != "qbjax"]
    L += ["| batch | round | " + " | ".join(names) + " | "
          + " | ".join(f"qbjax / {n}" for n in ref) + " |", "|" + "---|" * (2 + 2 * len(ref) + 1)]
    ratios: dict = {}
    for B in args.batches:
        for r in range(args.rounds):
            row = {n: _found(res, n, B, r) for n in names}
            rates = [bench._fmt_rate(row[n] and row[n]["rate"]) for n in names]
            rel = []
            for n in ref:
                if row["qbjax"] and row[n]:
                    q = row["qbjax"]["rate"] / row[n]["rate"]
                    ratios.setdefault((B, n), []).append(q)
                    rel.append(f"{q:.2f}x")
                else:
                    rel.append("—")
            L.append(f"| {B} | {r + 1} | " + " | ".join(rates) + " | " + " | ".join(rel) + " |")
    L += ["", "Range of each ratio over the rounds:", ""]
    for (B, n), qs in ratios.items():
        L.append(f"- batch {B}, qbjax / {n}: {min(qs):.2f}x-{max(qs):.2f}x")
    others = [c for c in args.controllers if c != "smc"]
    if others and args.before:
        L += ["", "The other controllers, this checkout against the one before (same rounds):",
              "", "| controller | batch | round | qbjax | qbjax before | ratio |",
              "|---|---|---|---|---|---|"]
        for c in others:
            for B in args.batches:
                for r in range(args.rounds):
                    a, b = (_found(res, f"{n} {c}", B, r) for n in ("qbjax", "qbjax before"))
                    q = f"{a['rate'] / b['rate']:.2f}x" if a and b else "—"
                    L.append(f"| {c} | {B} | {r + 1} | {bench._fmt_rate(a and a['rate'])} | "
                             f"{bench._fmt_rate(b and b['rate'])} | {q} |")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,2")
    ap.add_argument("--controllers", default="smc",
                    help="qbjax controllers (SMC is the one compared with the peers)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--duration", type=float, default=84.0)
    ap.add_argument("--before", default=None, help="another qbjax checkout, measured alike")
    ap.add_argument("--crazyflow-python", default=None)
    ap.add_argument("--crazyflow-venv", default=str(ROOT / "results" / "scratch"
                                                    / "crazyflow-venv"))
    ap.add_argument("--no-crazyflow", action="store_true")
    ap.add_argument("--timeout", type=float, default=1800.0)
    ap.add_argument("--out", default=str(ROOT / "results" / "bench" / "small.md"))
    args = ap.parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else argv
    args.batches = [int(b) for b in args.batches.split(",") if b]
    args.controllers = [c for c in args.controllers.split(",") if c]
    if "smc" not in args.controllers:
        ap.error("--controllers: must include smc (the one compared with the peers)")
    args.crazyflow_py, args.crazyflow_note = None, "not run"
    if not args.no_crazyflow:
        args.crazyflow_py, args.crazyflow_note = bench.crazyflow_python(args)
    args.load_start = " ".join(f"{x:.1f}" for x in os.getloadavg())
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res = []
    # The raw records are appended (each tagged with its run), so that a rerun keeps those
    # of the runs before it, which the committed report may still cite.
    with out.with_suffix(".jsonl").open("a") as fh:
        for r in range(args.rounds):
            for B in args.batches:
                for name, spec in specs(args, B):
                    m = bench.measure(spec, args.timeout)
                    m.update(variant=name, round=r, run=when)
                    res.append(m)
                    fh.write(json.dumps(m) + "\n")
                    fh.flush()
                    rate = bench._fmt_rate(m.get("rate"))
                    print(f"round {r + 1} batch {B} {name}: {rate}", flush=True)
    args.load_end = " ".join(f"{x:.1f}" for x in os.getloadavg())
    out.write_text(report(res, args, when))
    print(out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
