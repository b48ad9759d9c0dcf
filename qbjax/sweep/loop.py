"""The sweep's run loop: `run` flies a study's chunks with every controller, then merges.

Rollout indices 0..n-1 are cut into chunks of `execution.chunk` rows. For each chunk the
scenarios are sampled once (`qbjax.study.sampling`: they depend only on the seed and the rollout
index) and flown by each controller under one compiled program per controller
(`qbjax.sweep.devices.DeviceRunner`, over the local devices). Each (chunk, controller) is
written atomically as its own checksummed part (`qbjax.sweep.folder`); a rerun of the same
study skips the parts that exist, so an interrupted sweep resumes with no lost or
duplicated rows. Once every part is there, `qbjax.sweep.merge` writes the tables and the
manifest. Everything the loop writes, it writes into the folder `qbjax.sweep.folder`
describes, under the folder's lock (`qbjax.sweep.lock`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from qbjax import atomic
from qbjax.core.rollout import SimConfig
from qbjax.errors import ConfigError
from qbjax.study import (
    SCENARIO_KEYS,
    Study,
    load_gains,
    load_study,
    parse_study,
    study_hashes,
    study_to_dict,
)
from qbjax.study.sampling import factor_table
from qbjax.sweep import compile_cache
from qbjax.sweep import folder as F
from qbjax.sweep import parts as P
from qbjax.sweep.columns import envelope_frame, metric_table, trace_table
from qbjax.sweep.compile_cache import DiskCache
from qbjax.sweep.compile_cache import compiled as compiled_program
from qbjax.sweep.devices import DeviceRunner, compiled_batch, padded, process_share
from qbjax.sweep.lock import FolderLock
from qbjax.sweep.manifest import peak_rss_mib
from qbjax.sweep.merge import merge
from qbjax.sweep.stops import Signals, SweepInterrupted, output_errors

# --- Building blocks ---------------------------------------------------------------------


def sim_config(study: Study, record_every: int = 0) -> SimConfig:
    """The rollout's static config for a study (`qbjax.study.Study.sim_config`)."""
    return study.sim_config(record_every)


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
    idx = np.zeros(batch, np.int32)
    # The whole resolved study but what the program takes as input (the seed) or does not
    # see (the number of rollouts, the output folder): a rerun loads it without lowering.
    settled = {k: v for k, v in r.items() if k not in ("seed", "rollouts", "output")}
    fast = compile_cache.fingerprint(
        "sampler", json.dumps(settled, sort_keys=True, default=repr), batch, study.sim.dtype,
        compile_cache.signature(seed, idx), user=True)
    compiled = compiled_program(key, lambda: jax.jit(sample).lower(seed, idx), disk, fast=fast)
    return lambda idx: compiled(seed, idx)


def _recorded_rows(record, crash_time, keep: int, ndev: int, per: int, lo: int, rows: int,
                   rec_n: int):
    """(rollout indices, record, crash times) of the recorded rollouts among a chunk's
    rows: each device returns the whole record of the first `keep` rollouts of its slice
    of `per` (`qbjax.sweep.devices.with_envelope`)."""
    pos = (np.arange(ndev)[:, None] * per + np.arange(keep)[None, :]).reshape(-1)
    sel = np.flatnonzero((pos < rows) & (lo + pos < rec_n))
    return (lo + pos[sel], jax.tree.map(lambda r: np.asarray(r)[sel], record),
            np.asarray(crash_time)[pos[sel]])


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


def run(config, *, out: str | os.PathLike | None = None, n: int | None = None,
          chunk: int | None = None, force: bool = False, progress: bool = False,
          shard: tuple[int, int] | None = None, devices: int | None = None,
          check_registry: bool = True, stop_after: int | None = None,
          set: Mapping[str, Any] | Sequence[str] | None = None,
          compile_cache: str | os.PathLike | bool | None = None) -> F.SweepResult | None:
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
            (`qbjax.sweep.compile_cache.default_folder`: ``$QBJAX_COMPILE_CACHE`` or
            ``~/.cache/qbjax/jax``); False: no cache.

    Returns:
        The `SweepResult`, or None when this process's shard is done but others are not.

    Raises:
        ConfigError: a bad study or argument, or a folder holding another study.
        qbjax.sweep.FolderBusy: another process writes the folder (a ConfigError).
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
    pi, pc, distributed = process_share(shard)
    if force and pc > 1:
        raise ConfigError("--force: not with --shard or jax.distributed (the processes share "
                          "the folder, and one must not clear it under the others); remove "
                          "the folder first, or choose another --out")
    all_devs = jax.local_devices()
    if devices is not None and not 1 <= devices <= len(all_devs):
        raise ConfigError(f"--devices: 1..{len(all_devs)} local devices, got {devices}")
    devs = all_devs[:devices] if devices else all_devs
    F.check_folder(folder, hashes["scenario"], force)  # refuse a foreign folder untouched
    cfg = sim_config(study)  # may still refuse the settings
    rcfg = None
    if study.record.rollouts or study.record.envelope:
        rcfg = sim_config(study, record_every=int(round(study.record.every
                                                        / study.sim.dt_control)))
    # Nothing is written before this point: a bad config leaves the disk untouched.
    role = "all" if pc == 1 else f"{'process' if distributed else 'shard'}-{pi}-of-{pc}"
    with Signals() as signals, output_errors(folder), \
            FolderLock(folder, role, shared=pc > 1):
        return _sweep_locked(study, folder, gains, gains_src, hashes, force, progress,
                             (pi, pc, distributed, role), devs, cfg, rcfg, stop_after,
                             signals, t_start, compile_cache)


def _sweep_locked(study, folder, gains, gains_src, hashes, force, progress, proc, devs,
                  cfg, rcfg, stop_after, signals, t_start,
                  compile_cache=None) -> F.SweepResult | None:
    """The sweep, with the folder locked for this process's role (see `sweep`)."""
    pi, pc, distributed, role = proc
    labels = [c.label for c in study.controllers]
    state = F.check_folder(folder, hashes["scenario"], force)  # again, now under the lock
    if state is None and force and folder.exists():
        F.clear(folder)
    chunk_rows = int(state["chunk"]) if state else min(study.execution.chunk, study.rollouts)
    n_chunks = -(-study.rollouts // chunk_rows)
    lay = F.Layout(folder)
    lay.parts.mkdir(parents=True, exist_ok=True)
    if pc == 1:  # half-written files of a killed run (the lock: nobody else writes now)
        atomic.remove_stale(folder)
    if state is None:
        F.write_state(folder, hashes, chunk_rows, study.rollouts, labels)
    F.write_study(folder, study, gains, gains_src)
    rec_n = study.record.rollouts
    traces_name = F.traces_part_name(rec_n, study.record.every) if rec_n else None
    env_name = F.envelope_part_name(study.record.every) if study.record.envelope else None
    meta = P.PartMeta(study.rollouts, chunk_rows, hashes["scenario"],
                      F.package_version(), traces_name)

    # The work of this process: (chunk, controller) parts, then recorded trajectories. A
    # part already there is checked (checksum, format, version) and flown again if bad.
    reflown: list[str] = []

    def todo(path: Path, expect: dict) -> bool:
        if not path.is_file():
            return True
        try:
            P.read_part(path, expect)
            return False
        except P.PartError as exc:
            rel = path.relative_to(folder)
            print(f"qbjax sweep: {folder}: {rel}: {exc}; not merged, flying it again",
                  file=sys.stderr)
            path.unlink(missing_ok=True)
            reflown.append(str(rel))
            return True

    def unit_todo(lab: str, c: int) -> bool:
        need = todo(lay.part(lab, c), meta.chunk(lab, c))
        if env_name:  # both checked: a damaged part is removed either way
            need = todo(lay.envelope_part(lab, env_name, c),
                        meta.envelope(lab, c, env_name)) or need
        return need

    mine = [c for c in range(n_chunks) if c % pc == pi]
    units = [(c, lab) for c in mine for lab in labels if unit_todo(lab, c)]
    traces_todo = [lab for lab in labels if rec_n and pi == 0
                   and todo(lay.traces_part(lab, traces_name), meta.traces(lab))]
    # A controller whose recorded rollouts all lie in chunks this run flies records them in
    # the chunks' own program; the others (a resumed run, another record setting) fly them
    # in a program of their own.
    rec_chunks = range(-(-rec_n // chunk_rows)) if rec_n else range(0)
    unit_set = set(units)
    folded = [lab for lab in traces_todo if all((c, lab) in unit_set for c in rec_chunks)]
    traces_sep = [lab for lab in traces_todo if lab not in folded]
    skipped = len(mine) * len(labels) - len(units)

    from jax.sharding import Mesh

    mesh = Mesh(np.array(devs), ("batch",))
    ndev = len(devs)
    batch = compiled_batch(chunk_rows, study.execution.chunk, ndev)
    if compile_cache is None or compile_cache is True:
        disk = DiskCache.default()
    else:
        disk = DiskCache(compile_cache or None)
    nominal = study.nominal().astype(study.sim.dtype)
    by_name = {c.label: c.name for c in study.controllers}
    runners: dict[str, DeviceRunner] = {}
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
    rb = padded(rec_n, ndev) if traces_sep else 0
    per = batch // ndev
    keep = {lab: min(rec_n, per) for lab in folded}  # whole records kept per device slice
    pieces: dict[str, list] = {lab: [] for lab in folded}
    # Every program this run compiles (the scenario samplers and each controller's rollout),
    # with a bar of its own: a cold compile of a five-controller study takes minutes.
    n_programs = (bool(units) + len(dict.fromkeys(lab for _, lab in units)) + len(traces_sep)
                  + bool(traces_sep and (not units or rb > batch)))
    try:
        with _compile_bar(n_programs, progress, study.name) as cbar:
            if units:
                sampler = _sampler(study, batch, disk)
                cbar.update(1)
            compile_jobs = []
            for lab in dict.fromkeys(lab for _, lab in units):
                if env_name or lab in keep:  # the recording program, its record cut down
                    runners[lab] = DeviceRunner(rcfg, by_name[lab], gains[lab], nominal, mesh,
                                                disk, keep=keep.get(lab, 0))
                else:
                    runners[lab] = DeviceRunner(cfg, by_name[lab], gains[lab], nominal, mesh,
                                                disk)
                compile_jobs.append((runners[lab], lambda c=units[0][0]: sampler(
                    np.arange(c * chunk_rows, c * chunk_rows + batch, dtype=np.int32))[0]))
            rec_runners: dict[str, DeviceRunner] = {}
            if traces_sep:
                rec_idx = np.arange(rb, dtype=np.int32)
                if sampler is None or rb > batch:
                    rec_scen = _sampler(study, rb, disk)(rec_idx)[0]
                    cbar.update(1)
                else:  # the first rows of the chunk sampler's batch: no other sampler
                    rec_scen = jax.tree.map(lambda v: v[:rb],
                                            sampler(np.arange(batch, dtype=np.int32))[0])
                for lab in traces_sep:
                    rec_runners[lab] = DeviceRunner(rcfg, by_name[lab], gains[lab], nominal, mesh,
                                               disk)
                    compile_jobs.append((rec_runners[lab], lambda: rec_scen))
            # Largest programs first (the gains' size tells the AFTC from the simple laws), so
            # that no long compilation starts last.
            compile_jobs.sort(
                key=lambda job: -sum(np.size(x) for x in jax.tree.leaves(job[0].gains[0])))
            _compile_all([lambda job=job: job[0].compile(job[1]()) for job in compile_jobs],
                         cbar)
        bar = tqdm(total=len(units) + len(traces_sep), disable=not progress, unit="chunk",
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
            env, rec = out.pop("envelope", None), out.pop("record", None)
            df = pd.DataFrame({"controller": np.full(rows, lab, dtype=object),
                               "rollout": ridx.astype(np.int64), **factors,
                               **metric_table(out, rows)})
            if env_name:  # first: the chunk's part, written last, marks the unit done
                P.write_part(envelope_frame(lab, env[:rows], ridx, out["crash_time"][:rows],
                                            study.record.every),
                             lay.envelope_part(lab, env_name, c),
                             meta.envelope(lab, c, env_name))
            P.write_part(df, lay.part(lab, c), meta.chunk(lab, c))
            if lab in pieces and c in rec_chunks:
                pieces[lab].append(_recorded_rows(rec, out["crash_time"], keep[lab], ndev,
                                                  per, c * chunk_rows, rows, rec_n))
                if len(pieces[lab]) == len(rec_chunks):  # all recorded rollouts flown
                    got = pieces.pop(lab)
                    idx_r = np.concatenate([g[0] for g in got])
                    rec_r = jax.tree.map(lambda *a: np.concatenate(a), *[g[1] for g in got])
                    ct_r = np.concatenate([g[2] for g in got])
                    P.write_part(trace_table(lab, rec_r, idx_r, ct_r),
                                 lay.traces_part(lab, traces_name), meta.traces(lab))
                    run_rec["traces_run"] += 1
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
        for lab in traces_sep:
            signals.hold()
            t0 = time.perf_counter()
            out = rec_runners[lab](rec_scen)
            P.write_part(trace_table(lab, out["record"], rec_idx[:rec_n], out["crash_time"]),
                         lay.traces_part(lab, traces_name), meta.traces(lab))
            run_rec["traces_s"] += time.perf_counter() - t0
            run_rec["traces_run"] += 1
            written += 1
            bar.update(1)
            signals.release()
    except KeyboardInterrupt as exc:
        run_rec["stopped"] = getattr(exc, "name", "KeyboardInterrupt")
        if isinstance(exc, SweepInterrupted):
            exc.written = written
            exc.remaining = len(units) + len(traces_sep) - written
        raise
    finally:
        if bar is not None:
            bar.close()
        run_rec["wall_s"] = time.perf_counter() - t_start
        run_rec["peak_rss_mib"] = peak_rss_mib()
        if run_rec["units_run"] or run_rec["traces_run"] or reflown:
            try:
                F.append_run(folder, role, run_rec)
            except OSError as exc:  # e.g. the full disk that stopped the sweep
                print(f"qbjax sweep: {folder}: the record of this run is lost ({exc})",
                      file=sys.stderr)

    merged = (study, folder, labels, chunk_rows, n_chunks, hashes, gains_src, meta)
    if distributed:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("qbjax-sweep-parts")
        result = None
        if pi == 0:
            with signals.merging(), FolderLock(folder, "merge"):
                result = merge(*merged)
        multihost_utils.sync_global_devices("qbjax-sweep-merged")
        return result if pi == 0 else F.SweepResult.load(folder)
    if not F.complete(folder, labels, n_chunks, traces_name, env_name):
        return None
    # Shards finishing together both merge, one after the other (the same tables).
    with signals.merging(), FolderLock(folder, "merge"):
        return merge(*merged)


