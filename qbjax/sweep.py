"""Monte Carlo sweeps: a study's scenarios flown by every controller, in resumable chunks.

    result = qbjax.sweep("configs/fault15.yaml")        # or a Study, or plain data
    result.rollouts                                      # one row per (controller, scenario)
    result.summary                                       # per controller (and group bin)
    result = qbjax.SweepResult.load("results/fault15")   # a finished folder, read back

Execution. Rollout indices 0..n-1 are cut into chunks of `execution.chunk` rows. For each
chunk the scenarios are sampled once (`qbjax.study.sampling`: they depend only on the seed and the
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
(e.g. a job array); whichever shard finishes last (or any later rerun) merges. More in
``docs/cluster.md``. Recipe::

    # one node, all its GPUs: the local devices are used by default
    qbjax sweep configs/fault15.yaml --n 100000
    # a SLURM allocation of 4 nodes (jax.distributed finds the coordinator itself)
    srun -N 4 --ntasks-per-node=1 qbjax sweep configs/fault15.yaml --n 1000000 --distributed
    # elsewhere: give the coordinator explicitly on every node
    qbjax sweep STUDY --distributed --coordinator host0:1234 --num-processes 4 --process-id I
    # no coordinator at all: independent shards, then any rerun merges
    for i in 0 1 2 3; do qbjax sweep STUDY --shard $i/4 & done; wait; qbjax sweep STUDY

What goes wrong. A results folder is locked (`qbjax.io.FolderLock`): a whole sweep
exclusively, each share of a split run its own role, so a second writer is refused with a
message naming the holder. SIGINT and SIGTERM stop the sweep between parts
(`SweepInterrupted`); a failed write (a full disk) raises `SweepOutputError` naming the
folder. Parts carry their checksum and provenance (`qbjax.io.write_part`); on resume and at
the merge a damaged part, or one of another qbjax version or part format, is flown again,
never merged. Every file is written atomically, so nothing half-done is ever left.

Compilation. Each controller's rollout is compiled once per run (plus once more when
trajectories are recorded), all programs concurrently, for the first device only: the other
devices load the same executable (`qbjax.compile_cache.on_device`). Compiled programs are
kept on disk (`qbjax.compile_cache`: ``~/.cache/qbjax/jax`` by default, ``--compile-cache
DIR`` or ``$QBJAX_COMPILE_CACHE`` to choose, ``--no-compile-cache`` to opt out), so that a
rerun, a resumed sweep or another study with the same settings loads them instead of
compiling. Neither the seed nor the number of rollouts is part of a program: the seed is an
input of the sampler, every chunk has the same shape (the last one padded), and a study
smaller than one chunk is padded to a power of two per device. ``--host-devices K`` splits
a CPU into K JAX devices, each flying its share of the chunk.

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
    parts/<label>/c000000.parquet   one chunk of one controller (rollouts rows; checksum
                                    and provenance in the Parquet metadata)
    parts/<label>/traces-<n>-<every>.parquet   that controller's recorded trajectories
    parts/run-<role>.json    each run of a role (all, shard-I-of-N, process-I-of-N): timing,
                             pid, host, the chunks it flew, parts flown again, its stop
    .sweep.lock, .sweep.lock.d/<role>   the folder's locks (who holds a role, and since when)

Rollouts columns: ``controller`` (label), ``rollout`` (scenario index; equal indices are the
same scenario for every controller); the sampled scenario: ``p_<param>`` (true plant),
``noise_sigma_<ch>``, ``noise_bias_<ch>``, ``noise_delay`` [s], ``dist_<field>``,
``init_<ch>``, ``fault_rotor`` (0: none), ``fault_k``, ``fault_onset`` [s] (inf: none),
``fault_shape``, ``fault_ramp``, ``fault_period``, ``fault_duty``; the rollout's metrics
(`qbjax.core.rollout`): ``win_mean_<window>_<axis>``, ``win_var_<window>_<axis>`` (windows
5_15 .. 60_75 and overall), ``rmse``, ``rmse_x/y/z``, ``max_err``, ``max_tilt`` (largest
|pitch| or |roll| [rad]), ``rate_rms`` (RMS pitch and roll rate [rad/s]), ``effort``,
``sat_time``, ``flight_time``, ``crashed``, ``crash_time``, ``crash_cause`` (``none``;
``tilt``: |pitch| or |roll| over the limit, a tipped touchdown included; ``touchdown``: the
ground hit faster than the limit; ``flyaway``: the position error over the limit;
``nonfinite``: the plant state inf/NaN; ``nonfinite_command``: an inf/NaN rotor command from
a finite measurement; see `qbjax.core.rollout.CRASH_CAUSES`), ``has_fault``, ``pf_rmse``,
``pf_z_rmse``, ``pf_max_err``, ``recovery_time`` [s] with its censoring flag ``recovered``
(False for a faulty crash-free flight whose error was still above ``sim.recovery_tol`` when
it ended: its recovery_time is then the censoring time, end of flight - onset, not a
recovery); ``ctrl_<name>`` for every controller diagnostic (vectors get _1.. or _x/_y/_z
suffixes); and ``success`` (the study's success criteria).

Traces columns (float32): controller, rollout, t, crashed (t at or after the crash: the
vehicle is frozen there), the 12 states (x .. psid), x_ref, y_ref, z_ref, err (|position
error|), u1..u4 (nominal mixer of the commands), F1..F4 (delivered forces).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import os
import shutil
import signal
import socket
import sys
import threading
import time
import types
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from qbjax import io
from qbjax.compile_cache import DiskCache, on_device
from qbjax.core.reference import WINDOW_NAMES
from qbjax.core.rollout import CRASH_CAUSES, SimConfig, make_rollout
from qbjax.errors import ConfigError
from qbjax.stats import paired_table, summarize
from qbjax.study import (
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
from qbjax.study.sampling import factor_table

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

    def _repr_html_(self) -> str:
        """The whole-study summary as an HTML table (what Jupyter shows for a result)."""
        import html

        s = self.summary[self.summary["group"] == "all"]
        names = {"controller": "controller", "n": "n", "success_rate": "success",
                 "crash_rate": "crash rate", "rmse_mean_nocrash": "RMSE mean, no crash [m]",
                 "rmse_p95_nocrash": "RMSE p95, no crash [m]",
                 "max_err_p95_nocrash": "max err p95, no crash [m]",
                 "rmse_mean_all": "RMSE mean, crash = loss [m]",
                 "recovery_km_median": "recovery median [s]",
                 "effort_mean_nocrash": "effort, no crash [N^2]"}
        names = {k: v for k, v in names.items() if k in s.columns}
        table = s[list(names)].rename(columns=names).to_html(
            index=False, float_format=lambda v: f"{v:.4g}", na_rep="-")
        head = (f"<p><b>{html.escape(str(self.manifest.get('study', '')))}</b>: "
                f"{self.manifest.get('rollouts_per_controller', '')} rollouts per controller "
                f"in {html.escape(str(self.folder))}</p>")
        return head + table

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
        square=study.trajectory(),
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
"""Compiled executables of this process, by (what, config, controller, batch, device)."""


def _compile_entry(key, lower, disk: DiskCache | None = None, device=None):
    """(executable, lowered, serialized executable or None) of `lower()`, compiled once per
    key; with `disk`, loaded from or kept in that on-disk cache across processes."""
    entry = _COMPILED.get(key)
    if entry is None:
        lowered = lower()
        entry = (*(disk or DiskCache(None)).compile_payload(lowered, device), lowered)
        if len(_COMPILED) >= 64:
            _COMPILED.clear()
        _COMPILED[key] = entry
    return entry


def _cached_compile(key, lower, disk: DiskCache | None = None, device=None):
    """`lower().compile()` once per key (a sweep rerun in a notebook compiles nothing)."""
    return _compile_entry(key, lower, disk, device)[0]


def _sampler(study: Study, batch: int, disk: DiskCache | None):
    """The study's compiled sampler, ``indices (batch,) -> (scenarios, extra)``.

    The same draws as `qbjax.study.sampling.make_sampler`, but the seed is an input of the
    program rather than a constant in it, and the number of rollouts is not part of it: a
    rerun with another seed or ``--n`` loads the program from the compile cache.
    """
    import functools

    from qbjax.study import sampling

    r = study_to_dict(study)
    key = ("sampler", json.dumps({k: r[k] for k in SCENARIO_KEYS if k not in ("seed", "rollouts")},
                                 sort_keys=True, default=str), batch, study.sim.dtype)
    dtype = np.dtype(study.sim.dtype)

    def sample(seed, idx):
        seeded = dataclasses.replace(study, seed=seed)
        return jax.vmap(functools.partial(sampling._sample_one, seeded, dtype))(idx)

    # As jax.random.key(seed) takes a Python int (int64, narrowed without x64).
    seed = jax.numpy.asarray(np.int64(study.seed))
    compiled = _cached_compile(
        key, lambda: jax.jit(sample).lower(seed, np.zeros(batch, np.int32)), disk)
    return lambda idx: compiled(seed, idx)


class _Runner:
    """One controller's rollout over the local devices: each device flies its slice.

    The chunk is laid out over the device mesh along its batch axis (`NamedSharding`), and
    every device runs the *single-device* program on its shard, all dispatched before any
    is awaited, so the devices fly in parallel. A program partitioned over several devices
    (GSPMD or `shard_map`) is optimised differently by XLA (e.g. a division turned into a
    multiplication by a reciprocal in one place and not the other), which moves the last
    bits of some metrics; the single-device program keeps every number independent of the
    device count. It is compiled once, for the first device (or loaded from the on-disk
    cache), and the same executable is loaded onto the others (`on_device`).
    """

    def __init__(self, cfg: SimConfig, name: str, gains, nominal, mesh,
                 disk: DiskCache | None = None):
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        self.cfg, self.name, self.mesh, self.disk = cfg, name, mesh, disk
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
        """Compile for batches shaped like `scenarios` (once, shared by every device)."""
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
        t0 = time.perf_counter()
        b = jax.tree.leaves(shards[0])[0].shape[0]

        def key(i):
            return ("rollout", self.cfg, self.name, b, self.devices[i].id,
                    jax.tree.structure(self.gains[i]),
                    str(jax.tree.map(lambda x: x.dtype, shards[i])))

        def lower(i):
            return self.fn.lower(self.gains[i], self.nominal[i], shards[i])

        first, payload, lowered = _compile_entry(key(0), lambda: lower(0), self.disk,
                                                 self.devices[0])
        self.compiled = [first]
        for i in range(1, len(self.devices)):
            k = key(i)
            if k not in _COMPILED:
                moved = on_device(payload, lowered, self.devices[i])
                if moved is not None:
                    _COMPILED[k] = moved, payload, lowered
            self.compiled.append(_cached_compile(k, lambda i=i: lower(i)))
        self.compile_s = time.perf_counter() - t0


# --- The sweep -------------------------------------------------------------------------


def _as_study(config, n, out, check_registry: bool, overrides=None) -> Study:
    if overrides and isinstance(config, Study):  # re-validated with the overrides applied
        config = study_to_dict(config)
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
        return parse_study(config, rollouts=n, output=out, check_registry=check_registry,
                           overrides=overrides)
    return load_study(config, rollouts=n, output=out, check_registry=check_registry,
                      overrides=overrides)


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
        known = set(OUTPUT_FILES) | {"parts", "gains", io.LOCK_FILE, io.LOCK_DIR}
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


def _compile_bar(n: int, progress: bool, name: str):
    """The compile phase's progress bar: programs compiled, elapsed, time left."""
    from tqdm.auto import tqdm

    return tqdm(total=n, disable=not progress or not n, desc=f"{name}: compiling",
                unit="program", dynamic_ncols=True, leave=True)


def _compile_all(jobs: Sequence[Callable[[], Any]], bar) -> None:
    """Run the compile `jobs` on as many threads as cores, `bar` ticking as each ends.

    XLA compiles one program on one core, and a five-controller study needs ten; the first
    failure is raised once the others are done.
    """
    from concurrent.futures import ThreadPoolExecutor, as_completed

    if not jobs:
        return
    with ThreadPoolExecutor(min(len(jobs), os.cpu_count() or 1)) as pool:
        for done in as_completed([pool.submit(job) for job in jobs]):
            done.result()
            bar.update(1)


def sweep(config, *, out: str | os.PathLike | None = None, n: int | None = None,
          chunk: int | None = None, force: bool = False, progress: bool = False,
          shard: tuple[int, int] | None = None, devices: int | None = None,
          check_registry: bool = True, stop_after: int | None = None,
          set: Mapping[str, Any] | Sequence[str] | None = None,
          compile_cache: str | os.PathLike | bool | None = None) -> SweepResult | None:
    """Run (or resume) a study and return its results.

    Args:
        config: a study file, a `qbjax.study.Study`, or the study as plain data.
        out: results folder (overrides the study's ``output``).
        n: rollouts per controller (overrides the study's ``rollouts``).
        chunk: rollouts per compiled call (overrides ``execution.chunk``; a resumed sweep
            keeps the chunk its parts were written with).
        force: replace the parts of a different study in the folder.
        progress: show a progress bar (chunks, rollouts per second, time left).
        shard: ``(i, n)``: fly only chunks ``c`` with ``c % n == i`` (no coordinator).
        devices: use the first this many local devices (default: all).
        check_registry: see `qbjax.study.load_study`.
        stop_after: raise KeyboardInterrupt after this many parts are written (to test
            resumption).
        set: overrides of the study's fields, as ``qbjax sweep --set``: a mapping of dotted
            keys to values (``{"fault.magnitude": 0.3, "seed": 7}``) or ``"key=value"``
            strings; validated as the file is.
        compile_cache: folder of the on-disk cache of compiled programs; None: the default
            (`qbjax.compile_cache.default_folder`: ``$QBJAX_COMPILE_CACHE`` or
            ``~/.cache/qbjax/jax``); False: no cache.

    Returns:
        The `SweepResult`, or None when this process's shard is done but others are not.

    Raises:
        ConfigError: a bad study or argument, or a folder holding another study.
        qbjax.io.FolderBusy: another process writes the folder (a ConfigError).
        SweepInterrupted: SIGINT or SIGTERM arrived; every finished part is kept.
        SweepOutputError: the folder cannot be written (full disk, permissions).
        SweepPartError: a part of another process was found damaged while merging.
    """
    t_start = time.perf_counter()
    study = _as_study(config, n, out, check_registry, set)
    if chunk is not None:
        if int(chunk) < 1:
            raise ConfigError(f"--chunk: must be >= 1, got {chunk}")
        study = study.replace(execution=dataclasses.replace(study.execution, chunk=int(chunk)))
    if study.sim.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    gains, gains_src = {}, {}
    for spec in study.controllers:
        path = study.gains_path(spec)
        gains[spec.label] = load_gains(spec.name, path, gains_dir=study.gains_dir)
        gains_src[spec.label] = str(path) if path is not None else "default_gains()"
    hashes = study_hashes(study, gains)
    folder = Path(study.output)
    pi, pc, distributed = _process(shard)
    if force and pc > 1:
        raise ConfigError("--force: not with --shard or jax.distributed (the processes share "
                          "the folder, and one must not clear it under the others); remove "
                          "the folder first, or choose another --out")
    all_devs = jax.local_devices()
    if devices is not None and not 1 <= devices <= len(all_devs):
        raise ConfigError(f"--devices: 1..{len(all_devs)} local devices, got {devices}")
    devs = all_devs[:devices] if devices else all_devs
    _check_folder(folder, hashes["scenario"], force)  # refuse a foreign folder untouched
    cfg = sim_config(study)  # may still refuse the settings
    rcfg = None
    if study.record.rollouts:
        rcfg = sim_config(study, record_every=int(round(study.record.every
                                                        / study.sim.dt_control)))
    # Nothing is written before this point: a bad config leaves the disk untouched.
    role = "all" if pc == 1 else f"{'process' if distributed else 'shard'}-{pi}-of-{pc}"
    with _Signals() as signals, _output_errors(folder), \
            io.FolderLock(folder, role, shared=pc > 1):
        return _sweep_locked(study, folder, gains, gains_src, hashes, force, progress,
                             (pi, pc, distributed, role), devs, cfg, rcfg, stop_after,
                             signals, t_start, compile_cache)


def _sweep_locked(study, folder, gains, gains_src, hashes, force, progress, proc, devs,
                  cfg, rcfg, stop_after, signals, t_start,
                  compile_cache=None) -> SweepResult | None:
    """The sweep, with the folder locked for this process's role (see `sweep`)."""
    pi, pc, distributed, role = proc
    labels = [c.label for c in study.controllers]
    state = _check_folder(folder, hashes["scenario"], force)  # again, now under the lock
    if state is None and force and folder.exists():
        _clear(folder)
    chunk_rows = int(state["chunk"]) if state else min(study.execution.chunk, study.rollouts)
    n_chunks = -(-study.rollouts // chunk_rows)
    parts = folder / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    if pc == 1:  # half-written files of a killed run (the lock: nobody else writes now)
        for stale in folder.glob("**/.*.tmp*"):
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
    meta = _PartMeta(study, hashes["scenario"], chunk_rows)

    # The work of this process: (chunk, controller) parts, then recorded trajectories. A
    # part already there is checked (checksum, format, version) and flown again if bad.
    reflown: list[str] = []

    def todo(path: Path, expect: dict) -> bool:
        if not path.is_file():
            return True
        try:
            io.read_part(path, expect)
            return False
        except io.PartError as exc:
            rel = path.relative_to(folder)
            print(f"qbjax sweep: {folder}: {rel}: {exc}; not merged, flying it again",
                  file=sys.stderr)
            path.unlink(missing_ok=True)
            reflown.append(str(rel))
            return True

    mine = [c for c in range(n_chunks) if c % pc == pi]
    units = [(c, lab) for c in mine for lab in labels
             if todo(parts / lab / f"c{c:06d}.parquet", meta.chunk(lab, c))]
    rec_n = study.record.rollouts
    traces_todo = [lab for lab in labels if rec_n and pi == 0
                   and todo(parts / lab / _traces_name(study), meta.traces(lab))]
    skipped = len(mine) * len(labels) - len(units)

    from jax.sharding import Mesh

    mesh = Mesh(np.array(devs), ("batch",))
    ndev = len(devs)
    batch = _compiled_batch(chunk_rows, study.execution.chunk, ndev)
    if compile_cache is None or compile_cache is True:
        disk = DiskCache.default()
    else:
        disk = DiskCache(compile_cache or None)
    nominal = study.nominal().astype(study.sim.dtype)
    by_name = {c.label: c.name for c in study.controllers}
    runners: dict[str, _Runner] = {}
    run_rec = {"process": pi, "processes": pc, "role": role, "pid": os.getpid(),
               "host": socket.gethostname(), "started": datetime.now(UTC).isoformat(),
               "devices": [str(d) for d in devs], "chunk": chunk_rows, "batch": batch,
               "units_run": 0, "units_skipped": skipped, "reflown": reflown, "chunks": [],
               "rollouts_flown": 0, "fly_s": 0.0, "compile_s": 0.0, "traces_s": 0.0,
               "traces_run": 0, "unit_s": []}

    from tqdm.auto import tqdm

    bar = None
    written = 0
    sampler = None
    t0 = time.perf_counter()
    rb = _padded(rec_n, ndev) if traces_todo else 0
    # Every program this run compiles (the scenario samplers and each controller's rollout),
    # with a bar of its own: a cold compile of a five-controller study takes minutes.
    n_programs = (bool(units) + len(dict.fromkeys(lab for _, lab in units)) + len(traces_todo)
                  + bool(traces_todo and (not units or rb > batch)))
    try:
        with _compile_bar(n_programs, progress, study.name) as cbar:
            if units:
                sampler = _sampler(study, batch, disk)
                cbar.update(1)
            compile_jobs = []
            for lab in dict.fromkeys(lab for _, lab in units):
                runners[lab] = _Runner(cfg, by_name[lab], gains[lab], nominal, mesh, disk)
                compile_jobs.append((runners[lab], lambda c=units[0][0]: sampler(
                    np.arange(c * chunk_rows, c * chunk_rows + batch, dtype=np.int32))[0]))
            rec_runners: dict[str, _Runner] = {}
            if traces_todo:
                rec_idx = np.arange(rb, dtype=np.int32)
                if sampler is None or rb > batch:
                    rec_scen = _sampler(study, rb, disk)(rec_idx)[0]
                    cbar.update(1)
                else:  # the first rows of the chunk sampler's batch: no other sampler
                    rec_scen = jax.tree.map(lambda v: v[:rb],
                                            sampler(np.arange(batch, dtype=np.int32))[0])
                for lab in traces_todo:
                    rec_runners[lab] = _Runner(rcfg, by_name[lab], gains[lab], nominal, mesh,
                                               disk)
                    compile_jobs.append((rec_runners[lab], lambda: rec_scen))
            # Largest programs first (the gains' size tells the AFTC from the simple laws), so
            # that no long compilation starts last.
            compile_jobs.sort(
                key=lambda job: -sum(np.size(x) for x in jax.tree.leaves(job[0].gains[0])))
            _compile_all([lambda job=job: job[0].compile(job[1]()) for job in compile_jobs],
                         cbar)
        bar = tqdm(total=len(units) + len(traces_todo), disable=not progress, unit="chunk",
                   desc=study.name, dynamic_ncols=True, leave=True)
        run_rec["compile_s"] += time.perf_counter() - t0
        run_rec["compile_cache"] = disk.stats()
        current = None
        for c, lab in units:
            signals.hold()  # a signal now waits for this part: the sweep stops between parts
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
            io.write_part(df, parts / lab / f"c{c:06d}.parquet", meta.chunk(lab, c))
            run_rec["fly_s"] += time.perf_counter() - t0
            run_rec["unit_s"].append(round(time.perf_counter() - t0, 4))
            run_rec["units_run"] += 1
            run_rec["rollouts_flown"] += rows
            if not run_rec["chunks"] or run_rec["chunks"][-1] != c:
                run_rec["chunks"].append(c)
            written += 1
            bar.update(1)
            if run_rec["fly_s"] > 0:
                bar.set_postfix_str(f"{run_rec['rollouts_flown'] / run_rec['fly_s']:.0f} "
                                    "rollouts/s")
            signals.release()  # raises SweepInterrupted if a signal came meanwhile
            if stop_after is not None and written >= stop_after:
                raise KeyboardInterrupt(f"stopped after {written} parts (stop_after)")
        for lab in traces_todo:
            signals.hold()
            t0 = time.perf_counter()
            out = rec_runners[lab](rec_scen)
            io.write_part(trace_table(lab, out["record"], rec_idx[:rec_n], out["crash_time"]),
                          parts / lab / _traces_name(study), meta.traces(lab))
            run_rec["traces_s"] += time.perf_counter() - t0
            run_rec["traces_run"] += 1
            written += 1
            bar.update(1)
            signals.release()
    except KeyboardInterrupt as exc:
        run_rec["stopped"] = getattr(exc, "name", "KeyboardInterrupt")
        if isinstance(exc, SweepInterrupted):
            exc.written = written
            exc.remaining = len(units) + len(traces_todo) - written
        raise
    finally:
        if bar is not None:
            bar.close()
        run_rec["wall_s"] = time.perf_counter() - t_start
        run_rec["peak_rss_mib"] = io.peak_rss_mib()
        if run_rec["units_run"] or run_rec["traces_run"] or reflown:
            try:
                _append_run(parts / f"run-{role}.json", run_rec)
            except OSError as exc:  # e.g. the full disk that stopped the sweep
                print(f"qbjax sweep: {folder}: the record of this run is lost ({exc})",
                      file=sys.stderr)

    merge = (study, folder, labels, chunk_rows, n_chunks, hashes, gains_src, meta)
    if distributed:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("qbjax-sweep-parts")
        result = None
        if pi == 0:
            with signals.merging(), io.FolderLock(folder, "merge"):
                result = _merge(*merge)
        multihost_utils.sync_global_devices("qbjax-sweep-merged")
        return result if pi == 0 else SweepResult.load(folder)
    if not _complete(parts, labels, n_chunks, _traces_name(study) if rec_n else None):
        return None
    # Shards finishing together both merge, one after the other (the same tables).
    with signals.merging(), io.FolderLock(folder, "merge"):
        return _merge(*merge)


class SweepInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped a sweep between two parts; every finished part is kept.

    Attributes:
        signum: the signal; ``exit_code`` is the shell's ``128 + signum`` (130, 143).
        written: parts this run wrote; ``remaining``: parts of this process still to fly.
    """

    def __init__(self, signum: int):
        self.signum = int(signum)
        self.name = signal.Signals(signum).name
        self.exit_code = 128 + self.signum
        self.written = 0
        self.remaining: int | None = None
        super().__init__(f"stopped by {self.name}; rerun the same sweep to resume")


class _Signals:
    """SIGINT and SIGTERM (a SLURM job's time limit) as `SweepInterrupted`.

    Between `hold` and `release` (one part: fly, write) a first signal is held until the
    part is written, so that a sweep stops between parts; a second one, or one outside,
    raises at once. A part is written atomically either way, so nothing half-done is left.
    """

    def __init__(self):
        self.pending: int | None = None
        self.defer = False
        self.old: dict[int, Any] = {}

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self.old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self.old.items():
            signal.signal(s, handler)

    def _handle(self, signum, frame) -> None:
        if self.defer and self.pending is None:
            self.pending = signum
            return
        raise SweepInterrupted(signum)

    def hold(self) -> None:
        """From now on, hold a first signal (until `release`)."""
        self.defer = True

    def release(self) -> None:
        """Stop holding; raise `SweepInterrupted` for a signal held meanwhile."""
        self.defer = False
        if self.pending is not None:
            raise SweepInterrupted(self.pending)

    @contextlib.contextmanager
    def merging(self):
        """Hold a first signal during the merge; once merged, the sweep is complete, so
        it ends normally (saying that the signal came too late to stop anything)."""
        self.hold()
        yield
        self.defer = False
        if self.pending is not None:
            print(f"qbjax sweep: {signal.Signals(self.pending).name} came during the merge; "
                  "the sweep is complete", file=sys.stderr)


class SweepOutputError(RuntimeError):
    """The results folder could not be written (a full disk, no permission).

    Attributes:
        errno: the failed call's error number (or None).
    """

    def __init__(self, message: str, errno_: int | None = None):
        super().__init__(message)
        self.errno = errno_


class SweepPartError(RuntimeError):
    """A part found damaged at the merge (it is removed: a rerun flies it again)."""


_ADVICE = {
    errno.ENOSPC: "free some space (or move the folder) and rerun the same command",
    errno.EDQUOT: "free some of the quota (or move the folder) and rerun the same command",
    errno.EACCES: "make the folder writable (or choose another --out) and rerun",
    errno.EPERM: "make the folder writable (or choose another --out) and rerun",
    errno.EROFS: "the filesystem is read-only: choose another --out",
}


@contextlib.contextmanager
def _output_errors(folder: Path):
    """An OSError while the sweep writes its folder, as a `SweepOutputError` naming it."""
    try:
        yield
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        advice = _ADVICE.get(exc.errno, "fix the cause and rerun the same command")
        raise SweepOutputError(
            f"{folder}: cannot write the results folder: {exc.strerror or exc}{where}. "
            "Every part finished so far is kept whole and nothing half-written is left: "
            f"{advice} to fly only the parts still missing.", exc.errno) from exc


class _PartMeta:
    """What a part's metadata must say for it to belong to this sweep (`io.read_part`)."""

    def __init__(self, study: Study, scenario_hash: str, chunk_rows: int):
        self.study, self.chunk_rows = study, chunk_rows
        self.base = {"qbjax": io.package_versions()["qbjax"], "scenario_hash": scenario_hash}

    def chunk(self, label: str, c: int) -> dict:
        lo = c * self.chunk_rows
        return {**self.base, "controller": label, "chunk": c, "first": lo,
                "rows": min(self.chunk_rows, self.study.rollouts - lo)}

    def traces(self, label: str) -> dict:
        return {**self.base, "controller": label, "traces": _traces_name(self.study)}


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


def _compiled_batch(rows: int, chunk: int, ndev: int) -> int:
    """Compiled batch of chunks of `rows` rollouts (`chunk`: the study's full chunk).

    A study smaller than one chunk flies a power of two per device (at most the full
    chunk's share), so that studies of other sizes reuse the same compiled programs (a
    rerun with another ``--n`` loads them from the compile cache); the padding rows are
    flown and dropped.
    """
    need = _padded(rows, ndev)
    if rows >= chunk:
        return need
    per = 1 << (need // ndev - 1).bit_length()
    return max(min(per, _padded(chunk, ndev) // ndev) * ndev, need)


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


def _read_part(folder: Path, path: Path, expect: dict) -> pd.DataFrame:
    try:
        return io.read_part(path, expect)
    except io.PartError as exc:
        path.unlink(missing_ok=True)
        raise SweepPartError(
            f"{folder}: {path.relative_to(folder)}: {exc}; not merged, and removed: rerun "
            "the sweep (or the shard that flew it) to fly it again") from None


def _merge(study: Study, folder: Path, labels, chunk_rows: int, n_chunks: int,
           hashes: dict, gains_src: dict, meta: _PartMeta) -> SweepResult:
    """Assemble the parts (each checked again) into the results tables and the manifest.

    The manifest goes first and comes last: a folder whose merge was cut short is not
    taken for a finished one (`SweepResult.load`), and a rerun merges again.
    """
    t0 = time.perf_counter()
    parts = folder / "parts"
    (folder / "manifest.json").unlink(missing_ok=True)
    frames = []
    for lab in labels:
        f = [_read_part(folder, parts / lab / f"c{c:06d}.parquet", meta.chunk(lab, c))
             for c in range(n_chunks)]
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
    from qbjax.columns import describe

    if study.record.rollouts:
        traces = pd.concat([_read_part(folder, parts / lab / _traces_name(study),
                                       meta.traces(lab)) for lab in labels],
                           ignore_index=True)
        traces.attrs = {"columns": json.dumps(describe(traces.columns, "traces"))}
        io.write_parquet(traces, folder / "traces.parquet")
    else:
        (folder / "traces.parquet").unlink(missing_ok=True)
    # Units and meanings in each table's schema metadata; one JSON string, as pandas copies
    # attrs along with every frame derived from this one.
    df.attrs["columns"] = json.dumps(describe(df.columns))
    summary.attrs = {"columns": json.dumps(describe(summary.columns, "summary"))}
    paired.attrs = {"columns": json.dumps(describe(paired.columns, "paired"))}
    io.write_parquet(df, folder / "rollouts.parquet")
    io.write_parquet(summary, folder / "summary.parquet")
    io.write_csv(summary, folder / "summary.csv")
    io.write_parquet(paired, folder / "paired.parquet")
    io.write_csv(paired, folder / "paired.csv")

    runs = []
    for p in sorted(parts.glob("run-*.json")):
        runs.extend(json.loads(p.read_text()))
    runs.sort(key=lambda r: r.get("started", ""))  # one file per role: in time order
    rates = {}
    for r in runs:
        a = rates.setdefault(r.get("role", r["process"]), [0, 0.0])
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
        "controllers": [_gains_provenance(study, c, gains_src[c.label], folder)
                        for c in study.controllers],
        "command": _command_line(),
        "source": study.source,
        "created": datetime.now(UTC).isoformat(),
        "versions": {**io.package_versions(), **_dependency_versions()},
        "commit": io.git_commit(),
        "host": {**io.host_info(), "cpu_model": _cpu_model()},
        "devices": {"platform": devs[0].platform, "kind": devs[0].device_kind,
                    "local": len(devs), "processes": jax.process_count()},
        "execution": {"chunk": chunk_rows, "chunks": n_chunks,
                      "roles": sorted({r.get("role", "all") for r in runs})},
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


def _gains_provenance(study: Study, spec, source: str, folder: Path) -> dict[str, Any]:
    """A controller's manifest entry: its gains file relative to the study file (or
    "defaults") and the SHA-256 of the gains' values (independent of the file's layout)."""
    import hashlib

    from qbjax.study import gains_to_data

    rel = "defaults"
    if source != "default_gains()":
        base = Path(study.source).resolve().parent if study.source else Path.cwd()
        rel = os.path.relpath(Path(source).resolve(), base)
    values = gains_to_data(load_gains(spec.name, folder / "gains" / f"{spec.label}.yaml"))
    digest = hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()
    return {"label": spec.label, "name": spec.name, "gains": rel, "gains_sha256": digest}


def _command_line() -> list[str]:
    """The ``qbjax`` command that ran this sweep, else how this process was started."""
    cli = sys.modules.get("qbjax.cli.main")
    if cli is not None and getattr(cli, "INVOCATION", None):
        return list(cli.INVOCATION)
    return [os.path.basename(sys.argv[0]) if sys.argv else "", *sys.argv[1:]]


def _dependency_versions() -> dict[str, str]:
    """Versions of every runtime dependency qbjax declares (and of those not yet listed)."""
    import re
    from importlib import metadata

    names = {"optax", "matplotlib", "scipy", "tqdm"}
    try:
        for req in metadata.requires("qbjax") or ():
            if "extra ==" not in req:
                names.add(re.split(r"[ <>=!~;\[]", req, maxsplit=1)[0])
    except metadata.PackageNotFoundError:
        pass
    out = {}
    for name in sorted(names):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def _cpu_model() -> str | None:
    """The CPU's model name (Linux /proc/cpuinfo, else what the platform reports)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


class _CallableModule(types.ModuleType):
    """This module, callable as `sweep`.

    ``qbjax.sweep`` names both this module and the function: once the module is imported,
    Python binds the package attribute to the module, so the module forwards calls.
    """

    def __call__(self, *args, **kwargs):
        return sweep(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
