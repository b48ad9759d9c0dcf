"""Monte Carlo sweeps: a study's scenarios flown by every controller, in resumable chunks.

    result = qbjax.sweep("configs/fault15.yaml")        # or a Study, or plain data
    result.rollouts                                      # one row per (controller, scenario)
    result.summary                                       # per controller (and group bin)
    result = qbjax.SweepResult.load("results/fault15")   # a finished folder, read back

Execution. Rollout indices 0..n-1 are cut into chunks of `execution.chunk` rows. For each
chunk the scenarios are sampled once (`qbjax.sampling`: they depend only on the seed and the
rollout index) and flown by each controller under one compiled jit + vmap call, sharded
over all local devices along the batch axis (a `jax.sharding` mesh; each device flies its
slice with the single-device program, see `_Runner`; a chunk is padded to a multiple of the
device count and the padding dropped). Memory is bounded by the chunk, however many
rollouts the study asks for. Each (chunk, controller) is written atomically as its own part;
a rerun with the same study skips the parts that exist, so an interrupted sweep resumes with
no lost or duplicated rows, and the result is the same whatever the chunk size, the device
count or the number of interruptions.

Several machines. Processes started with `jax.distributed.initialize()` (or
``qbjax sweep --distributed``) split the chunks round-robin by process index; each flies its
share on its local devices and writes its own parts into the shared results folder; process
0 merges once all have finished. Without a coordinator, ``--shard I/N`` does the same split
(e.g. a job array); whichever shard finishes last (or any later rerun) merges. Recipe::

    # one node, all its GPUs: the local devices are used by default
    qbjax sweep configs/fault15.yaml --n 100000
    # a SLURM allocation of 4 nodes (jax.distributed finds the coordinator itself)
    srun -N 4 --ntasks-per-node=1 qbjax sweep configs/fault15.yaml --n 1000000 --distributed
    # elsewhere: give the coordinator explicitly on every node
    qbjax sweep STUDY --distributed --coordinator host0:1234 --num-processes 4 --process-id I
    # no coordinator at all: independent shards, then any rerun merges
    for i in 0 1 2 3; do qbjax sweep STUDY --shard $i/4 & done; wait; qbjax sweep STUDY

Compilation. Each controller's rollout is compiled once per run (plus once more when
trajectories are recorded), all programs concurrently; ``--compile-cache DIR`` (or JAX's
``JAX_COMPILATION_CACHE_DIR``) keeps them on disk so that a rerun, a resumed sweep or
another study with the same settings loads instead of compiling (on the 2-core CPU, a tiny
study's compile went from 8.7 s to 2.7 s). ``--host-devices K`` splits a CPU into K JAX
devices, each flying its share of the chunk.

Results folder layout (``<output>/``)::

    config.resolved.yaml     the complete study; `qbjax sweep` on it repeats the sweep
    gains/<label>.yaml       the gains each controller flew (the resolved config uses these)
    manifest.json            hashes, seed, versions, commit, devices, timings, throughput
    rollouts.parquet         one row per (controller, rollout); columns below
    summary.parquet          per (group, bin, controller): `qbjax.stats.summarize`
    summary.csv              the same, as CSV
    paired.parquet, .csv     paired differences of every two controllers (`paired_table`)
    traces.parquet           decimated trajectories of the first `record.rollouts` scenarios
    parts/state.json         scenario hash and chunk size the parts belong to
    parts/<label>/c000000.parquet   one chunk of one controller (rollouts rows)
    parts/<label>/traces-<n>-<every>.parquet   that controller's recorded trajectories
    parts/run-<process>.json        timing of each run of each process

Rollouts columns: ``controller`` (label), ``rollout`` (scenario index; equal indices are the
same scenario for every controller); the sampled scenario: ``p_<param>`` (true plant),
``noise_sigma_<ch>``, ``noise_bias_<ch>``, ``noise_delay`` [s], ``dist_<field>``,
``init_<ch>``, ``fault_rotor`` (0: none), ``fault_k``, ``fault_onset`` [s] (inf: none),
``fault_shape``, ``fault_ramp``, ``fault_period``, ``fault_duty``; the rollout's metrics
(`qbjax.rollout`): ``win_mean_<window>_<axis>``, ``win_var_<window>_<axis>`` (windows
5_15 .. 60_75 and overall), ``rmse``, ``rmse_x/y/z``, ``max_err``, ``max_tilt`` (largest
|pitch| or |roll| [rad]), ``rate_rms`` (RMS pitch and roll rate [rad/s]), ``effort``,
``sat_time``, ``flight_time``, ``crashed``, ``crash_time``, ``crash_cause`` (none, tilt,
touchdown, flyaway, nonfinite), ``has_fault``, ``pf_rmse``, ``pf_z_rmse``, ``pf_max_err``,
``recovery_time`` [s] with its censoring flag ``recovered`` (False for a faulty crash-free
flight whose error was still above ``sim.recovery_tol`` when it ended: its recovery_time
is then the censoring time, end of flight - onset, not a recovery);
``ctrl_<name>`` for every controller diagnostic (vectors get _1.. or
_x/_y/_z suffixes); and ``success`` (the study's success criteria).

Traces columns (float32): controller, rollout, t, crashed (t at or after the crash: the
vehicle is frozen there), the 12 states (x .. psid), x_ref, y_ref, z_ref, err (|position
error|), u1..u4 (nominal mixer of the commands), F1..F4 (delivered forces).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import time
import types
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from qbjax import io
from qbjax.config import (
    CHANNELS,
    SCENARIO_KEYS,
    Study,
    load_gains,
    load_study,
    parse_study,
    save_gains,
    study_hashes,
    study_to_dict,
)
from qbjax.errors import ConfigError
from qbjax.reference import WINDOW_NAMES, Square
from qbjax.rollout import CRASH_CAUSES, SimConfig, make_rollout
from qbjax.sampling import factor_table, make_sampler, sample_scenarios
from qbjax.stats import paired_table, summarize

FORMAT = 1
OUTPUT_FILES = ("rollouts.parquet", "summary.parquet", "summary.csv", "paired.parquet",
                "paired.csv", "traces.parquet", "manifest.json", "config.resolved.yaml")


# --- Results -----------------------------------------------------------------------------


@dataclasses.dataclass
class SweepResult:
    """A finished sweep: its tables, provenance and resolved config.

    Attributes:
        folder: the results folder.
        rollouts: one row per (controller, rollout) (module docstring).
        summary: per (group, bin, controller) statistics (`qbjax.stats.summarize`).
        paired: paired differences between controllers (`qbjax.stats.paired_table`).
        traces: decimated trajectories of the recorded rollouts, or None.
        manifest: provenance, timings and throughput.
        config: the resolved study, as plain data.
    """

    folder: Path
    rollouts: pd.DataFrame
    summary: pd.DataFrame
    paired: pd.DataFrame
    traces: pd.DataFrame | None
    manifest: dict[str, Any]
    config: dict[str, Any]

    @classmethod
    def load(cls, folder: str | os.PathLike) -> SweepResult:
        """Read a finished results folder back.

        Raises:
            FileNotFoundError: naming the first missing file.
        """
        import yaml

        folder = Path(folder)
        need = ("rollouts.parquet", "summary.parquet", "paired.parquet", "manifest.json",
                "config.resolved.yaml")
        for name in need:
            if not (folder / name).is_file():
                raise FileNotFoundError(
                    f"{folder / name}: missing; {folder} is not a finished sweep results folder"
                )
        traces = folder / "traces.parquet"
        return cls(
            folder=folder,
            rollouts=io.read_parquet(folder / "rollouts.parquet"),
            summary=io.read_parquet(folder / "summary.parquet"),
            paired=io.read_parquet(folder / "paired.parquet"),
            traces=io.read_parquet(traces) if traces.is_file() else None,
            manifest=json.loads((folder / "manifest.json").read_text()),
            config=yaml.safe_load((folder / "config.resolved.yaml").read_text()),
        )

    def table(self, group: str = "all") -> str:
        """The summary of one group as a terminal table."""
        return format_summary(self.summary, group)


def format_summary(summary: pd.DataFrame, group: str = "all") -> str:
    """A compact text table of the summary rows of `group`.

    Headers say what a figure is conditional on: ``| no crash`` over the crash-free
    rollouts, ``| all`` over every rollout with a crash counted as the summary's
    ``crash_loss``.
    """
    s = summary[summary["group"] == group]
    if s.empty:
        return "(no rows)"

    def pct(v):
        return "-" if v != v else f"{100 * v:.1f}"

    def num(v, d=4):
        return "-" if v != v else f"{v:.{d}g}"

    def get(r, *names):  # summaries written before the _nocrash names
        for k in names:
            if k in r.index:
                return r[k]
        return math.nan

    rows = []
    for _, r in s.iterrows():
        row = {"controller": r["controller"]}
        if group != "all":
            row["bin"] = r["bin"]
        row.update({
            "n": int(r["n"]),
            "success %": f"{pct(r['success_rate'])} [{pct(r['success_lo'])}, "
                         f"{pct(r['success_hi'])}]",
            "crash %": pct(r["crash_rate"]),
            "RMSE mean | no crash [m]": (
                f"{num(get(r, 'rmse_mean_nocrash', 'rmse_mean'))} "
                f"[{num(get(r, 'rmse_mean_nocrash_lo', 'rmse_mean_lo'))}, "
                f"{num(get(r, 'rmse_mean_nocrash_hi', 'rmse_mean_hi'))}]"),
            "RMSE p95 | no crash": num(get(r, "rmse_p95_nocrash", "rmse_p95")),
            "RMSE CVaR95 | all": num(get(r, "rmse_cvar95_all")),
            "max err p95 | no crash": num(get(r, "max_err_p95_nocrash", "max_err_p95")),
            "recovered": (f"{int(r['n_recovered'])}/"
                          f"{int(r['n_recovered'] + r['n_not_recovered'])}"
                          if get(r, "n_recovered") == get(r, "n_recovered") else "-"),
            "recovery KM median [s]": num(get(r, "recovery_km_median"), 3),
            "effort | no crash [N^2]": num(get(r, "effort_mean_nocrash", "effort_mean")),
        })
        if r["controller"] != r["baseline"]:
            row["dRMSE | both no crash, vs " + str(r["baseline"])] = (
                f"{num(get(r, 'd_rmse_nocrash', 'd_rmse'), 3)} "
                f"[{num(get(r, 'd_rmse_nocrash_lo', 'd_rmse_lo'), 3)}, "
                f"{num(get(r, 'd_rmse_nocrash_hi', 'd_rmse_hi'), 3)}]"
            )
        rows.append(row)
    return pd.DataFrame(rows).fillna("").to_string(index=False)


# --- Building blocks ---------------------------------------------------------------------


def sim_config(study: Study, record_every: int = 0) -> SimConfig:
    """The rollout's static config for a study."""
    s = study.sim
    max_delay = int(round(study.noise.delay.support()[1] / s.dt_control))
    return SimConfig(
        square=Square(altitude=s.altitude, duration=s.duration),
        dt=s.dt,
        substeps=s.substeps,
        integrator=s.integrator,
        noise=study.noise.any_noise,
        max_delay=max_delay,
        record_every=record_every,
        tilt_crash=math.radians(s.tilt_crash),
        touchdown_crash=s.touchdown_crash,
        flyaway=s.flyaway,
        recovery_tol=s.recovery_tol,
        dtype=s.dtype,
    )


def _columns(name: str, arr: np.ndarray) -> dict[str, np.ndarray]:
    """Flatten one metric (n, ...) into named columns."""
    if arr.dtype == np.bool_:
        conv = arr
    elif np.issubdtype(arr.dtype, np.integer):
        conv = arr.astype(np.int64)
    else:
        conv = arr.astype(np.float64)
    if conv.ndim == 1:
        return {name: conv}
    if name in ("win_mean", "win_var") and conv.shape[1:] == (len(WINDOW_NAMES), 3):
        return {f"{name}_{w.replace('-', '_')}_{ax}": conv[:, i, j]
                for i, w in enumerate(WINDOW_NAMES) for j, ax in enumerate("xyz")}
    base = "rmse" if name == "rmse_xyz" else name
    flat = conv.reshape(conv.shape[0], -1)
    if conv.shape[1:] == (3,):
        suffixes = ["x", "y", "z"]
    else:
        suffixes = [str(i + 1) for i in range(flat.shape[1])]
    return {f"{base}_{s}": flat[:, i] for i, s in enumerate(suffixes)}


METRIC_ORDER = ("crashed", "crash_time", "crash_cause", "flight_time", "rmse", "rmse_xyz",
                "max_err", "max_tilt", "rate_rms", "has_fault", "pf_rmse", "pf_z_rmse",
                "pf_max_err", "recovery_time", "effort", "sat_time", "win_mean", "win_var")
"""Rollouts columns of the metrics, in this order (others follow, then ``ctrl_*``)."""


def metric_table(out: Mapping[str, Any], n: int) -> dict[str, np.ndarray]:
    """Host-side columns of a rollout's outputs (first n rows; no trajectories)."""
    cols: dict[str, np.ndarray] = {}
    keys = [k for k in METRIC_ORDER if k in out]
    keys += sorted(k for k in out if k not in METRIC_ORDER and k not in ("record", "ctrl"))
    for k in keys:
        cols.update(_columns(k, np.asarray(out[k])[:n]))
    for kk, vv in (out.get("ctrl") or {}).items():
        cols.update(_columns(f"ctrl_{kk}", np.asarray(vv)[:n]))
    if "crash_cause" in cols:
        cols["crash_cause"] = np.asarray(CRASH_CAUSES, dtype=object)[cols["crash_cause"]]
    if "recovery_censored" in cols:
        # The censoring flag of recovery_time, beside it: a faulty crash-free flight whose
        # error was back under the tolerance for good before the flight ended.
        cens = cols.pop("recovery_censored")
        rec = cols["has_fault"] & ~cols["crashed"] & ~cens
        ordered = {}
        for k, v in cols.items():
            ordered[k] = v
            if k == "recovery_time":
                ordered["recovered"] = rec
        cols = ordered
    return cols


def trace_table(label: str, record: Mapping[str, Any], indices: np.ndarray,
                crash_time: np.ndarray) -> pd.DataFrame:
    """Long table of recorded trajectories (one row per rollout and sample).

    After a crash the vehicle is frozen where it crashed while the reference moves on;
    ``crashed`` marks those samples (t >= the rollout's crash time).
    """
    t = np.asarray(record["t"])[: len(indices)]
    r, s = t.shape
    ct = np.repeat(np.asarray(crash_time, np.float64)[:r], s)
    cols: dict[str, Any] = {
        "controller": np.full(r * s, label, dtype=object),
        "rollout": np.repeat(np.asarray(indices, np.int64), s),
        "t": t.reshape(-1).astype(np.float32),
        "crashed": t.reshape(-1) >= ct,
    }
    state = np.asarray(record["state"])[:r].reshape(r * s, -1)
    for j, c in enumerate(CHANNELS):
        cols[c] = state[:, j].astype(np.float32)
    ref = np.asarray(record["ref"])[:r].reshape(r * s, 3)
    for j, ax in enumerate("xyz"):
        cols[f"{ax}_ref"] = ref[:, j].astype(np.float32)
    pos = state[:, [0, 2, 4]]
    cols["err"] = np.linalg.norm(ref - pos, axis=1).astype(np.float32)
    U = np.asarray(record["U"])[:r].reshape(r * s, 4)
    F = np.asarray(record["F"])[:r].reshape(r * s, 4)
    for j in range(4):
        cols[f"u{j + 1}"] = U[:, j].astype(np.float32)
    for j in range(4):
        cols[f"F{j + 1}"] = F[:, j].astype(np.float32)
    return pd.DataFrame(cols)


def success_column(df: pd.DataFrame, study: Study) -> np.ndarray:
    """Whether each rollout meets the study's success criteria (a NaN metric passes)."""
    s = study.success
    ok = np.ones(len(df), bool)
    if s.crash_free:
        ok &= ~df["crashed"].to_numpy(bool)
    for name in ("max_err", "rmse", "pf_rmse", "pf_max_err", "recovery_time"):
        bound = getattr(s, name)
        if bound is not None:
            ok &= ~(df[name].to_numpy(float) > bound)
    if s.recovery_time is not None and "recovered" in df:
        # A faulty flight that never recovered has a censoring time, not a recovery time,
        # in recovery_time: it fails a recovery bound whatever that time is.
        ok &= ~(df["has_fault"].to_numpy(bool) & ~df["crashed"].to_numpy(bool)
                & ~df["recovered"].to_numpy(bool))
    return ok


_COMPILED: dict[Any, Any] = {}
"""Compiled executables of this process, by (what, config, controller, batch, devices)."""


def _cached_compile(key, lower):
    """`lower().compile()` once per key (a sweep rerun in a notebook compiles nothing)."""
    if key not in _COMPILED:
        if len(_COMPILED) >= 32:
            _COMPILED.clear()
        _COMPILED[key] = lower().compile()
    return _COMPILED[key]


class _Runner:
    """One controller's rollout over the local devices: each device flies its slice.

    The chunk is laid out over the device mesh along its batch axis (`NamedSharding`), and
    every device runs the *single-device* program on its shard, all dispatched before any
    is awaited, so the devices fly in parallel. A program partitioned over several devices
    (GSPMD or `shard_map`) is optimised differently by XLA (e.g. a division turned into a
    multiplication by a reciprocal in one place and not the other), which moves the last
    bits of some metrics; the single-device program keeps every number independent of the
    device count. Compiled once per device, concurrently.
    """

    def __init__(self, cfg: SimConfig, name: str, gains, nominal, mesh):
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        self.cfg, self.name, self.mesh = cfg, name, mesh
        self.fn = make_rollout(cfg, name, split=False)  # this runner splits the batch itself
        self.devices = list(mesh.devices.flat)
        self.batch = NamedSharding(mesh, P("batch"))
        self.gains = [jax.device_put(gains, d) for d in self.devices]
        self.nominal = [jax.device_put(nominal, d) for d in self.devices]
        self.compiled = None
        self.compile_s = 0.0

    def _shards(self, scenarios) -> list:
        """Each device's slice of the batch, as arrays on that device."""
        sc = jax.device_put(scenarios, self.batch)
        order = {d: i for i, d in enumerate(self.devices)}
        per: list[list] = [[] for _ in self.devices]
        leaves, tree = jax.tree.flatten(sc)
        for leaf in leaves:
            shards = sorted(leaf.addressable_shards, key=lambda s: order[s.device])
            for i, sh in enumerate(shards):
                per[i].append(sh.data)
        return [jax.tree.unflatten(tree, p) for p in per]

    def compile(self, scenarios) -> None:
        """Compile for batches shaped like `scenarios` (once per device, concurrently)."""
        if self.compiled is None:
            self._compile(self._shards(scenarios))

    def __call__(self, scenarios) -> dict:
        """Fly a batch (its size a multiple of the device count); host arrays back."""
        shards = self._shards(scenarios)
        if self.compiled is None:
            self._compile(shards)
        outs = [c(g, n, s) for c, g, n, s in zip(self.compiled, self.gains, self.nominal,
                                                 shards, strict=True)]
        host = [jax.device_get(o) for o in outs]
        return jax.tree.map(lambda *xs: np.concatenate(xs), *host)

    def _compile(self, shards) -> None:
        from concurrent.futures import ThreadPoolExecutor

        t0 = time.perf_counter()
        b = jax.tree.leaves(shards[0])[0].shape[0]

        def compile_on(i):
            key = ("rollout", self.cfg, self.name, b, self.devices[i].id,
                   jax.tree.structure(self.gains[i]),
                   str(jax.tree.map(lambda x: x.dtype, shards[i])))
            return _cached_compile(
                key, lambda: self.fn.lower(self.gains[i], self.nominal[i], shards[i]))

        with ThreadPoolExecutor(len(self.devices)) as pool:
            self.compiled = list(pool.map(compile_on, range(len(self.devices))))
        self.compile_s = time.perf_counter() - t0


# --- The sweep -------------------------------------------------------------------------


def _as_study(config, n, out, check_registry: bool) -> Study:
    if isinstance(config, Study):
        study = config
        if n is not None:
            if int(n) < 1:
                raise ConfigError(f"--n: must be >= 1, got {n}")
            rec = dataclasses.replace(study.record, rollouts=min(study.record.rollouts, int(n)))
            study = study.replace(rollouts=int(n), record=rec)
        if out is not None:
            study = study.replace(output=str(out))
        return study
    if isinstance(config, Mapping):
        return parse_study(config, rollouts=n, output=out, check_registry=check_registry)
    return load_study(config, rollouts=n, output=out, check_registry=check_registry)


def _process(shard: tuple[int, int] | None) -> tuple[int, int, bool]:
    """(index, count, distributed) of this process's share of the chunks."""
    if jax.process_count() > 1:
        if shard is not None:
            raise ConfigError("--shard: not with jax.distributed (processes split by index)")
        return jax.process_index(), jax.process_count(), True
    if shard is None:
        return 0, 1, False
    i, k = shard
    if not (k >= 1 and 0 <= i < k):
        raise ConfigError(f"--shard: expected I/N with 0 <= I < N, got {i}/{k}")
    return i, k, False


def _check_folder(folder: Path, scenario_hash: str, force: bool) -> dict | None:
    """The parts state to resume from (None: start afresh); errors on a foreign folder."""
    state_path = folder / "parts" / "state.json"
    if state_path.is_file():
        state = json.loads(state_path.read_text())
        if state.get("scenario_hash") == scenario_hash and state.get("format") == FORMAT:
            return state
        if not force:
            raise ConfigError(
                f"{folder}: holds the parts of a different study (scenario hash "
                f"{state.get('scenario_hash')}, this one {scenario_hash}); rerun with --force "
                "to replace them, or choose another --out"
            )
        return None
    if folder.exists() and any(folder.iterdir()) and not force:
        known = set(OUTPUT_FILES) | {"parts", "gains"}
        foreign = sorted(p.name for p in folder.iterdir() if p.name not in known)
        if foreign or (folder / "manifest.json").exists():
            raise ConfigError(
                f"{folder}: exists and is not this sweep's results folder "
                f"({', '.join(foreign[:3]) or 'a finished sweep without parts'}); choose "
                "another --out, or --force to write into it"
            )
    return None


def _clear(folder: Path) -> None:
    """Remove what a sweep writes (and nothing else) from `folder`."""
    for name in OUTPUT_FILES:
        (folder / name).unlink(missing_ok=True)
    for sub in ("parts", "gains"):
        if (folder / sub).is_dir():
            shutil.rmtree(folder / sub)


def sweep(config, *, out: str | os.PathLike | None = None, n: int | None = None,
          chunk: int | None = None, force: bool = False, progress: bool = False,
          shard: tuple[int, int] | None = None, devices: int | None = None,
          check_registry: bool = True, stop_after: int | None = None) -> SweepResult | None:
    """Run (or resume) a study and return its results.

    Args:
        config: a study file, a `qbjax.config.Study`, or the study as plain data.
        out: results folder (overrides the study's ``output``).
        n: rollouts per controller (overrides the study's ``rollouts``).
        chunk: rollouts per compiled call (overrides ``execution.chunk``; a resumed sweep
            keeps the chunk its parts were written with).
        force: replace the parts of a different study in the folder.
        progress: show a progress bar (chunks, rollouts per second, time left).
        shard: ``(i, n)``: fly only chunks ``c`` with ``c % n == i`` (no coordinator).
        devices: use the first this many local devices (default: all).
        check_registry: see `qbjax.config.load_study`.
        stop_after: raise KeyboardInterrupt after this many parts are written (to test
            resumption).

    Returns:
        The `SweepResult`, or None when this process's shard is done but others are not.
    """
    t_start = time.perf_counter()
    study = _as_study(config, n, out, check_registry)
    if chunk is not None:
        if int(chunk) < 1:
            raise ConfigError(f"--chunk: must be >= 1, got {chunk}")
        study = study.replace(execution=dataclasses.replace(study.execution, chunk=int(chunk)))
    if study.sim.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    labels = [c.label for c in study.controllers]
    gains, gains_src = {}, {}
    for spec in study.controllers:
        path = study.gains_path(spec)
        gains[spec.label] = load_gains(spec.name, path, gains_dir=study.gains_dir)
        gains_src[spec.label] = str(path) if path is not None else "default_gains()"
    hashes = study_hashes(study, gains)
    folder = Path(study.output)
    pi, pc, distributed = _process(shard)
    all_devs = jax.local_devices()
    if devices is not None and not 1 <= devices <= len(all_devs):
        raise ConfigError(f"--devices: 1..{len(all_devs)} local devices, got {devices}")
    devs = all_devs[:devices] if devices else all_devs
    state = _check_folder(folder, hashes["scenario"], force)
    cfg = sim_config(study)  # may still refuse the settings
    rcfg = None
    if study.record.rollouts:
        rcfg = sim_config(study, record_every=int(round(study.record.every
                                                        / study.sim.dt_control)))

    # Nothing is written before this point: a bad config leaves the disk untouched.
    if state is None and force and folder.exists() and pi == 0:
        _clear(folder)
    chunk_rows = int(state["chunk"]) if state else min(study.execution.chunk, study.rollouts)
    n_chunks = -(-study.rollouts // chunk_rows)
    parts = folder / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    if pc == 1:  # half-written files of a killed run (others may be writing theirs)
        for stale in parts.glob("**/.*.tmp*"):
            stale.unlink(missing_ok=True)
    if state is None:
        io.write_json({"format": FORMAT, "scenario_hash": hashes["scenario"],
                       "config_hash": hashes["config"], "chunk": chunk_rows,
                       "rollouts": study.rollouts, "controllers": labels},
                      parts / "state.json")
    for spec in study.controllers:
        save_gains(spec.name, gains[spec.label], folder / "gains" / f"{spec.label}.yaml",
                   meta={"label": spec.label, "source": gains_src[spec.label]})
    io.write_yaml(study_to_dict(study, gains_paths={c: f"gains/{c}.yaml" for c in labels}),
                  folder / "config.resolved.yaml")

    # The work of this process: (chunk, controller) parts, then recorded trajectories.
    units = [(c, lab) for c in range(n_chunks) if c % pc == pi for lab in labels
             if not (parts / lab / f"c{c:06d}.parquet").is_file()]
    rec_n = study.record.rollouts
    traces_todo = [lab for lab in labels if rec_n and pi == 0
                   and not (parts / lab / _traces_name(study)).is_file()]
    skipped = sum(1 for c in range(n_chunks) if c % pc == pi) * len(labels) - len(units)

    from jax.sharding import Mesh

    mesh = Mesh(np.array(devs), ("batch",))
    ndev = len(devs)
    batch = _padded(chunk_rows, ndev)
    nominal = study.nominal().astype(study.sim.dtype)
    by_name = {c.label: c.name for c in study.controllers}
    runners: dict[str, _Runner] = {}
    run_rec = {"process": pi, "processes": pc, "started": datetime.now(UTC).isoformat(),
               "devices": [str(d) for d in devs], "chunk": chunk_rows, "batch": batch,
               "units_run": 0, "units_skipped": skipped, "rollouts_flown": 0,
               "fly_s": 0.0, "compile_s": 0.0, "traces_s": 0.0, "traces_run": 0,
               "unit_s": []}

    from tqdm.auto import tqdm

    bar = tqdm(total=len(units) + len(traces_todo), disable=not progress, unit="chunk",
               desc=study.name, dynamic_ncols=True, leave=True)
    written = 0
    sampler = None
    t0 = time.perf_counter()
    if units:
        r = study_to_dict(study)
        key = ("sampler", json.dumps({k: r[k] for k in SCENARIO_KEYS}, sort_keys=True,
                                     default=str), batch)
        sampler = _cached_compile(
            key, lambda: make_sampler(study).lower(np.zeros(batch, np.int32)))
    # Compile every program this run needs at once, on as many threads as cores: XLA
    # compiles one program on one core, and a five-controller study needs ten.
    compile_jobs = []
    for lab in dict.fromkeys(lab for _, lab in units):
        runners[lab] = _Runner(cfg, by_name[lab], gains[lab], nominal, mesh)
        compile_jobs.append((runners[lab], lambda c=units[0][0]: sampler(
            np.arange(c * chunk_rows, c * chunk_rows + batch, dtype=np.int32))[0]))
    rec_runners: dict[str, _Runner] = {}
    if traces_todo:
        rb = _padded(rec_n, ndev)
        rec_idx = np.arange(rb, dtype=np.int32)
        rec_scen, _ = sample_scenarios(study, rec_idx)
        for lab in traces_todo:
            rec_runners[lab] = _Runner(rcfg, by_name[lab], gains[lab], nominal, mesh)
            compile_jobs.append((rec_runners[lab], lambda: rec_scen))
    try:
        if compile_jobs:
            from concurrent.futures import ThreadPoolExecutor

            bar.set_description_str(f"{study.name} (compiling {len(compile_jobs)})")
            with ThreadPoolExecutor(min(len(compile_jobs), os.cpu_count() or 1)) as pool:
                list(pool.map(lambda job: job[0].compile(job[1]()), compile_jobs))
            bar.set_description_str(study.name)
            bar.reset(total=bar.total)  # the time left from flying, not compiling
        run_rec["compile_s"] += time.perf_counter() - t0
        current = None
        for c, lab in units:
            t0 = time.perf_counter()
            if current is None or current[0] != c:
                lo = c * chunk_rows
                rows = min(chunk_rows, study.rollouts - lo)
                idx = np.arange(lo, lo + batch, dtype=np.int32)
                scen, extra = sampler(idx)
                factors = factor_table(scen, extra, study.sim.dt_control, rows)
                current = (c, scen, factors, rows, idx[:rows])
            _, scen, factors, rows, ridx = current
            out = runners[lab](scen)
            df = pd.DataFrame({"controller": np.full(rows, lab, dtype=object),
                               "rollout": ridx.astype(np.int64), **factors,
                               **metric_table(out, rows)})
            io.write_parquet(df, parts / lab / f"c{c:06d}.parquet")
            run_rec["fly_s"] += time.perf_counter() - t0
            run_rec["unit_s"].append(round(time.perf_counter() - t0, 4))
            run_rec["units_run"] += 1
            run_rec["rollouts_flown"] += rows
            written += 1
            bar.update(1)
            if run_rec["fly_s"] > 0:
                bar.set_postfix_str(f"{run_rec['rollouts_flown'] / run_rec['fly_s']:.0f} "
                                    "rollouts/s")
            if stop_after is not None and written >= stop_after:
                raise KeyboardInterrupt(f"stopped after {written} parts (stop_after)")
        for lab in traces_todo:
            t0 = time.perf_counter()
            out = rec_runners[lab](rec_scen)
            io.write_parquet(trace_table(lab, out["record"], rec_idx[:rec_n], out["crash_time"]),
                             parts / lab / _traces_name(study))
            run_rec["traces_s"] += time.perf_counter() - t0
            run_rec["traces_run"] += 1
            bar.update(1)
    finally:
        bar.close()
        run_rec["wall_s"] = time.perf_counter() - t_start
        run_rec["peak_rss_mib"] = io.peak_rss_mib()
        if run_rec["units_run"] or run_rec["traces_run"]:
            _append_run(parts / f"run-{pi}.json", run_rec)

    if distributed:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("qbjax-sweep-parts")
        if pi == 0:
            result = _merge(study, folder, labels, chunk_rows, n_chunks, hashes, gains_src)
        multihost_utils.sync_global_devices("qbjax-sweep-merged")
        return result if pi == 0 else SweepResult.load(folder)
    if not _complete(parts, labels, n_chunks, _traces_name(study) if rec_n else None):
        return None
    return _merge(study, folder, labels, chunk_rows, n_chunks, hashes, gains_src)


def _append_run(path: Path, rec: dict) -> None:
    runs = json.loads(path.read_text()) if path.is_file() else []
    runs.append(rec)
    io.write_json(runs, path)


MIN_DEVICE_BATCH = 2
"""Fewest rollouts a device flies per call. XLA compiles a batch of one differently (with
a sensor delay, its metrics differed in the last bits from the same rollout in a larger
batch); from two on, a rollout's numbers do not depend on the batch it is flown in."""


def _padded(rows: int, ndev: int) -> int:
    """Compiled batch for `rows` rollouts over `ndev` devices (a multiple of ndev)."""
    return max(-(-rows // ndev), MIN_DEVICE_BATCH) * ndev


def _traces_name(study: Study) -> str:
    """The traces part of a record setting (another setting records anew)."""
    return f"traces-{study.record.rollouts}-{study.record.every:g}.parquet"


def _complete(parts: Path, labels, n_chunks: int, traces: str | None) -> bool:
    for lab in labels:
        if traces and not (parts / lab / traces).is_file():
            return False
        for c in range(n_chunks):
            if not (parts / lab / f"c{c:06d}.parquet").is_file():
                return False
    return True


def _merge(study: Study, folder: Path, labels, chunk_rows: int, n_chunks: int,
           hashes: dict, gains_src: dict) -> SweepResult:
    """Assemble the parts into the results tables and the manifest."""
    t0 = time.perf_counter()
    parts = folder / "parts"
    frames = []
    for lab in labels:
        f = [io.read_parquet(parts / lab / f"c{c:06d}.parquet") for c in range(n_chunks)]
        d = pd.concat(f, ignore_index=True)
        idx = np.sort(d["rollout"].to_numpy())
        if not np.array_equal(idx, np.arange(study.rollouts)):
            raise RuntimeError(f"{parts / lab}: parts do not hold rollouts 0..{study.rollouts - 1}"
                               " exactly once; rerun with --force")
        frames.append(d.sort_values("rollout", kind="stable"))
    df = pd.concat(frames, ignore_index=True)
    for col in df.columns:
        # A diagnostic only some controllers report is missing (NA) for the others; keep
        # flags boolean rather than object.
        if col.startswith("ctrl_") and df[col].dtype == object:
            try:
                df[col] = df[col].astype("boolean")
            except (TypeError, ValueError):
                pass
    df["success"] = success_column(df, study)
    st = study.stats
    summary = summarize(df, labels, groups=study.groups, confidence=st.confidence,
                        n_resamples=st.bootstrap, seed=study.seed, baseline=st.baseline,
                        crash_loss=study.sim.flyaway)
    paired = paired_table(df, labels, groups=study.groups, confidence=st.confidence,
                          n_resamples=st.bootstrap, seed=study.seed,
                          crash_loss=study.sim.flyaway)
    if study.record.rollouts:
        traces = pd.concat([io.read_parquet(parts / lab / _traces_name(study))
                            for lab in labels], ignore_index=True)
        io.write_parquet(traces, folder / "traces.parquet")
    else:
        (folder / "traces.parquet").unlink(missing_ok=True)
    io.write_parquet(df, folder / "rollouts.parquet")
    io.write_parquet(summary, folder / "summary.parquet")
    io.write_csv(summary, folder / "summary.csv")
    io.write_parquet(paired, folder / "paired.parquet")
    io.write_csv(paired, folder / "paired.csv")

    runs = []
    for p in sorted(parts.glob("run-*.json")):
        runs.extend(json.loads(p.read_text()))
    rates = {}
    for r in runs:
        a = rates.setdefault(r["process"], [0, 0.0])
        a[0] += r["rollouts_flown"]
        a[1] += r["fly_s"]
    rps = sum(n / s for n, s in rates.values() if s > 0)
    n_phys = int(round(study.sim.duration * study.sim.physics_rate))
    devs = jax.local_devices()
    manifest = {
        "study": study.name,
        "format": FORMAT,
        "config_hash": hashes["config"],
        "scenario_hash": hashes["scenario"],
        "seed": study.seed,
        "rollouts_per_controller": study.rollouts,
        "controllers": [{"label": c.label, "name": c.name, "gains": gains_src[c.label]}
                        for c in study.controllers],
        "source": study.source,
        "created": datetime.now(UTC).isoformat(),
        "versions": io.package_versions(),
        "commit": io.git_commit(),
        "host": io.host_info(),
        "devices": {"platform": devs[0].platform, "kind": devs[0].device_kind,
                    "local": len(devs), "processes": jax.process_count()},
        "execution": {"chunk": chunk_rows, "chunks": n_chunks},
        "runs": runs,
        "throughput": {
            "rollouts_per_s": rps,
            "drone_steps_per_s": rps * n_phys,
            "physics_steps_per_rollout": n_phys,
            "note": "rollouts flown / seconds flying (sampling, flying, writing parts; "
                    "compilation excluded), summed over processes",
        },
        "merge_s": time.perf_counter() - t0,
        "peak_rss_mib": io.peak_rss_mib(),
    }
    io.write_json(manifest, folder / "manifest.json")
    # Read back, so that a fresh result and a loaded one are the same object.
    return SweepResult.load(folder)


class _CallableModule(types.ModuleType):
    """This module, callable as `sweep`.

    ``qbjax.sweep`` names both this module and the function: once the module is imported,
    Python binds the package attribute to the module, so the module forwards calls.
    """

    def __call__(self, *args, **kwargs):
        return sweep(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
