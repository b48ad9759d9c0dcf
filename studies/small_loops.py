"""Small batches with XLA:CPU's small-loop hoisting: speed, and whether the rows stay the same.

XLA:CPU runs a while loop whose body moves fewer bytes per iteration than
``xla_cpu_small_while_loop_byte_threshold`` (an ``--xla_backend_extra_options`` entry of
``XLA_FLAGS``; it cannot be set per compiled program) as one kernel, without a dispatch per
fused operation. A rollout's time loop is over the default threshold even at batch 1.
Raised far enough, the whole loop runs as one kernel at every batch size measured (the
report's "loop hoisted" column). Whether qbjax could use it depends on both halves of a
promise: speed, and rows that do not depend on the batch a rollout flies in.

Each worker process runs with or without the raised threshold (the two alternate, best of
`--reps` timed calls each) and flies the same scenarios at `--batches` (SMC, float32, noise
on, one device, `--duration` s flights). The report gives the rates, and whether every
output of the hoisted program equals the default program's, bit for bit. A second check
multiplies by the mixer matrix and its inverse (the controllers' allocation, a small
``dot``) inside a loop of each kind and counts the entries that differ.

    python studies/small_loops.py                # results/bench/small_loops.md
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOIST = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


def _work(a: dict) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, str(ROOT / "studies"))
    from bench import _scenarios

    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.plant import mixer, mixer_inv
    from qbjax.core.reference import Square
    from qbjax.core.rollout import SimConfig, make_rollout

    cfg = SimConfig(square=Square(duration=a["duration"]))
    ctrl = get_controller("smc")
    gains, nominal = ctrl.default_gains(), nominal_params().astype(jnp.float32)
    res = {"rates": {}, "outputs": {}}
    for B in a["batches"]:
        scs = _scenarios(B, True)
        f = make_rollout(cfg, "smc", split=False).lower(gains, nominal, scs).compile()
        res.setdefault("hoisted", {})[B] = "small_call" in f.as_text()
        out = jax.block_until_ready(f(gains, nominal, scs))
        walls = []
        for _ in range(a["reps"]):
            t0 = time.perf_counter()
            jax.block_until_ready(f(gains, nominal, scs))
            walls.append(time.perf_counter() - t0)
        res["rates"][B] = B * cfg.n_physics / min(walls)
        res["outputs"][B] = {jax.tree_util.keystr(p): np.asarray(v).tolist()
                             for p, v in jax.tree_util.tree_leaves_with_path(out)}
    # The mixer products inside a loop of 64 vehicles (over the default threshold).
    U = jnp.asarray(np.random.default_rng(0).normal(1.0, 0.5, (4, 64)), jnp.float32)
    for name, fn in (("mixer", mixer), ("mixer_inv", mixer_inv)):
        vf = jax.vmap(lambda v, fn=fn: fn(nominal, v), in_axes=-1, out_axes=-1)
        body = lambda i, c, vf=vf: c + vf(U * (1 + 1e-3 * i.astype(jnp.float32)))  # noqa: E731
        r = jax.jit(lambda body=body: jax.lax.fori_loop(0, 5, body, jnp.zeros_like(U)))()
        res[name] = np.asarray(r).tolist()
    return res


def run_worker(hoist: bool, a: dict) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "small_while_loop" not in f]
    env["XLA_FLAGS"] = " ".join(flags + a.get("base_flags", []) + ([HOIST] if hoist else []))
    p = subprocess.run([sys.executable, __file__, "--worker", json.dumps(a)], env=env,
                       capture_output=True, text=True, timeout=1800, check=False)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if not lines:
        raise RuntimeError(p.stderr[-2000:])
    return json.loads(lines[-1][7:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--batches", default="1,2,8,64")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the two settings")
    ap.add_argument("--base-flags", default="",
                    help="XLA flags of both settings' workers, e.g. --xla_cpu_max_isa=AVX (no "
                         "FMA instructions: the check that contraction is what rounds apart)")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench" / "small_loops.md"))
    args = ap.parse_args(argv)
    if args.worker:
        print("RESULT " + json.dumps(_work(json.loads(args.worker))), flush=True)
        return 0
    a = {"batches": [int(b) for b in args.batches.split(",")], "duration": args.duration,
         "reps": args.reps, "base_flags": args.base_flags.split()}
    load0 = os.getloadavg()
    runs = {False: [], True: []}
    for _ in range(args.rounds):
        for hoist in (False, True):
            runs[hoist].append(run_worker(hoist, a))
            print(f"hoist={hoist}: " + ", ".join(
                f"{b}: {r / 1e6:.3f} M" for b, r in runs[hoist][-1]["rates"].items()), flush=True)
    load1 = os.getloadavg()
    best = {h: {b: max(r["rates"][str(b)] for r in runs[h]) for b in a["batches"]}
            for h in runs}
    base, hoisted = runs[False][0], runs[True][0]
    lines = [
        "# Small batches and XLA:CPU's small-loop hoisting",
        "",
        f"`python studies/small_loops.py --batches {args.batches} --duration {args.duration}"
        f" --reps {args.reps} --rounds {args.rounds}"
        + (f" --base-flags={args.base_flags}" if args.base_flags else "")
        + f"` ({time.strftime('%Y-%m-%d %H:%M')}):"
        f" SMC, float32, noise on, one device, {args.duration:g} s flights; worker processes"
        f" with the default threshold and with `{HOIST.split('=', 1)[1]}` alternate, best of"
        f" {args.reps} calls each. Load average {load0[0]:.1f} at the start, {load1[0]:.1f}"
        " at the end.",
        "",
        "| batch | default | hoisted | hoisted / default | loop hoisted | rows bit-identical |",
        "|---:|---:|---:|---:|---|---|",
    ]
    for b in a["batches"]:
        ob, oh = base["outputs"][str(b)], hoisted["outputs"][str(b)]
        differ = [k for k in ob if ob[k] != oh[k]]
        lines.append(
            f"| {b} | {best[False][b] / 1e6:.3f} M | {best[True][b] / 1e6:.3f} M | "
            f"{best[True][b] / best[False][b]:.2f}x | {hoisted['hoisted'][str(b)]} | "
            + ("yes" if not differ else f"no: {len(differ)} of {len(ob)} outputs differ")
            + " |")
    lines += ["", "Mixer products inside a loop of 64 vehicles, hoisted against default:", ""]
    for name in ("mixer", "mixer_inv"):
        x, y = base[name], hoisted[name]
        n = sum(u != v for rx, ry in zip(x, y, strict=True) for u, v in zip(rx, ry, strict=True))
        lines.append(f"- `{name}`: {n} of {4 * 64} entries differ")
    text = "\n".join(lines) + "\n"
    Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
