"""One writer per results folder: `FolderLock` (host side).

A results folder has one writer at a time (`fcntl.flock`, which the kernel releases
whenever the holding process exits, however it exits: a lock never outlives its process,
so there are no stale locks to detect). A whole sweep holds the folder exclusively; each
share of a split run (``--shard``, ``jax.distributed``) holds the folder shared and its own
role exclusively, so that two processes never fly the same share.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import shlex
import socket
import sys
from pathlib import Path
from typing import Any

from qbjax.errors import ConfigError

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
