"""The one cache of compiled programs: in this process, on disk, and shared by every device.

`compiled(key, lower)` is the entry point every host package uses (the sweep's samplers and
rollouts; `cached_jit` for any other jitted function, e.g. tuning's steps): a program is
lowered and compiled once per key in a process, and, with a `DiskCache`, loaded from disk
in the next process instead of compiled.

A sweep compiles one program per controller (and one more per controller when it records
trajectories); on a 2-core CPU that is most of a small study's wall time. `DiskCache` keeps
each compiled executable in the user's cache folder, so that a rerun, a resumed sweep or
another study with the same settings (another seed, another number of rollouts) loads it
instead of compiling:

    cache = DiskCache.default()            # ~/.cache/qbjax/jax, or $QBJAX_COMPILE_CACHE
    compiled = cache.compile(jax.jit(f).lower(x))
    step = cached_jit(f, disk=cache)        # a jax.jit that compiles through the cache

An entry is keyed by the program's StableHLO text (shapes, dtypes, every constant baked in),
the JAX and jaxlib versions, the platform, the CPU model and instruction-set flags (XLA
compiles for the host's CPU) and ``XLA_FLAGS``. Entries are written atomically (a killed run
leaves no half-written entry); a corrupt or unreadable entry, or a folder that cannot be
written, costs a warning and a fresh compile, never a failure.

Like JAX's own persistent cache, the folder is trusted: an entry is loaded as executable
code, so it must not be writable by anyone you would not let run code on your machine.

`on_device` moves a compiled single-device program to another device without compiling it
again: the executable's code does not depend on which CPU device runs it, only its device
assignment does. (JAX's own persistent cache keys CPU programs by device, so every device
of a split CPU would compile its own copy.)
"""

from __future__ import annotations

import hashlib
import io
import os
import platform
import threading
import warnings
from pathlib import Path

import jax
import numpy as np

from qbjax import atomic

ENV = "QBJAX_COMPILE_CACHE"
"""Environment variable: the cache folder, or ``off`` (also ``0``, ``no``, ``none``, empty)."""

_OFF = ("", "0", "off", "no", "none", "false")
_FORMAT = b"qbjax-compile-cache-1"
_SUFFIX = ".xla"


def default_folder() -> Path | None:
    """The cache folder a sweep uses unless told otherwise (None: no cache).

    ``$QBJAX_COMPILE_CACHE`` if set (``off`` disables the cache), else
    ``$XDG_CACHE_HOME/qbjax/jax``, else ``~/.cache/qbjax/jax``.
    """
    v = os.environ.get(ENV)
    if v is not None:
        return None if v.strip().lower() in _OFF else Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "qbjax" / "jax"


def _host_fingerprint() -> str:
    """What a CPU executable depends on besides its program: the CPU and its features."""
    cpu = [platform.machine(), platform.processor()]
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags", "Features")):
                cpu.append(line)
                if line.startswith(("flags", "Features")):
                    break
    except OSError:
        pass
    return "\n".join(cpu)


class DiskCache:
    """Compiled executables in a folder, one file per program (see the module docstring).

    Attributes:
        folder: the cache folder, or None when caching is off (or the folder is unusable).
        hits, misses, writes: counts since this object was made (a sweep reports them).
    """

    def __init__(self, folder: str | os.PathLike | None):
        self.folder = None if folder is None else Path(folder).expanduser()
        self.hits = self.misses = self.writes = 0
        self._lock = threading.Lock()
        if self.folder is not None:
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
                probe = self.folder / f".probe-{os.getpid()}-{threading.get_ident()}"
                probe.write_bytes(b"")
                probe.unlink()
            except OSError as exc:
                warnings.warn(f"compile cache {self.folder}: not usable ({exc}); compiling "
                              "without it", RuntimeWarning, stacklevel=2)
                self.folder = None

    @classmethod
    def default(cls) -> DiskCache:
        """The cache in `default_folder()`."""
        return cls(default_folder())

    def stats(self) -> dict:
        return {"folder": None if self.folder is None else str(self.folder),
                "hits": self.hits, "misses": self.misses, "writes": self.writes}

    def key(self, lowered) -> str:
        """The entry name of a lowered program."""
        dev = jax.devices()[0]
        h = hashlib.sha256(_FORMAT)
        for part in (jax.__version__, jax.lib.__version__, dev.platform,
                     dev.client.platform_version, dev.device_kind, _host_fingerprint(),
                     os.environ.get("XLA_FLAGS", ""), str(lowered.in_tree),
                     str(lowered.out_tree), lowered.as_text()):
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()

    def compile(self, lowered, device=None):
        """`lowered.compile()`, or the executable this cache holds for it.

        Args:
            lowered: a single-device program (`jax.stages.Lowered`).
            device: the device `lowered` runs on (default: the first device).
        """
        return self.compile_payload(lowered, device)[0]

    def compile_payload(self, lowered, device=None):
        """`compile`, and the executable's serialized form for `on_device` (or None)."""
        device = device or jax.devices()[0]
        if self.folder is None or _jax_cache_on():
            compiled = lowered.compile()
            return compiled, _payload(compiled)
        key = self.key(lowered)
        path = self.folder / (key + _SUFFIX)
        if path.is_file():
            try:
                payload = path.read_bytes()
                compiled = _load(payload, lowered.in_tree, lowered.out_tree, device)
            except Exception as exc:  # noqa: BLE001 - any unreadable entry is a miss
                warnings.warn(f"compile cache {path}: unreadable entry ({type(exc).__name__}: "
                              f"{exc}); compiling anew", RuntimeWarning, stacklevel=3)
                path.unlink(missing_ok=True)
            else:
                with self._lock:
                    self.hits += 1
                return compiled, payload
        with self._lock:
            self.misses += 1
        compiled = lowered.compile()
        payload = _payload(compiled)
        if payload is None:
            return compiled, None
        try:
            atomic.write_bytes(payload, path)
            with self._lock:
                self.writes += 1
        except OSError as exc:
            warnings.warn(f"compile cache {self.folder}: could not write ({exc}); going on "
                          "without it", RuntimeWarning, stacklevel=3)
        return compiled, payload


def _jax_cache_on() -> bool:
    """Whether JAX's own persistent cache is on (``JAX_COMPILATION_CACHE_DIR``).

    Its executables come back deserialized, and (jaxlib 0.10) serializing a deserialized
    CPU executable again loses its code; so with JAX's cache on, it does the caching alone.
    """
    return bool(jax.config.jax_compilation_cache_dir) and bool(
        jax.config.jax_enable_compilation_cache)


def _payload(compiled) -> bytes | None:
    """The serialized form of a freshly compiled executable (None: not serializable)."""
    if _jax_cache_on():
        return None
    try:
        return _serialize(compiled)
    except Exception:  # noqa: BLE001 - an executable JAX cannot serialize is not kept
        return None


def _serialize(compiled) -> bytes:
    from jax.experimental.serialize_executable import serialize

    payload, _, _ = serialize(compiled)
    return payload


def _load(payload: bytes, in_tree, out_tree, device):
    """A serialized single-device executable, loaded onto `device`."""
    from jax._src import compiler
    from jax._src.lib import xla_client as xc
    from jax.experimental.serialize_executable import _JaxPjrtUnpickler

    class Unpickler(_JaxPjrtUnpickler):
        # Every device the executable names is `device` (it is a single-device program).
        def persistent_load(self, pid):
            if pid[0] == "device":
                return device
            if pid[0] == "exec":
                opts = compiler.get_compile_options(
                    num_replicas=1, num_partitions=1, device_assignment=np.array([[device]]))
                return self.backend.deserialize_executable(
                    pid[1], xc.DeviceList((device,)), opts)
            return super().persistent_load(pid)

    unloaded, args_flat, no_kwargs = Unpickler(io.BytesIO(payload), device.client,
                                               [device]).load()
    return jax.stages.Compiled(unloaded.load(), [], in_tree.unflatten(args_flat), out_tree,
                               no_kwargs=no_kwargs)


def on_device(payload: bytes | None, lowered, device):
    """The compiled single-device program `lowered` with the serialized executable
    `payload` (`DiskCache.compile_payload`), loaded to run on `device`.

    None where the executable cannot be moved (the caller then compiles for `device`).
    """
    if payload is None:
        return None
    try:
        return _load(payload, lowered.in_tree, lowered.out_tree, device)
    except Exception:  # noqa: BLE001 - moving is an optimisation; compiling always works
        return None



_MEMORY: dict = {}
"""Compiled executables of this process: key -> (executable, serialized or None, lowered)."""
_MEMORY_MAX = 64


def forget() -> None:
    """Drop this process's compiled programs (as a fresh process would start)."""
    _MEMORY.clear()


def compiled_entry(key, lower, disk: DiskCache | None = None, device=None):
    """(executable, serialized executable or None, lowered) of `lower()`, compiled once per
    `key` in this process; with `disk`, loaded from or kept in that cache across processes.

    Args:
        key: hashable; everything the program depends on (the caller's choice: a cheap
            key that avoids lowering when the program is already in memory).
        lower: ``() -> jax.stages.Lowered``, a single-device program.
        disk: the on-disk cache, or None (memory only).
        device: the device the program runs on (default: the first).
    """
    entry = _MEMORY.get(key)
    if entry is None:
        lowered = lower()
        entry = (*(disk or DiskCache(None)).compile_payload(lowered, device), lowered)
        if len(_MEMORY) >= _MEMORY_MAX:
            _MEMORY.clear()
        _MEMORY[key] = entry
    return entry


def compiled(key, lower, disk: DiskCache | None = None, device=None):
    """The executable of `compiled_entry` (a sweep rerun in a notebook compiles nothing)."""
    return compiled_entry(key, lower, disk, device)[0]


def on_device_entry(key, source_key, device) -> bool:
    """Keep under `key` the program of `source_key` moved onto `device` (`on_device`);
    False where it cannot be moved (then compile for `device` under `key`)."""
    if key in _MEMORY:
        return True
    source = _MEMORY.get(source_key)  # None: dropped meanwhile by another thread's compile
    if source is None:
        return False
    _, payload, lowered = source
    moved = on_device(payload, lowered, device)
    if moved is None:
        return False
    _MEMORY[key] = moved, payload, lowered
    return True


def cached_jit(fn, disk: DiskCache | None = None, name: str | None = None):
    """`jax.jit(fn)` compiled through this cache: once per argument shapes in a process,
    and from `disk` across processes.

    Every argument is an array pytree (no static arguments). The memory key is `name`
    (default: the function's qualified name and id) with the arguments' tree, shapes and
    dtypes; the disk key is the program itself.
    """
    jitted = jax.jit(fn)
    tag = name or f"{getattr(fn, '__qualname__', fn)!s}@{id(fn)}"

    def call(*args):
        leaves, tree = jax.tree.flatten(args)
        sig = tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves)
        return compiled(("cached_jit", tag, str(tree), sig),
                        lambda: jitted.lower(*args), disk)(*args)

    return call
