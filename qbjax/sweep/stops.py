"""How a sweep stops: a signal between two parts, a folder it cannot write, a damaged part.

SIGINT and SIGTERM (a SLURM job's time limit) stop a sweep between parts (`Signals`,
`SweepInterrupted`); a failed write (a full disk) is a `SweepOutputError` naming the folder;
a part found damaged at the merge is a `SweepPartError`. Every part is written atomically,
so whichever way a sweep stops, nothing half-done is left and a rerun resumes it.
"""

from __future__ import annotations

import contextlib
import errno
import signal
import sys
import threading
from pathlib import Path
from typing import Any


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


class Signals:
    """SIGINT and SIGTERM (a SLURM job's time limit) as `SweepInterrupted`.

    Between `hold` and `release` (one part: fly, write) a first signal is held until the
    part is written, so that a sweep stops between parts; a second one, or one outside,
    raises at once. A part is written atomically either way, so nothing half-done is left.
    """

    def __init__(self):
        self.pending: int | None = None
        self.defer = False
        self.old: dict[int, Any] = {}

    def __enter__(self) -> Signals:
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
def output_errors(folder: Path):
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
