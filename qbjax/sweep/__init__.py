"""Monte Carlo sweeps: a study's scenarios flown by every controller, in resumable chunks.

    result = qbjax.sweep.run("configs/fault15.yaml")    # or a Study, or plain data
    result.rollouts                                      # one row per (controller, scenario)
    result.summary                                       # per controller (and group bin)
    result = qbjax.SweepResult.load("results/fault15")   # a finished folder, read back

Execution. Rollout indices 0..n-1 are cut into chunks of `execution.chunk` rows. For each
chunk the scenarios are sampled once (`qbjax.study.sampling`: they depend only on the seed
and the rollout index) and flown by each controller under one compiled jit + vmap call,
sharded over all local devices along the batch axis (a `jax.sharding` mesh; each device
flies its slice with the single-device program, see `devices.DeviceRunner`; a chunk is
padded to a multiple of the device count and the padding dropped). Memory is bounded by the
chunk, however many rollouts the study asks for. Each (chunk, controller) is written
atomically as its own part; a rerun with the same study skips the parts that exist, so an
interrupted sweep resumes with no lost or duplicated rows, and the result is the same
whatever the chunk size, the device count or the number of interruptions.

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

What goes wrong. A results folder is locked (`lock.FolderLock`): a whole sweep
exclusively, each share of a split run its own role, so a second writer is refused with a
message naming the holder. SIGINT and SIGTERM stop the sweep between parts
(`SweepInterrupted`); a failed write (a full disk) raises `SweepOutputError` naming the
folder. Parts carry their checksum and provenance (`parts.write_part`); on resume and at
the merge a damaged part, or one of another qbjax version or part format, is flown again,
never merged. Every file is written atomically, so nothing half-done is ever left.

Compilation. Each controller's rollout is compiled once per run (plus once more when
trajectories are recorded), all programs concurrently, for the first device only: the other
devices load the same executable (`compile_cache.on_device`). Compiled programs are
kept on disk (`compile_cache`: ``~/.cache/qbjax/jax`` by default, ``--compile-cache
DIR`` or ``$QBJAX_COMPILE_CACHE`` to choose, ``--no-compile-cache`` to opt out), so that a
rerun, a resumed sweep or another study with the same settings loads them instead of
compiling; a second index, keyed by a fingerprint of everything a program depends on (the
qbjax sources, the settings and shapes, a user controller's code, versions, CPU, flags),
finds them without tracing and lowering them first. Neither the seed nor the number of
rollouts is part of a program: the seed is an input of the sampler, every chunk has the
same shape (the last one padded), and a study smaller than one chunk is padded to a power
of two per device. ``--host-devices K`` splits
a CPU into K JAX devices, each flying its share of the chunk.

Results folder: ``config.resolved.yaml``, ``gains/``, ``manifest.json``, ``rollouts.parquet``,
``summary.parquet`` (.csv), ``paired.parquet`` (.csv), ``traces.parquet``, ``parts/`` and the
locks; `qbjax.sweep.folder` gives the layout file by file and reads a folder back
(`SweepResult.load`).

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

Modules: `loop` (`run`: chunks, parts, resume), `devices` (the batch over devices and the
chunks over processes), `compile_cache` (compiled programs in memory and on disk), `folder`
(the results folder: layout, `SweepResult`), `parts` (checksummed parts), `merge` (parts
into tables), `manifest`, `lock`, `stops` (signals and errors), `columns` (building and
documenting the tables' columns).
The public names below load on first use, so that ``import qbjax.sweep.columns`` (``qbjax
columns``) does not import JAX.
"""

from __future__ import annotations

import importlib

_PUBLIC = {
    "run": "loop", "sim_config": "loop",
    "SweepResult": "folder", "format_summary": "folder", "Layout": "folder",
    "FolderError": "folder", "MissingFile": "folder", "PartError": "parts",
    "metric_table": "columns", "trace_table": "columns", "success_column": "columns",
    "METRIC_ORDER": "columns",
    "MIN_DEVICE_BATCH": "devices", "DeviceRunner": "devices",
    "DiskCache": "compile_cache",
    "FolderLock": "lock", "FolderBusy": "lock",
    "SweepInterrupted": "stops", "SweepOutputError": "stops", "SweepPartError": "stops",
}
_MODULES = ("loop", "devices", "compile_cache", "folder", "parts", "merge", "manifest", "lock",
            "stops", "columns")

__all__ = sorted(_PUBLIC)


def __getattr__(name):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(f"{__name__}.{_PUBLIC[name]}"), name)
        globals()[name] = value
        return value
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_PUBLIC, *_MODULES})
