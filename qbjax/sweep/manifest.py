"""A results folder's ``manifest.json``: what was flown, by which code, where, how fast.

`build` assembles a sweep's manifest at its merge; `provenance` is the part every result
of qbjax can carry (tuning and calibration write it too): the command, the time, the
versions of qbjax and its dependencies, the checkout's commit and the host.

Keys of a sweep's manifest::

    study, format                     the study's name; the folder layout's version
    config_hash, scenario_hash        the study's hashes (`qbjax.study.study_hashes`)
    seed, rollouts_per_controller
    controllers                       label, name, gains file (or "defaults"), gains_sha256
    command, source, created          how it was run, the study file, when (UTC)
    versions, commit, host            `provenance`; host adds the CPU model
    devices                           platform, kind, local count, processes
    execution                         chunk rows, chunks, the roles that flew them
    runs                              every run's record (parts/run-<role>.json)
    throughput                        rollouts/s and drone-steps/s flying (no compilation)
    merge_s, peak_rss_mib
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import resource
import subprocess
import sys
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from qbjax.sweep.folder import FORMAT, Layout


def package_versions() -> dict[str, str]:
    """Versions of Python and the packages a result depends on."""
    out = {"python": platform.python_version()}
    for name in ("qbjax", "jax", "jaxlib", "numpy", "pandas", "pyarrow", "pyyaml"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def dependency_versions() -> dict[str, str]:
    """Versions of every runtime dependency qbjax declares (and of those not yet listed)."""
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


def git_commit(folder: str | os.PathLike | None = None) -> dict[str, Any]:
    """The qbjax checkout's commit and whether its tracked files differ from it."""
    folder = Path(folder) if folder else Path(__file__).resolve().parents[2]

    def git(*args):
        return subprocess.run(["git", *args], cwd=folder, capture_output=True, text=True,
                              timeout=10)

    try:
        sha = git("rev-parse", "HEAD")
        if sha.returncode:
            return {"sha": None, "dirty": None}
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return {"sha": sha.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"sha": None, "dirty": None}


def host_info() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "python_executable": sys.executable,
    }


def cpu_model() -> str | None:
    """The CPU's model name (Linux /proc/cpuinfo, else what the platform reports)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def peak_rss_mib() -> float:
    """Peak resident memory of this process [MiB] (Linux reports KiB, macOS bytes)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


def command_line() -> list[str]:
    """The ``qbjax`` command that ran this process, else how this process was started."""
    cli = sys.modules.get("qbjax.cli.main")
    if cli is not None and getattr(cli, "INVOCATION", None):
        return list(cli.INVOCATION)
    return [os.path.basename(sys.argv[0]) if sys.argv else "", *sys.argv[1:]]


def provenance() -> dict[str, Any]:
    """What any result records of how it was made: command, time, versions, commit, host."""
    return {"command": command_line(), "created": datetime.now(UTC).isoformat(),
            "versions": {**package_versions(), **dependency_versions()},
            "commit": git_commit(), "host": {**host_info(), "cpu_model": cpu_model()}}


def gains_provenance(study, spec, source: str, folder: Path) -> dict[str, Any]:
    """A controller's manifest entry: its gains file relative to the study file (or
    "defaults") and the SHA-256 of the gains' values (independent of the file's layout)."""
    from qbjax.study import gains_to_data, load_gains

    rel = "defaults"
    if source != "default_gains()":
        base = Path(study.source).resolve().parent if study.source else Path.cwd()
        rel = os.path.relpath(Path(source).resolve(), base)
    values = gains_to_data(load_gains(spec.name, Layout(folder).gains(spec.label)))
    digest = hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()
    return {"label": spec.label, "name": spec.name, "gains": rel, "gains_sha256": digest}


def build(study, folder: Path, hashes: dict, gains_src: dict, chunk_rows: int,
          n_chunks: int, runs: list[dict], merge_s: float) -> dict[str, Any]:
    """A finished sweep's manifest (the keys in the module docstring)."""
    import jax

    rates: dict[Any, list] = {}
    for r in runs:
        a = rates.setdefault(r.get("role", r["process"]), [0, 0.0])
        a[0] += r["rollouts_flown"]
        a[1] += r["fly_s"]
    rps = sum(n / s for n, s in rates.values() if s > 0)
    n_phys = int(round(study.sim.duration * study.sim.physics_rate))
    devs = jax.local_devices()
    prov = provenance()
    return {
        "study": study.name,
        "format": FORMAT,
        "config_hash": hashes["config"],
        "scenario_hash": hashes["scenario"],
        "seed": study.seed,
        "rollouts_per_controller": study.rollouts,
        "controllers": [gains_provenance(study, c, gains_src[c.label], folder)
                        for c in study.controllers],
        "command": prov["command"],
        "source": study.source,
        "created": prov["created"],
        "versions": prov["versions"],
        "commit": prov["commit"],
        "host": prov["host"],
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
        "merge_s": merge_s,
        "peak_rss_mib": peak_rss_mib(),
    }
