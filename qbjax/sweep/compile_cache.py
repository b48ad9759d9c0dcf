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

Finding an entry by its StableHLO text means tracing and lowering the program first, seconds
per controller. A caller that can name everything a program depends on passes that as
`fingerprint(...)` (the ``fast`` key of `compiled_entry`): the qbjax sources, the static
settings and argument shapes it names, the source of any other code it traces (a user's
controller), the versions, platform, CPU, ``XLA_FLAGS`` and JAX's configuration. A second
index (``<fingerprint>.idx``: the StableHLO key and the argument and result trees) then
finds the executable without lowering. Whatever the fingerprint misses (a changed source, a
setting, an unreadable index entry) costs a lowering and the StableHLO lookup, never a wrong
program: the index only names entries a lowering of the same fingerprint found or wrote.

Like JAX's own persistent cache, the folder is trusted: an entry is loaded as executable
code, so it must not be writable by anyone you would not let run code on your machine.

`on_device` moves a compiled single-device program to another device without compiling it
again: the executable's code does not depend on which CPU device runs it, only its device
assignment does. (JAX's own persistent cache keys CPU programs by device, so every device
of a split CPU would compile its own copy.)
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import pickle
import platform
import sys
import sysconfig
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
_INDEX_FORMAT = b"qbjax-compile-index-1"
_INDEX_SUFFIX = ".idx"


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


def _digest_files(paths, root: Path | None = None) -> str:
    h = hashlib.sha256()
    for path in paths:
        h.update(str(path.relative_to(root) if root else path).encode() + b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


@functools.cache
def qbjax_sources() -> str:
    """SHA-256 of every file of the qbjax package (sources and data), read once a process."""
    root = Path(__file__).resolve().parent.parent
    files = sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts
                   and p.suffix not in (".pyc", ".pyo"))
    return _digest_files(files, root)


def _installed_roots() -> tuple[str, ...]:
    paths = sysconfig.get_paths()
    return tuple(str(Path(paths[k]).resolve()) for k in ("stdlib", "platstdlib", "purelib",
                                                          "platlib") if k in paths)


def user_sources(module: str | None = None) -> str | None:
    """SHA-256 of the code outside qbjax that a program may trace: every loaded module of
    the package of `module` (a user's controller, installed or not), and every other
    module loaded from outside the Python installation's own folders (whatever of theirs
    it imports).

    None where that code cannot be read (a module without a source file, such as one
    defined in ``__main__`` or a notebook): then no fingerprint can vouch for the program.
    """
    top = None
    if module is not None:
        mod = sys.modules.get(module)
        if module == "__main__" or mod is None or not str(
                getattr(mod, "__file__", None) or "").endswith(".py"):
            return None
        top = module.partition(".")[0]
    installed = _installed_roots()
    ours = str(Path(__file__).resolve().parent.parent)
    files = set()
    for name, mod in list(sys.modules.items()):
        f = getattr(mod, "__file__", None)
        if name == "__main__" or not f or not f.endswith(".py"):
            continue
        path = Path(f).resolve()
        mine = top is not None and (name == top or name.startswith(top + "."))
        if not mine and str(path).startswith(installed + (ours + os.sep,)):
            continue
        files.add(path)
    try:
        return _digest_files(sorted(files))
    except OSError:
        return None


def _environment() -> list[str]:
    """What every compiled program depends on besides its own code and settings."""
    import numpy

    dev = jax.devices()[0]
    return [jax.__version__, jax.lib.__version__, numpy.__version__, sys.version,
            dev.platform, dev.client.platform_version, dev.device_kind, _host_fingerprint(),
            os.environ.get("XLA_FLAGS", ""),
            repr(sorted((k, repr(v)) for k, v in jax.config.values.items()))]


def signature(*args) -> str:
    """The tree, shapes and dtypes of `args` (what a program's inputs are, not their values)."""
    leaves, tree = jax.tree.flatten(args)
    return f"{tree}|" + ";".join(f"{np.shape(x)}:{getattr(x, 'dtype', type(x).__name__)}"
                                 for x in leaves)


def fingerprint(*parts, user: str | bool = False) -> str | None:
    """The `fast` key of a program from the `parts` it depends on (strings, or objects
    whose repr says all of them: static settings, `signature` of its arguments), with the
    qbjax sources and the environment. `user`: also the code outside qbjax it traces
    (`user_sources(user)`; True: of no particular module); None where that is unreadable.
    """
    h = hashlib.sha256(_INDEX_FORMAT)
    extra = []
    if user is not False:
        src = user_sources(None if user is True else user)
        if src is None:
            return None
        extra.append(src)
    for part in (*_environment(), qbjax_sources(), *extra, *map(str, parts)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


class DiskCache:
    """Compiled executables in a folder, one file per program (see the module docstring).

    Attributes:
        folder: the cache folder, or None when caching is off (or the folder is unusable).
        hits, misses, writes: counts since this object was made (a sweep reports them).
        lowered: programs lowered to look them up or compile them (the others were found by
            their fingerprint, `compiled_entry`'s ``fast``).
    """

    def __init__(self, folder: str | os.PathLike | None):
        self.folder = None if folder is None else Path(folder).expanduser()
        self.hits = self.misses = self.writes = self.lowered = 0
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
                "hits": self.hits, "misses": self.misses, "writes": self.writes,
                "lowered": self.lowered}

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
        return self._compile(lowered, device)[0]

    def _compile(self, lowered, device=None):
        """(executable, serialized or None, StableHLO key or None) of `lowered`."""
        device = device or jax.devices()[0]
        if self.folder is None or _jax_cache_on():
            compiled = lowered.compile()
            return compiled, _payload(compiled), None
        key = self.key(lowered)
        path = self.folder / (key + _SUFFIX)
        if path.is_file():
            try:
                payload = path.read_bytes()
                compiled = _load(payload, lowered.in_tree, lowered.out_tree, device)
            except Exception as exc:  # noqa: BLE001 - any unreadable entry is a miss
                warnings.warn(f"compile cache {path}: unreadable entry ({type(exc).__name__}: "
                              f"{exc}); compiling anew", RuntimeWarning, stacklevel=4)
                path.unlink(missing_ok=True)
            else:
                with self._lock:
                    self.hits += 1
                return compiled, payload, key
        with self._lock:
            self.misses += 1
        compiled = lowered.compile()
        payload = _payload(compiled)
        if payload is None:
            return compiled, None, None
        try:
            atomic.write_bytes(payload, path)
            with self._lock:
                self.writes += 1
        except OSError as exc:
            warnings.warn(f"compile cache {self.folder}: could not write ({exc}); going on "
                          "without it", RuntimeWarning, stacklevel=4)
            return compiled, payload, None
        return compiled, payload, key

    def find(self, fast: str, device=None):
        """(executable, serialized, (in_tree, out_tree)) of the program indexed under the
        fingerprint `fast`, loaded without lowering it; None where there is none (or it
        cannot be read: then the caller lowers, and `index` writes the entry again)."""
        if self.folder is None or _jax_cache_on():
            return None
        path = self.folder / (fast + _INDEX_SUFFIX)
        if not path.is_file():
            return None
        device = device or jax.devices()[0]
        try:
            entry = pickle.loads(path.read_bytes())
            if entry.get("format") != _INDEX_FORMAT.decode():
                raise ValueError(f"format {entry.get('format')!r}")
            trees = entry["in_tree"], entry["out_tree"]
            payload = (self.folder / (entry["key"] + _SUFFIX)).read_bytes()
            compiled = _load(payload, *trees, device)
        except FileNotFoundError:  # the executable was removed: the index entry is stale
            path.unlink(missing_ok=True)
            return None
        except Exception as exc:  # noqa: BLE001 - any unreadable entry is a miss
            warnings.warn(f"compile cache {path}: unreadable entry ({type(exc).__name__}: "
                          f"{exc}); lowering the program to find it", RuntimeWarning,
                          stacklevel=3)
            path.unlink(missing_ok=True)
            return None
        with self._lock:
            self.hits += 1
        return compiled, payload, trees

    def index(self, fast: str, key: str, trees) -> None:
        """Index the entry `key` (its argument and result `trees`) under the fingerprint
        `fast` (nothing where it cannot be written: the next run lowers again)."""
        try:
            data = pickle.dumps({"format": _INDEX_FORMAT.decode(), "key": key,
                                 "in_tree": trees[0], "out_tree": trees[1]})
            atomic.write_bytes(data, self.folder / (fast + _INDEX_SUFFIX))
        except Exception:  # noqa: BLE001 - an index entry only saves a lowering
            pass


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


def on_device(payload: bytes | None, trees, device):
    """The compiled single-device program with the serialized executable `payload`
    (as `compiled_entry` returns it) and the argument and result `trees` (``(in_tree,
    out_tree)``, as a `jax.stages.Lowered` has them), loaded to run on `device`.

    None where the executable cannot be moved (the caller then compiles for `device`).
    """
    if payload is None:
        return None
    try:
        return _load(payload, *trees, device)
    except Exception:  # noqa: BLE001 - moving is an optimisation; compiling always works
        return None



_MEMORY: dict = {}
"""Compiled executables of this process: key -> (executable, serialized or None,
(in_tree, out_tree))."""
_MEMORY_MAX = 64


def forget() -> None:
    """Drop this process's compiled programs (as a fresh process would start)."""
    _MEMORY.clear()


def compiled_entry(key, lower, disk: DiskCache | None = None, device=None,
                   fast: str | None = None):
    """(executable, serialized executable or None, (in_tree, out_tree)) of `lower()`,
    compiled once per `key` in this process; with `disk`, loaded from or kept in that cache
    across processes.

    Args:
        key: hashable; everything the program depends on (the caller's choice: a cheap
            key that avoids lowering when the program is already in memory).
        lower: ``() -> jax.stages.Lowered``, a single-device program.
        disk: the on-disk cache, or None (memory only).
        device: the device the program runs on (default: the first).
        fast: the program's `fingerprint` (None: none): with `disk`, the program is
            looked up by it first, and loaded without calling `lower` where found.
    """
    entry = _MEMORY.get(key)
    if entry is None:
        disk = disk or DiskCache(None)
        entry = disk.find(fast, device) if fast and disk.folder is not None else None
        if entry is None:
            lowered = lower()
            with disk._lock:
                disk.lowered += 1
            compiled, payload, hlo_key = disk._compile(lowered, device)
            trees = lowered.in_tree, lowered.out_tree
            if fast and hlo_key is not None:
                disk.index(fast, hlo_key, trees)
            entry = compiled, payload, trees
        if len(_MEMORY) >= _MEMORY_MAX:
            _MEMORY.clear()
        _MEMORY[key] = entry
    return entry


def compiled(key, lower, disk: DiskCache | None = None, device=None,
             fast: str | None = None):
    """The executable of `compiled_entry` (a sweep rerun in a notebook compiles nothing)."""
    return compiled_entry(key, lower, disk, device, fast)[0]


def on_device_entry(key, source_key, device) -> bool:
    """Keep under `key` the program of `source_key` moved onto `device` (`on_device`);
    False where it cannot be moved (then compile for `device` under `key`)."""
    if key in _MEMORY:
        return True
    source = _MEMORY.get(source_key)  # None: dropped meanwhile by another thread's compile
    if source is None:
        return False
    _, payload, trees = source
    moved = on_device(payload, trees, device)
    if moved is None:
        return False
    _MEMORY[key] = moved, payload, trees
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
