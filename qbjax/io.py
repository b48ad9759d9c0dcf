"""Writing results (host side): atomic Parquet, CSV, JSON and YAML, and run provenance.

Every file is written to a temporary name in its destination folder and renamed into
place (`os.replace` is atomic on POSIX), so a reader, or a sweep resumed after a kill, sees
either the whole file or none of it.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd
import yaml


def _atomic(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_parquet(df: pd.DataFrame, path: str | os.PathLike) -> Path:
    """`df` as Parquet (pyarrow, no index), atomically."""
    return _atomic(path, lambda p: df.to_parquet(p, index=False, engine="pyarrow"))


def write_csv(df: pd.DataFrame, path: str | os.PathLike) -> Path:
    """`df` as CSV (no index, full float precision), atomically."""
    return _atomic(path, lambda p: df.to_csv(p, index=False, float_format="%.10g"))


def write_json(data: Any, path: str | os.PathLike) -> Path:
    """`data` as indented JSON, atomically (non-finite floats as null)."""
    def clean(x):
        if isinstance(x, float) and not (x == x and abs(x) != float("inf")):
            return None
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        return x

    text = json.dumps(clean(data), indent=2, default=str) + "\n"
    return _atomic(path, lambda p: p.write_text(text))


def write_yaml(data: Any, path: str | os.PathLike) -> Path:
    """Plain `data` as YAML (keys in order), atomically."""
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    return _atomic(path, lambda p: p.write_text(text))


def read_parquet(path: str | os.PathLike) -> pd.DataFrame:
    return pd.read_parquet(path, engine="pyarrow")


def package_versions() -> dict[str, str]:
    """Versions of Python and the packages a result depends on."""
    out = {"python": platform.python_version()}
    for name in ("qbjax", "jax", "jaxlib", "numpy", "pandas", "pyarrow", "pyyaml"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def git_commit(folder: str | os.PathLike | None = None) -> dict[str, Any]:
    """The qbjax checkout's commit and whether its tracked files differ from it."""
    folder = Path(folder) if folder else Path(__file__).resolve().parent.parent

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


def peak_rss_mib() -> float:
    """Peak resident memory of this process [MiB] (Linux reports KiB, macOS bytes)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0
