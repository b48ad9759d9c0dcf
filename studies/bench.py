"""Rollout throughput on the CPU: JAX against the NumPy baseline, measured in one run.

Every figure is drone-steps per second: batch x physics steps / wall time of the compiled
rollout (compile time reported apart, best of `--reps` runs), float32, the default SimConfig
(2.5 ms RK4, 2 substeps per 5 ms control period, the 84 s square: 33,600 physics steps per
flight) with the metrics on. Each measurement runs in a fresh subprocess, so its peak memory
(`ru_maxrss`, which sees XLA's buffers, unlike tracemalloc) is its own.

Measured in the same run:
- JAX, SMC, batches 1 / 100 / 1,000 / 10,000, sensor noise on and off, the batch split over
  `--devices` host devices (``--xla_force_host_platform_device_count``);
- the NumPy baseline (`studies/numpy_baseline.py`) vectorised over the same batches and as a
  per-rollout loop, on a shorter flight (`--numpy-duration`; its cost per step is constant,
  so the rate carries over), at the same precision;
- every controller in `qbjax.core.controllers.REGISTRY` at batch 1,000 and 10,000 with noise;
- with `--variants`, what each optimisation is worth (noise blocks, devices, unrolling,
  the rollout before the optimisations when `--before` names a checkout of it);
- reverse mode over a full flight with and without `remat` (time and peak memory);
- with `--peers`, two peers at batches 1 / 100 / 10,000 (`--peer-batches`), each in its own
  process, beside qbjax's SMC measured in the same run: a plain-JAX rollout of the same plant
  (jit + vmap + `lax.scan`, RK4 at 400 Hz, a PD controller, no sensors, faults, crash
  detection or metrics), and crazyflow (PyPI, its own virtual environment since it pins its
  own JAX; created by this script under ``results/scratch/crazyflow-venv`` unless
  `--crazyflow-python` names one), its default first-principles model stepped by its Euler
  `lax.scan` at 500 Hz under its state controller (drone-steps = worlds x steps).

    python studies/bench.py                  # writes results/bench/bench.md and .jsonl
    python studies/bench.py --quick          # short flights, a smoke test
    python studies/bench.py --peers --batches 1,100,10000 --controller-batches 10000
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIGMA = [2e-3, 1e-2, 2e-3, 1e-2, 2e-3, 1e-2, 5e-3, 2e-2, 5e-3, 2e-2, 5e-3, 2e-2]


# --- worker (one measurement, in its own process) -----------------------------------------

def _scenarios(B: int, noise: bool, seed: int = 0):
    import jax
    import jax.numpy as jnp

    from qbjax.core.params import nominal_params
    from qbjax.core.scenario import Noise, make_scenario

    sig = jnp.asarray(SIGMA if noise else [0.0] * 12, jnp.float32)
    sc = make_scenario(nominal_params(), noise=Noise(sig, jnp.zeros(12, jnp.float32),
                                                     jnp.asarray(0, jnp.int32)))
    batch = jax.tree.map(lambda v: jnp.broadcast_to(v, (B, *jnp.shape(v))), sc)
    keys = jax.random.key_data(jax.random.split(jax.random.key(seed), B))
    # Masses spread by +-5 % so that the rollouts differ (as in a sweep).
    m = batch.params.m * (1.0 + 0.05 * jnp.sin(jnp.arange(B, dtype=jnp.float32)))
    return batch.replace(key=keys, params=batch.params.replace(m=m))


def _rss_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _work_jax(a: dict) -> dict:
    import dataclasses

    import jax
    import jax.numpy as jnp

    import qbjax.core.rollout
    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.reference import Square
    from qbjax.core.rollout import SimConfig, make_rollout

    for k, v in a.get("module", {}).items():  # implementation knobs of the variants
        setattr(qbjax.core.rollout, k, v)
    fields = {f.name for f in dataclasses.fields(SimConfig)}
    kw = {k: v for k, v in a.get("sim", {}).items() if k in fields}
    cfg = SimConfig(square=Square(duration=a["duration"]), noise=a["noise"], **kw)
    ctrl = get_controller(a["controller"])
    gains, nominal = ctrl.default_gains(), nominal_params().astype(jnp.float32)
    scs = _scenarios(a["batch"], a["noise"])
    f = make_rollout(cfg, a["controller"])
    t0 = time.perf_counter()
    compiled = f.lower(gains, nominal, scs).compile()
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(a["reps"]):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(gains, nominal, scs))
        walls.append(time.perf_counter() - t0)
    steps = a["batch"] * cfg.n_physics
    return {"compile_s": compile_s, "wall_s": min(walls), "walls": walls, "steps": steps,
            "rate": steps / min(walls), "devices": len(jax.devices()),
            "crashed": int(jnp.sum(out["crashed"])),
            "rmse_mean": float(jnp.mean(out["rmse"]))}


def _work_numpy(a: dict) -> dict:
    import numpy as np

    sys.path.insert(0, str(ROOT / "studies"))
    import numpy_baseline as nb

    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.reference import Square
    from qbjax.core.rollout import SimConfig

    cfg = SimConfig(square=Square(duration=a["duration"]), noise=a["noise"])
    scs = _scenarios(a["batch"], a["noise"])
    g = get_controller("smc").default_gains()
    fn = nb.simulate_per_rollout if a["impl"] == "numpy-loop" else nb.simulate
    t0 = time.perf_counter()
    out = fn(cfg, g, nominal_params(), scs)
    wall = time.perf_counter() - t0
    steps = a["batch"] * cfg.n_physics
    return {"compile_s": 0.0, "wall_s": wall, "steps": steps, "rate": steps / wall,
            "crashed": int(np.sum(out["crashed"])), "rmse_mean": float(np.mean(out["rmse"]))}


def _work_grad(a: dict) -> dict:
    import jax
    import jax.numpy as jnp

    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.reference import Square
    from qbjax.core.rollout import SimConfig, make_rollout

    cfg = SimConfig(square=Square(duration=a["duration"]), smooth=1.0, remat=a["remat"])
    ctrl = get_controller("smc")
    nominal = nominal_params().astype(jnp.float32)
    scs = _scenarios(a["batch"], True)
    f = make_rollout(cfg, "smc")
    vg = jax.jit(jax.value_and_grad(lambda g: jnp.mean(f(g, nominal, scs)["rmse"])))
    t0 = time.perf_counter()
    compiled = vg.lower(ctrl.default_gains()).compile()
    compile_s = time.perf_counter() - t0
    temp = compiled.memory_analysis().temp_size_in_bytes / 2**20
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(ctrl.default_gains()))
    wall = time.perf_counter() - t0
    return {"compile_s": compile_s, "wall_s": wall, "temp_mib": temp,
            "block": cfg.block_length, "steps": a["batch"] * cfg.n_physics,
            "rate": a["batch"] * cfg.n_physics / wall}


def _work_plain(a: dict) -> dict:
    """The same plant written plainly: one vehicle's (16,) state, jnp.sin/cos, RK4, a PD law,
    `lax.scan` over control periods, `vmap` over the batch, one `jit`."""
    import jax
    import jax.numpy as jnp

    from qbjax.core.params import nominal_params

    p = nominal_params().astype(jnp.float32)
    dt, sub = 0.0025, 2
    n_control = int(round(a["duration"] / (dt * sub)))

    def f(x, F_cmd, m):
        _, xd, _, yd, _, zd, th, thd, ph, phd, ps, psd = x[:12]
        F = x[12:]
        u1 = jnp.sum(F) / m
        sth, cth, sph, cph = jnp.sin(th), jnp.cos(th), jnp.sin(ph), jnp.cos(ph)
        sps, cps = jnp.sin(ps), jnp.cos(ps)
        return jnp.stack([
            xd, u1 * (cph * sth * cps + sph * sps) - p.dx * xd,
            yd, u1 * (cph * sth * sps - sph * cps) - p.dy * yd,
            zd, u1 * cph * cth - p.g - p.dz * zd,
            thd, (p.Jy - p.Jz) / p.Jx * phd * psd + p.l * (F[0] - F[1]) / p.Jx - p.dtheta * thd,
            phd, (p.Jz - p.Jx) / p.Jy * thd * psd + p.l * (F[2] - F[3]) / p.Jy - p.dphi * phd,
            psd, (p.Jx - p.Jy) / p.Jz * thd * phd + p.c * (F[0] + F[1] - F[2] - F[3]) / p.Jz
            - p.dpsi * psd,
            *(p.omega_act * (F_cmd - F)),
        ])

    def pd(x, ref, m):
        e = ref - x[0:6:2]
        ev = -x[1:6:2]
        acc = 2.0 * e + 2.5 * ev  # desired acceleration (x, y, z)
        th_d = jnp.clip(acc[0] / p.g, -0.3, 0.3)
        ph_d = jnp.clip(-acc[1] / p.g, -0.3, 0.3)
        u1 = (p.g + acc[2]) / (jnp.cos(x[6]) * jnp.cos(x[8]))
        u2 = 40.0 * (th_d - x[6]) - 10.0 * x[7]
        u3 = 40.0 * (ph_d - x[8]) - 10.0 * x[9]
        u4 = 10.0 * (0.0 - x[10]) - 4.0 * x[11]
        s12, s34 = 0.5 * (m * u1 + p.Jz * u4), 0.5 * (m * u1 - p.Jz * u4)
        d12, d34 = p.Jx * u2, p.Jy * u3
        F = jnp.stack([0.5 * (s12 + d12), 0.5 * (s12 - d12), 0.5 * (s34 + d34),
                       0.5 * (s34 - d34)])
        return jnp.clip(F, 0.0, p.F_max)

    def one(m):
        ref = jnp.array([0.5, 0.5, 1.0], jnp.float32)

        def period(x, _):
            F_cmd = pd(x, ref, m)
            for _ in range(sub):
                k1 = f(x, F_cmd, m)
                k2 = f(x + 0.5 * dt * k1, F_cmd, m)
                k3 = f(x + 0.5 * dt * k2, F_cmd, m)
                k4 = f(x + dt * k3, F_cmd, m)
                x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return x, None

        x, _ = jax.lax.scan(period, jnp.zeros(16, jnp.float32), None, length=n_control)
        return x

    B = a["batch"]
    masses = p.m * (1.0 + 0.05 * jnp.sin(jnp.arange(B, dtype=jnp.float32)))
    fn = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    compiled = fn.lower(masses).compile()
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(a["reps"]):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(masses))
        walls.append(time.perf_counter() - t0)
    steps = B * n_control * sub
    return {"compile_s": compile_s, "wall_s": min(walls), "walls": walls, "steps": steps,
            "rate": steps / min(walls), "devices": len(jax.devices()),
            "final_z_mean": float(jnp.mean(out[:, 4]))}


def _work_crazyflow(a: dict) -> dict:
    """crazyflow's own rollout: `Sim.step(n)`, its jitted Euler `lax.scan` (own venv)."""
    import jax
    import jax.numpy as jnp
    from crazyflow.control import Control
    from crazyflow.sim import Sim

    B = a["batch"]
    sim = Sim(n_worlds=B, n_drones=1, control=Control.state)
    sim.reset()
    cmd = jnp.zeros((B, 1, 16)).at[..., 2].set(0.5).at[..., 12].set(1.0)  # hover at 0.5 m
    sim.state_control(cmd)
    n = max(1, int(round(a["duration"] * sim.freq)))
    t0 = time.perf_counter()
    sim.step(n)  # compiles (the first call also marks the MuJoCo data stale: a retrace)
    jax.block_until_ready(sim.data)
    sim.step(n)
    jax.block_until_ready(sim.data)
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(a["reps"]):
        t0 = time.perf_counter()
        sim.step(n)
        jax.block_until_ready(sim.data)
        walls.append(time.perf_counter() - t0)
    import crazyflow

    return {"compile_s": compile_s, "wall_s": min(walls), "walls": walls, "steps": B * n,
            "rate": B * n / min(walls), "devices": len(jax.devices()), "freq": sim.freq,
            "integrator": str(sim.integrator), "dynamics": str(sim.dynamics),
            "z_mean": float(jnp.mean(sim.data.states.pos[..., 2])),
            "versions": {"crazyflow": getattr(crazyflow, "__version__", "?"),
                         "jax": jax.__version__}}


ROUGH_ALL = {"force_sigma": [0.05, 0.05, 0.02], "torque_sigma": [0.5, 0.5, 0.1],
             "rotor_sigma": 0.03, "rotor_gain_std": 0.02, "ground_radius": 0.127}
"""The whole `qbjax.core.scenario.Rough` set, at intensities of the order a calibration finds."""


def _work_rough(a: dict) -> dict:
    """The same study without and with every `Rough` term, compiled and flown in one process.

    The two are flown alternately, `reps` times each, and the best of each is kept: on a
    loaded machine the ratio of the two is then measured under the same load.
    """
    import jax
    import jax.numpy as jnp

    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.reference import Square
    from qbjax.core.rollout import SimConfig, make_rollout
    from qbjax.core.scenario import make_rough

    cfg = SimConfig(square=Square(duration=a["duration"]), noise=True)
    gains, nominal = get_controller("smc").default_gains(), nominal_params().astype(jnp.float32)
    calm = _scenarios(a["batch"], True)
    r = jax.tree.map(lambda v: jnp.broadcast_to(v, (a["batch"], *jnp.shape(v))),
                     make_rough(**ROUGH_ALL))
    rough = calm.replace(rough=r)
    f = make_rollout(cfg, "smc")
    comp, walls, outs = {}, {"calm": [], "rough": []}, {}
    compile_s = {}
    for name, scs in (("calm", calm), ("rough", rough)):
        t0 = time.perf_counter()
        comp[name] = f.lower(gains, nominal, scs).compile()
        compile_s[name] = time.perf_counter() - t0
    for _ in range(a["reps"]):
        for name, scs in (("calm", calm), ("rough", rough)):
            t0 = time.perf_counter()
            outs[name] = jax.block_until_ready(comp[name](gains, nominal, scs))
            walls[name].append(time.perf_counter() - t0)
    steps = a["batch"] * cfg.n_physics
    best = {k: min(v) for k, v in walls.items()}
    return {"compile_s": compile_s["calm"], "compile_rough_s": compile_s["rough"],
            "wall_s": best["calm"], "wall_rough_s": best["rough"], "walls": walls,
            "steps": steps, "rate": steps / best["calm"], "rate_rough": steps / best["rough"],
            "cost": best["rough"] / best["calm"], "devices": len(jax.devices()),
            "crashed": int(jnp.sum(outs["calm"]["crashed"])),
            "crashed_rough": int(jnp.sum(outs["rough"]["crashed"]))}


def _work_paired(a: dict) -> dict:
    """Several controllers at one batch, compiled, then flown alternately in one process,
    `reps` times each, best of each kept: their ratios are measured under the same load."""
    import jax
    import jax.numpy as jnp

    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.reference import Square
    from qbjax.core.rollout import SimConfig, make_rollout

    cfg = SimConfig(square=Square(duration=a["duration"]), noise=True)
    nominal = nominal_params().astype(jnp.float32)
    scs = _scenarios(a["batch"], True)
    comp, compile_s = {}, {}
    for name in a["controllers"]:
        gains = get_controller(name).default_gains()
        t0 = time.perf_counter()
        comp[name] = (make_rollout(cfg, name).lower(gains, nominal, scs).compile(), gains)
        compile_s[name] = time.perf_counter() - t0
    walls = {name: [] for name in comp}
    for _ in range(a["reps"]):
        for name, (f, gains) in comp.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(gains, nominal, scs))
            walls[name].append(time.perf_counter() - t0)
    steps = a["batch"] * cfg.n_physics
    rates = {name: steps / min(w) for name, w in walls.items()}
    return {"rates": rates, "walls": walls, "compile": compile_s, "steps": steps,
            "rate": rates[a["controllers"][0]], "compile_s": compile_s[a["controllers"][0]],
            "devices": len(jax.devices())}


def paired_report(res: list[dict], args) -> str:
    """The controller ratios measured in one process (`--paired`)."""
    L = [f"## Controllers flown alternately in one process ({time.strftime('%Y-%m-%d %H:%M')})",
         "", f"`python studies/bench.py --paired {','.join(args.controllers)}` (noise on, "
         f"{args.duration:g} s flights, best of {args.reps} alternating runs each; load "
         f"average at start {args.load_start}).", "",
         "| batch | devices | controller | drone-steps/s | vs first | compile |",
         "|---|---|---|---|---|---|"]
    for r in res:
        if "rates" not in r:
            L.append(f"| {r['batch']} | {r['devices']} | failed | | | |")
            continue
        first = r["controllers"][0]
        for name in r["controllers"]:
            L.append(f"| {r['batch']} | {r['devices']} | {name} | {_fmt_rate(r['rates'][name])} "
                     f"| {r['rates'][name] / r['rates'][first]:.2f} | "
                     f"{r['compile'][name]:.1f} s |")
    return "\n".join(L) + "\n"


def loop_kernels(hlo: str) -> dict[str, int]:
    """Kernels of the costliest while-loop body (one control period) of compiled HLO text:
    how many of each op run there, and how many fusions contain a transpose or copy."""
    import re

    comps, cur = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(?:ENTRY )?%?(\S+) .*\{$", line)
        if m and "(" in line:
            cur = m.group(1)
            comps[cur] = []
        elif line.startswith("}"):
            cur = None
        elif cur:
            comps[cur].append(line)
    skip = ("parameter", "get-tuple-element", "tuple", "constant", "bitcast")
    best: dict[str, int] = {}
    for body in set(re.findall(r"body=%?([\w.\-]+)", hlo)):
        ops: dict[str, int] = {}
        for line in comps.get(body, []):
            m = re.search(r"= \S+ ([\w\-]+)\(", line)
            if not m or m.group(1) in skip:
                continue
            ops[m.group(1)] = ops.get(m.group(1), 0) + 1
            sub = re.search(r"calls=%?([\w.\-]+)", line)
            if m.group(1) == "fusion" and sub and any(
                    re.search(r"= \S+ (transpose|copy)\(", f) for f in comps.get(sub.group(1), [])):
                ops["fusions with a transpose"] = ops.get("fusions with a transpose", 0) + 1
        ops["kernels"] = sum(v for k, v in ops.items() if k != "fusions with a transpose")
        if ops["kernels"] > best.get("kernels", -1):
            best = ops
    return best


def _work_kernels(a: dict) -> dict:
    """The kernel census (`loop_kernels`) of one controller's compiled rollout."""
    import jax.numpy as jnp

    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.reference import Square
    from qbjax.core.rollout import SimConfig, make_rollout

    cfg = SimConfig(square=Square(duration=a["duration"]), noise=True)
    gains = get_controller(a["controller"]).default_gains()
    hlo = make_rollout(cfg, a["controller"]).lower(
        gains, nominal_params().astype(jnp.float32), _scenarios(a["batch"], True)).compile()
    return {"kernels": loop_kernels(hlo.as_text())}


def disturbance_report(res: list[dict], args) -> str:
    """results/bench/disturbance.md: the cost of the whole disturbance set."""
    L = [f"# Cost of the disturbances of a real flight ({time.strftime('%Y-%m-%d %H:%M')})", "",
         f"`python studies/bench.py --disturbance`: SMC, float32, sensor noise on, "
         f"{args.duration:g} s flights, the same scenarios without and with every "
         f"`qbjax.core.scenario.Rough` term ({json.dumps(ROUGH_ALL)}; OU force and torque "
         "turbulence, rotor thrust noise, rotor gain errors, ground effect). Both flown in "
         "one process, alternately, best of "
         f"{args.reps} each, so the ratio is measured under the same load (load average at "
         f"start {args.load_start}; the machine was shared: absolute rates are not "
         "comparable with bench.md, the ratio is). Target: at most 1.3x.", "",
         "| batch | devices | calm drone-steps/s | rough drone-steps/s | cost (rough / calm "
         "wall time) | compile calm / rough | crashes calm / rough |",
         "|---|---|---|---|---|---|---|"]
    for r in res:
        if "rate" not in r:
            L.append(f"| {r['batch']} | {r['devices']} | failed: "
                     f"{r.get('error', '?').strip().splitlines()[-1:]} | | | | |")
            continue
        L.append(f"| {r['batch']} | {r['devices']} | {_fmt_rate(r['rate'])} | "
                 f"{_fmt_rate(r['rate_rough'])} | {r['cost']:.2f}x | "
                 f"{r['compile_s']:.1f} s / {r['compile_rough_s']:.1f} s | "
                 f"{r['crashed']} / {r['crashed_rough']} |")
    return "\n".join(L) + "\n"


def worker(spec: str) -> int:
    a = json.loads(spec)
    if a.get("before"):
        sys.path.insert(0, a["before"])
    fn = {"jax": _work_jax, "numpy": _work_numpy, "numpy-loop": _work_numpy,
          "grad": _work_grad, "plain": _work_plain, "crazyflow": _work_crazyflow,
          "rough": _work_rough, "paired": _work_paired, "kernels": _work_kernels}[a["impl"]]
    res = fn(a)
    res["maxrss_mib"] = _rss_mib()
    if a["impl"] != "crazyflow":
        import qbjax

        res["qbjax"] = str(Path(qbjax.__file__).parent)
    print("RESULT " + json.dumps(res), flush=True)
    return 0


def crazyflow_python(args) -> tuple[str | None, str]:
    """The crazyflow virtual environment's python (made here if missing), or None and why."""
    if args.crazyflow_python:
        return args.crazyflow_python, "given"
    venv = Path(args.crazyflow_venv).resolve()  # the workers run in another folder
    py = venv / "bin" / "python"
    if not py.is_file():
        try:
            subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True,
                           capture_output=True, text=True, timeout=600)
            subprocess.run([str(py), "-m", "pip", "install", "-q", f"crazyflow=={CRAZYFLOW}"],
                           check=True, capture_output=True, text=True, timeout=1800)
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
            err = getattr(exc, "stderr", "") or str(exc)
            return None, f"could not create {venv} with crazyflow {CRAZYFLOW}: {err[-500:]}"
    return str(py), f"{venv} (pip install crazyflow=={CRAZYFLOW})"


CRAZYFLOW = "0.4.0"


# --- driver ----------------------------------------------------------------------------------

def measure(spec: dict, timeout: float) -> dict:
    """Run one measurement in a fresh process; the spec plus its results."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    if spec.get("devices", 1) > 1:
        flags.append(f"--xla_force_host_platform_device_count={spec['devices']}")
    flags += spec.get("xla_flags", []) + spec.get("xla_flags_all", [])
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAX_PLATFORMS"] = "cpu"
    if spec.get("before"):
        env["PYTHONPATH"] = spec["before"]
    python, cwd = sys.executable, None
    if spec["impl"] == "crazyflow":  # its own environment and JAX; nothing of qbjax
        python = spec["python"]
        env.pop("PYTHONPATH", None)
        cwd = tempfile.gettempdir()  # MuJoCo writes MUJOCO_LOG.TXT where it runs
    t0 = time.perf_counter()
    try:
        p = subprocess.run([python, str(Path(__file__).resolve()), "--worker",
                            json.dumps(spec)], env=env, cwd=cwd,
                           capture_output=True, text=True, timeout=timeout)
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        res = json.loads(lines[-1][7:]) if lines else {"error": p.stderr[-2000:]}
    except subprocess.TimeoutExpired:
        res = {"error": f"timeout after {timeout:.0f} s"}
    res["process_s"] = time.perf_counter() - t0
    return {**spec, **res}


def _fmt_rate(r):
    return "—" if r is None else (f"{r / 1e6:.2f} M" if r >= 1e5 else f"{r / 1e3:.1f} k")


def _row(res, *keys):
    return next((r for r in res if all(r.get(k) == v for k, v in keys) and "rate" in r), None)


def report(res: list[dict], args) -> str:
    """The markdown report of one run."""
    L = [f"# Rollout benchmark ({time.strftime('%Y-%m-%d %H:%M')})", "",
         f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
         f"load average at start {args.load_start}. Python {platform.python_version()}. "
         f"XLA flags of every JAX measurement: {' '.join(args.xla_flags) or 'none'}.",
         "", "drone-steps/s = batch x physics steps / wall time (best of the repeats); compile "
         "time apart; peak = ru_maxrss of the measuring process. float32, SMC, metrics on. "
         f"JAX flights {args.duration:g} s; NumPy vectorised {args.numpy_duration:g} s, "
         f"NumPy per-rollout loop {args.loop_rollouts} rollouts x {args.loop_duration:g} s, "
         "rates extrapolated (cost per step is constant).", ""]
    dv = args.devices
    for noise in args.noise_modes:
        L += [f"## Sensor noise {'on' if noise else 'off'}", "",
              f"| batch | JAX ({dv} dev) | compile | peak | JAX (1 dev) | NumPy vectorised | "
              "NumPy loop | JAX / NumPy-vec | JAX / NumPy-loop |", "|" + "---|" * 9]
        loop = _row(res, ("impl", "numpy-loop"), ("noise", noise))
        for B in args.batches:
            j = _row(res, ("impl", "jax"), ("batch", B), ("noise", noise), ("devices", dv),
                     ("controller", "smc"), ("tag", "main"))
            j1 = _row(res, ("impl", "jax"), ("batch", B), ("noise", noise), ("devices", 1),
                      ("controller", "smc"), ("tag", "main"))
            n = _row(res, ("impl", "numpy"), ("batch", B), ("noise", noise))
            best = max((r for r in (j, j1) if r), key=lambda r: r["rate"], default=None)
            rv = f"{best['rate'] / n['rate']:.1f}x" if best and n else "—"
            rl = f"{best['rate'] / loop['rate']:.0f}x" if best and loop else "—"
            L.append(f"| {B} | {_fmt_rate(j and j['rate'])} | "
                     f"{j['compile_s']:.1f} s | {j['maxrss_mib']:.0f} MiB | " if j else
                     f"| {B} | — | — | — | ")
            L[-1] += (f"{_fmt_rate(j1 and j1['rate'])} | {_fmt_rate(n and n['rate'])} | "
                      f"{_fmt_rate(loop and loop['rate'])} | {rv} | {rl} |")
        L.append("")
    ctr = [r for r in res if r.get("tag") == "controllers" and "rate" in r]
    if ctr:
        L += ["## Controllers (noise on)", "", "| controller | batch | drone-steps/s | vs SMC | "
              "compile | peak |", "|---|---|---|---|---|---|"]
        for r in sorted(ctr, key=lambda r: (r["batch"], r["controller"])):
            s = _row(ctr, ("controller", "smc"), ("batch", r["batch"]))
            rel = f"{r['rate'] / s['rate']:.2f}" if s else "—"
            L.append(f"| {r['controller']} | {r['batch']} | {_fmt_rate(r['rate'])} | {rel} | "
                     f"{r['compile_s']:.1f} s | {r['maxrss_mib']:.0f} MiB |")
        L.append("")
    if getattr(args, "peers", False):
        L += ["## Peers (same run, each in its own process, 1 device each)", "",
              f"qbjax: SMC rollout as above (noise, faults machinery, crash detection and "
              f"metrics on; RK4 at 400 Hz). Plain JAX: the same plant, RK4 at 400 Hz, a PD law "
              f"(no sensors, crash detection or metrics). crazyflow {CRAZYFLOW}: "
              f"{args.crazyflow_note}; Euler at 500 Hz. Flights of {args.peer_duration:g} s "
              "for the peers (their cost per step is constant).", "",
              "| batch | qbjax (1 dev) | qbjax (2 dev) | plain JAX PD | crazyflow | "
              "qbjax / plain (1 dev) | qbjax / crazyflow (1 dev) | qbjax (2 dev) / crazyflow |",
              "|" + "---|" * 8]
        for B in args.peer_batches:
            q1 = _row(res, ("impl", "jax"), ("batch", B), ("noise", True), ("devices", 1),
                      ("controller", "smc"), ("tag", "main"))
            q2 = _row(res, ("impl", "jax"), ("batch", B), ("noise", True),
                      ("devices", args.devices), ("controller", "smc"), ("tag", "main"))
            pl = _row(res, ("impl", "plain"), ("batch", B))
            cf = _row(res, ("impl", "crazyflow"), ("batch", B))

            def ratio(x, y):
                return f"{x['rate'] / y['rate']:.2f}x" if x and y else "—"

            L.append(f"| {B} | {_fmt_rate(q1 and q1['rate'])} | {_fmt_rate(q2 and q2['rate'])} | "
                     f"{_fmt_rate(pl and pl['rate'])} | {_fmt_rate(cf and cf['rate'])} | "
                     f"{ratio(q1, pl)} | {ratio(q1, cf)} | {ratio(q2, cf)} |")
        L.append("")
    var = [r for r in res if r.get("tag") == "variant" and "rate" in r]
    if var:
        L += [f"## Variants (SMC, noise on unless named, {args.variant_duration:g} s flights)",
              "", "| variant | batch | "
              "drone-steps/s | compile | peak |", "|---|---|---|---|---|"]
        for r in var:
            L.append(f"| {r['name']} | {r['batch']} | {_fmt_rate(r['rate'])} | "
                     f"{r['compile_s']:.1f} s | {r['maxrss_mib']:.0f} MiB |")
        L.append("")
    gr = [r for r in res if r.get("impl") == "grad" and "rate" in r]
    if gr:
        L += ["## Reverse mode over a full flight (jax.grad of mean RMSE w.r.t. SMC gains)", "",
              "| remat | batch | block | run | compile | XLA temp | peak RSS |",
              "|---|---|---|---|---|---|---|"]
        for r in gr:
            L.append(f"| {r['remat']} | {r['batch']} | {r['block']} | {r['wall_s']:.1f} s | "
                     f"{r['compile_s']:.1f} s | {r['temp_mib']:.0f} MiB | "
                     f"{r['maxrss_mib']:.0f} MiB |")
        L.append("")
    err = [r for r in res if "error" in r]
    if err:
        L += ["## Failed measurements", ""]
        L += [f"- {json.dumps({k: v for k, v in r.items() if k != 'error'})}: "
              f"{r['error'].strip().splitlines()[-1] if r['error'].strip() else '?'}"
              for r in err]
    return "\n".join(L) + "\n"


def plan(args) -> list[dict]:
    from qbjax.core.controllers import REGISTRY

    base = {"duration": args.duration, "reps": args.reps, "xla_flags_all": args.xla_flags}
    specs = []
    for noise in args.noise_modes:
        for B in args.batches:
            reps = 1 if B * args.duration > 2e5 else args.reps
            for dv in sorted({1, args.devices}):
                specs.append({**base, "impl": "jax", "tag": "main", "controller": "smc",
                              "batch": B, "noise": noise, "devices": dv, "reps": reps})
            if not args.no_numpy:
                specs.append({"impl": "numpy", "batch": B, "noise": noise,
                              "duration": args.numpy_duration})
        if not args.no_numpy:
            specs.append({"impl": "numpy-loop", "batch": args.loop_rollouts, "noise": noise,
                          "duration": args.loop_duration})
    for name in args.controllers or REGISTRY:
        for B in args.controller_batches:
            specs.append({**base, "impl": "jax", "tag": "controllers", "controller": name,
                          "batch": B, "noise": True, "devices": args.devices,
                          "reps": args.reps if B * args.duration <= 2e5 else 1})
    if args.variants:
        B = 1000
        v = {**base, "impl": "jax", "tag": "variant", "controller": "smc", "batch": B,
             "noise": True, "reps": args.reps, "duration": args.variant_duration}
        specs += [
            {**v, "name": "threefry noise, 1 device", "devices": 1},
            {**v, "name": "threefry noise, 2 devices", "devices": 2},
            {**v, "name": "scan unroll 2", "devices": 1, "module": {"_UNROLL_SCAN": 2}},
            {**v, "name": "scan unroll 4", "devices": 1, "module": {"_UNROLL_SCAN": 4}},
            {**v, "name": "substeps as a scan", "devices": 1,
             "module": {"_UNROLL_SUBSTEPS": 1}},
            {**v, "batch": 100, "name": "batch 100 on 1 device", "devices": 1},
            {**v, "batch": 100, "name": "batch 100 split over 2 devices", "devices": 2,
             "module": {"_MIN_PER_DEVICE": 1}},
            {**v, "batch": 100, "name": "batch 100, no multi-thread Eigen", "devices": 1,
             "xla_flags": ["--xla_cpu_multi_thread_eigen=false"]},
            {**v, "batch": 10000, "name": "batch 10000, no multi-thread Eigen, 2 devices",
             "devices": 2, "xla_flags": ["--xla_cpu_multi_thread_eigen=false"], "reps": 1},
            {**v, "name": "noise per control period (block 1)", "devices": 1,
             "sim": {"block": 1}},
            {**v, "name": "blocks of 40", "devices": 1, "sim": {"block": 40}},
            {**v, "name": "no multi-thread Eigen", "devices": 1,
             "xla_flags": ["--xla_cpu_multi_thread_eigen=false"]},
        ]
        if args.before:
            specs += [{**v, "name": "before (vmap, libm sin/cos, rolled threefry)",
                       "devices": 1, "before": args.before},
                      {**v, "name": "before, noise off", "devices": 1, "noise": False,
                       "before": args.before}]
    if args.peers:
        for B in args.peer_batches:
            reps = 1 if B * args.peer_duration > 2e5 else args.reps
            specs.append({"impl": "plain", "batch": B, "duration": args.peer_duration,
                          "reps": reps, "devices": 1, "xla_flags_all": args.xla_flags})
            if args.crazyflow_py:
                specs.append({"impl": "crazyflow", "batch": B, "duration": args.peer_duration,
                              "reps": reps, "devices": 1, "python": args.crazyflow_py,
                              "xla_flags_all": args.xla_flags})
    if args.grad:
        for remat in (False, True):
            specs.append({"impl": "grad", "batch": args.grad_batch, "remat": remat,
                          "duration": args.duration, "xla_flags_all": args.xla_flags})
    return specs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--batches", default="1,100,1000,10000")
    ap.add_argument("--controller-batches", default="1000,10000")
    ap.add_argument("--controllers", default="",
                    help="controllers of the controller table (default: every registered one)")
    ap.add_argument("--duration", type=float, default=84.0, help="JAX flight [s]")
    ap.add_argument("--numpy-duration", type=float, default=4.0)
    ap.add_argument("--loop-duration", type=float, default=2.0)
    ap.add_argument("--loop-rollouts", type=int, default=3)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--variants", action="store_true", help="also the optimisation variants")
    ap.add_argument("--variant-duration", type=float, default=21.0)
    ap.add_argument("--before", help="checkout of qbjax before the optimisations (variants)")
    ap.add_argument("--grad", action="store_true", help="also reverse mode with/without remat")
    ap.add_argument("--grad-batch", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="short flights and few repeats")
    ap.add_argument("--disturbance", action="store_true",
                    help="only the cost of the disturbance set (SMC, batches 1,000 and "
                         "10,000, 1 and --devices devices): results/bench/disturbance.md")
    ap.add_argument("--xla-flags", default="",
                    help="XLA flags for every JAX measurement, e.g. "
                         "--xla_cpu_multi_thread_eigen=false")
    ap.add_argument("--paired", default="",
                    help="only these controllers (the first is the reference), compiled and "
                         "flown alternately in one process per --controller-batches batch: "
                         "ratios under the same load (--out's paired.md)")
    ap.add_argument("--kernels", default="",
                    help="only count the kernels of a control period in the compiled HLO of "
                         "these controllers' rollouts at each --controller-batches batch")
    ap.add_argument("--timeout", type=float, default=1800.0)
    ap.add_argument("--no-numpy", action="store_true", help="skip the NumPy baselines")
    ap.add_argument("--noise", default="on,off", help="sensor noise settings to measure")
    ap.add_argument("--peers", action="store_true", help="also plain JAX and crazyflow")
    ap.add_argument("--peer-batches", default="1,100,10000")
    ap.add_argument("--peer-duration", type=float, default=10.0, help="peer flights [s]")
    ap.add_argument("--crazyflow-python", default=None,
                    help="python of an environment with crazyflow (default: made by the script)")
    ap.add_argument("--crazyflow-venv", default=str(ROOT / "results" / "scratch"
                                                    / "crazyflow-venv"))
    ap.add_argument("--out", default=str(ROOT / "results" / "bench" / "bench.md"))
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args.worker)
    if args.quick:
        args.duration, args.numpy_duration, args.loop_duration, args.reps = 4.0, 1.0, 0.5, 1
        args.variant_duration = 4.0
    args.xla_flags = args.xla_flags.split()
    args.batches = [int(b) for b in args.batches.split(",") if b]
    args.controllers = [c for c in args.controllers.split(",") if c]
    args.controller_batches = [int(b) for b in args.controller_batches.split(",") if b]
    args.peer_batches = [int(b) for b in args.peer_batches.split(",")]
    args.noise_modes = [m.strip() == "on" for m in args.noise.split(",")]
    args.crazyflow_py, args.crazyflow_note = None, ""
    if args.peers:
        args.crazyflow_py, args.crazyflow_note = crazyflow_python(args)
        print(f"crazyflow: {args.crazyflow_note}", flush=True)
    args.load_start = " ".join(f"{x:.1f}" for x in os.getloadavg())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jsonl = out.with_suffix(".jsonl")
    res = []
    specs = plan(args)
    report_fn = disturbance_report if args.disturbance else report
    if args.kernels:
        for name in args.kernels.split(","):
            for B in args.controller_batches:
                r = measure({"impl": "kernels", "controller": name, "batch": B,
                             "devices": args.devices, "duration": 4.0,
                             "xla_flags_all": args.xla_flags}, args.timeout)
                print(f"{name} batch {B}: {json.dumps(r.get('kernels', r.get('error')))}")
        return 0
    if args.paired:
        args.controllers = args.paired.split(",")
        specs = [{"impl": "paired", "batch": B, "devices": args.devices,
                  "duration": args.duration, "reps": args.reps, "controllers": args.controllers,
                  "xla_flags_all": args.xla_flags} for B in args.controller_batches]
        out = out.with_name("paired.md")
        jsonl = out.with_suffix(".jsonl")
        report_fn = paired_report
    if args.disturbance:
        specs = [{"impl": "rough", "batch": B, "devices": dv, "duration": args.duration,
                  "reps": args.reps, "xla_flags_all": args.xla_flags}
                 for B in (1000, 10000) for dv in sorted({1, args.devices})]
        out = out.with_name("disturbance.md")
        jsonl = out.with_suffix(".jsonl")
    with jsonl.open("w") as fh:
        for i, spec in enumerate(specs):
            r = measure(spec, args.timeout)
            res.append(r)
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            brief = (f"{_fmt_rate(r['rate'])} drone-steps/s, compile {r['compile_s']:.1f} s, "
                     f"peak {r['maxrss_mib']:.0f} MiB" if "rate" in r else
                     f"FAILED {r.get('error', '')[-300:]}")
            print(f"[{i + 1}/{len(specs)}] {json.dumps(spec)}: {brief}", flush=True)
            out.write_text(report_fn(res, args))
    print(report_fn(res, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
