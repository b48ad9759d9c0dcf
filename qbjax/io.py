"""Writing results (host side): atomic Parquet, CSV, JSON and YAML, checksummed parts,
results-folder locks, and run provenance.

Every file is written to a temporary name in its destination folder and renamed into
place (`os.replace` is atomic on POSIX), so a reader, or a sweep resumed after a kill, sees
either the whole file or none of it. A full disk or an unwritable folder raises the
`OSError` of the failed write, and the temporary file is removed.

A sweep's parts (`write_part`) carry their own checksum and provenance in the Parquet
schema metadata, so that a part truncated or damaged on disk, or written by another qbjax
version or part format, is recognised (`read_part` raises `PartError`) rather than merged.

`FolderLock` gives a results folder one writer at a time (`fcntl.flock`, which the kernel
releases whenever the holding process exits, however it exits: a lock never outlives its
process, so there are no stale locks to detect).
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import json
import os
import platform
import resource
import shlex
import socket
import subprocess
import sys
from collections.abc import Callable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from qbjax.errors import ConfigError


def _atomic(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Host and pid: processes on several nodes may write into one shared folder.
    tmp = path.with_name(f".{path.name}.tmp{socket.gethostname()}-{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        # Name the file being written, not its temporary name (or none: pyarrow's errors).
        exc.filename = str(path)
        raise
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


# --- Checksummed parts -------------------------------------------------------------------

PART_FORMAT = 1
"""Layout of a part's ``qbjax`` metadata; a part of another format is flown again."""

_PART_KEY = b"qbjax"


class PartError(Exception):
    """A part that cannot be used: unreadable, truncated, damaged, or of another format."""


def table_digest(table) -> str:
    """SHA-256 of a pyarrow table's column names, types and values (not its metadata)."""
    import pyarrow as pa

    h = hashlib.sha256()
    for name, col in zip(table.column_names, table.columns, strict=True):
        h.update(f"{name}\x00{col.type}\x00{len(col)}\x00".encode())
        t = col.type
        if col.null_count == 0 and (pa.types.is_integer(t) or pa.types.is_floating(t)
                                    or pa.types.is_boolean(t)):
            h.update(np.ascontiguousarray(col.to_numpy(zero_copy_only=False)).tobytes())
        else:  # strings, and anything with nulls
            h.update("\x1f".join(map(repr, col.to_pylist())).encode())
    return h.hexdigest()


def write_part(df: pd.DataFrame, path: str | os.PathLike, meta: Mapping[str, Any]) -> Path:
    """`df` as Parquet with `meta`, its row count and its checksum in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    info = {"format": PART_FORMAT, **meta, "rows": table.num_rows,
            "sha256": table_digest(table)}
    table = table.replace_schema_metadata(
        {**(table.schema.metadata or {}), _PART_KEY: json.dumps(info).encode()})
    return _atomic(path, lambda p: pq.write_table(table, p))


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}"


def read_part(path: str | os.PathLike, expect: Mapping[str, Any]) -> pd.DataFrame:
    """A part written by `write_part`, checked against its checksum and `expect`.

    Raises:
        PartError: saying what is wrong (unreadable or truncated, no qbjax metadata,
            another format or version, a metadata field not as expected, or the checksum).
    """
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001 - any damage reads as some Arrow or OS error
        raise PartError(f"unreadable or truncated ({_one_line(exc)})") from exc
    raw = (table.schema.metadata or {}).get(_PART_KEY)
    if raw is None:
        raise PartError("no qbjax checksum (written by an older qbjax)")
    try:
        info = json.loads(raw)
    except ValueError as exc:
        raise PartError("damaged qbjax metadata") from exc
    if info.get("format") != PART_FORMAT:
        raise PartError(f"part format {info.get('format')!r}, this qbjax writes {PART_FORMAT}")
    if info.get("rows") != table.num_rows:
        raise PartError(f"{table.num_rows} rows, its metadata says {info.get('rows')!r}")
    for key, want in expect.items():
        if info.get(key) != want:
            raise PartError(f"{key} is {info.get(key)!r}, expected {want!r}")
    try:
        digest = table_digest(table)
        df = table.to_pandas()
    except Exception as exc:  # noqa: BLE001
        raise PartError(f"damaged ({_one_line(exc)})") from exc
    if digest != info.get("sha256"):
        raise PartError("checksum mismatch (the file changed after it was written)")
    return df


# --- One writer per results folder -------------------------------------------------------

LOCK_FILE = ".sweep.lock"
LOCK_DIR = ".sweep.lock.d"
_NO_LOCKS = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


class FolderBusy(ConfigError):
    """Another process holds the lock of a results folder this one needs."""


class FolderLock:
    """A results folder's lock, held by one *role* of one process.

    A role is what a process does in the folder: ``all`` (a whole sweep: the folder lock
    exclusively), or one share of a split run, e.g. ``shard-0-of-4`` or ``process-1-of-2``
    (the folder lock shared with the other shares, and the role's own lock exclusively:
    two processes never fly the same share). ``merge`` is taken, blocking, around a merge.
    Each holder writes its pid, host, start time and command into its role file, which the
    message of a refused process quotes.

    On a filesystem without locks (some network mounts), a warning is printed once and the
    sweep goes on unlocked.
    """

    def __init__(self, folder: str | os.PathLike, role: str, *, shared: bool = False):
        self.folder, self.role, self.shared = Path(folder), role, shared
        self._fds: list[int] = []

    def __enter__(self) -> FolderLock:
        import fcntl

        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / LOCK_DIR).mkdir(exist_ok=True)
        try:
            if self.role != "merge":
                self._take(self.folder / LOCK_FILE,
                           fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX, block=False)
            fd = self._take(self.folder / LOCK_DIR / self.role, fcntl.LOCK_EX,
                            block=self.role == "merge")
        except BaseException:
            self.release()
            raise
        if fd is not None:
            info = {"pid": os.getpid(), "host": socket.gethostname(), "role": self.role,
                    "started": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                    "command": shlex.join(sys.argv)}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _take(self, path: Path, how: int, block: bool) -> int | None:
        """Lock `path`; its descriptor, or None where the filesystem has no locks."""
        import fcntl

        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, how if block else how | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FolderBusy(self._busy_message()) from None
        except OSError as exc:
            os.close(fd)
            if exc.errno not in _NO_LOCKS:
                raise
            if not getattr(FolderLock, "_warned", False):
                FolderLock._warned = True
                print(f"qbjax: warning: {self.folder}: this filesystem has no file locks "
                      f"({exc.strerror}); nothing stops a second sweep writing here",
                      file=sys.stderr)
            return None
        self._fds.append(fd)
        return fd

    def release(self) -> None:
        while self._fds:
            os.close(self._fds.pop())  # closing the descriptor releases its flock

    def _busy_message(self) -> str:
        held = holders(self.folder)
        who = "; ".join(
            f"{h.get('role')}: pid {h.get('pid')} on {h.get('host')} since "
            f"{h.get('started')} ({h.get('command')})" for h in held
        ) or "a process that has not yet said who it is"
        return (f"{self.folder}: another sweep is writing this results folder ({who}); "
                "wait for it to finish, or choose another --out. (Locks are released "
                "when their process exits, however it exits: the holder is alive.)")


def holders(folder: str | os.PathLike) -> list[dict[str, Any]]:
    """Who holds the roles of a results folder's lock now (their role files' contents)."""
    import fcntl

    out = []
    d = Path(folder) / LOCK_DIR
    for path in sorted(d.iterdir()) if d.is_dir() else []:
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                continue  # nobody holds it (our shared probe is dropped on close)
            except BlockingIOError:
                pass
            try:
                out.append(json.loads(path.read_text() or "{}") or {"role": path.name})
            except ValueError:
                out.append({"role": path.name})
        finally:
            os.close(fd)
    return out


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
