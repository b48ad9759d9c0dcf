"""Benchmark of `qbjax sweep`: wall time, rollouts per second, peak memory, machinery overhead.

Runs a shipped study (default ``configs/fault15.yaml``) at a given size into a scratch folder,
then flies one chunk of the same scenarios with the bare jitted rollout of each controller,
so the sweep's throughput (sampling, flying, writing parts) can be compared with the bare
rollout's in the same process, on the same machine, at the same batch size.

    python studies/bench_sweep.py --n 10000             # the paper-size run (all five)
    python studies/bench_sweep.py --n 200 --controllers smc   # a quick check

Prints a table and writes ``bench.json`` beside the sweep's results. Peak memory is the
process' maximum resident set (it includes JAX, the compiled programs and the merge).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def hardware() -> dict:
    """CPU model, core count and memory of this machine (Linux /proc, else platform)."""
    info = {"machine": platform.machine(), "cores": os.cpu_count(), "cpu": platform.processor()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["mem_gib"] = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    try:
        info["load_avg_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "fault15.yaml"))
    ap.add_argument("--n", type=int, default=10000, help="rollouts per controller")
    ap.add_argument("--chunk", type=int, default=None, help="rollouts per compiled call")
    ap.add_argument("--controllers", default=None, help="comma-separated subset (labels)")
    ap.add_argument("--out", default=str(ROOT / "results" / "scratch" / "bench_sweep"))
    ap.add_argument("--host-devices", type=int, default=None,
                    help="split the CPU into this many JAX devices")
    ap.add_argument("--no-bare", action="store_true", help="skip the bare-rollout comparison")
    ap.add_argument("--repeats", type=int, default=3, help="timed bare calls per controller")
    args = ap.parse_args(argv)

    import jax

    if args.host_devices:
        jax.config.update("jax_num_cpu_devices", args.host_devices)

    from qbjax.config import load_gains, load_study
    from qbjax.rollout import make_rollout
    from qbjax.sampling import sample_scenarios
    from qbjax.sweep import format_summary, sim_config, sweep

    study = load_study(args.config, rollouts=args.n, output=args.out)
    if args.controllers:
        keep = args.controllers.split(",")
        study = study.replace(controllers=tuple(c for c in study.controllers if c.label in keep))
    t0 = time.perf_counter()
    result = sweep(study, chunk=args.chunk, force=True, progress=True)
    wall = time.perf_counter() - t0
    m = result.manifest
    run = m["runs"][-1]
    n_ctrl = len(study.controllers)
    n_phys = m["throughput"]["physics_steps_per_rollout"]
    report = {
        "study": study.name, "config": args.config, "rollouts_per_controller": study.rollouts,
        "controllers": [c.label for c in study.controllers], "hardware": hardware(),
        "devices": m["devices"], "versions": m["versions"], "commit": m["commit"],
        "chunk": run["chunk"], "batch": run["batch"],
        "wall_s": wall, "compile_s": run["compile_s"], "fly_s": run["fly_s"],
        "traces_s": run["traces_s"], "merge_s": m["merge_s"],
        "sweep_rollouts_per_s": m["throughput"]["rollouts_per_s"],
        "sweep_drone_steps_per_s": m["throughput"]["drone_steps_per_s"],
        "end_to_end_rollouts_per_s": study.rollouts * n_ctrl / wall,
        "peak_rss_mib": m["peak_rss_mib"],
    }

    if not args.no_bare:
        # The bare rollout on one chunk of the same scenarios, batch = the sweep's batch.
        cfg = sim_config(study)
        nominal = study.nominal().astype(study.sim.dtype)
        scen, _ = sample_scenarios(study, np.arange(run["batch"]))
        bare = {}
        for spec in study.controllers:
            fn = make_rollout(cfg, spec.name)
            gains = load_gains(spec.name, study.gains_path(spec))
            jax.block_until_ready(fn(gains, nominal, scen))  # compile
            ts = []
            for _ in range(args.repeats):
                t1 = time.perf_counter()
                jax.block_until_ready(fn(gains, nominal, scen))
                ts.append(time.perf_counter() - t1)
            bare[spec.label] = run["batch"] / float(np.median(ts))
        # Controllers run one after another, so the whole study's bare rate is the harmonic
        # combination: total rollouts / total time.
        bare_rps = n_ctrl / sum(1.0 / r for r in bare.values())
        report["bare_rollouts_per_s"] = bare
        report["bare_study_rollouts_per_s"] = bare_rps
        report["bare_study_drone_steps_per_s"] = bare_rps * n_phys
        report["sweep_over_bare"] = report["sweep_rollouts_per_s"] / bare_rps
        # Per full chunk (the median per controller), less exposed to a machine shared with
        # others. Parts run chunk by chunk, controller by controller.
        full = np.asarray(run["unit_s"][: (study.rollouts // run["chunk"]) * n_ctrl])
        if full.size and run["units_skipped"] == 0:
            per = full.reshape(-1, n_ctrl)
            rates = run["chunk"] / np.median(per, axis=0)
            per_unit = n_ctrl / float(np.sum(1.0 / rates))
            report["sweep_median_chunk_rollouts_per_s"] = per_unit
            report["sweep_over_bare_median_chunk"] = per_unit / bare_rps

    report["peak_rss_mib"] = max(report["peak_rss_mib"], _peak())
    out = Path(args.out) / "bench.json"
    out.write_text(json.dumps(report, indent=2, default=str) + "\n")

    hw = report["hardware"]
    print(f"\n{study.name}: {study.rollouts} rollouts x {n_ctrl} controllers on "
          f"{hw.get('cpu')} ({hw.get('cores')} cores), {m['devices']['local']} JAX device(s)")
    print(f"  wall {wall:.1f} s  (compile {run['compile_s']:.1f} s, flying "
          f"{run['fly_s']:.1f} s, traces {run['traces_s']:.1f} s, merge {m['merge_s']:.1f} s)")
    print(f"  sweep  {report['sweep_rollouts_per_s']:.1f} rollouts/s = "
          f"{report['sweep_drone_steps_per_s'] / 1e6:.2f} M drone-steps/s (flying time)")
    print(f"  end to end {report['end_to_end_rollouts_per_s']:.1f} rollouts/s")
    if "bare_study_rollouts_per_s" in report:
        per = ", ".join(f"{k} {v:.0f}" for k, v in report["bare_rollouts_per_s"].items())
        print(f"  bare   {report['bare_study_rollouts_per_s']:.1f} rollouts/s = "
              f"{report['bare_study_drone_steps_per_s'] / 1e6:.2f} M drone-steps/s ({per})")
        print(f"  sweep / bare = {report['sweep_over_bare']:.3f}"
              + (f" (median chunk: {report['sweep_over_bare_median_chunk']:.3f})"
                 if "sweep_over_bare_median_chunk" in report else ""))
        print(f"  load average at the end: {os.getloadavg()[0]:.1f} (shared machines skew "
              "both rates)")
    print(f"  peak memory {report['peak_rss_mib']:.0f} MiB")
    print(f"  -> {out}\n")
    print(format_summary(result.summary))
    return 0


def _peak() -> float:
    from qbjax.io import peak_rss_mib

    return peak_rss_mib()


if __name__ == "__main__":
    sys.exit(main())
