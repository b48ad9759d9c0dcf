"""Splitting a sweep over devices and processes: the one device splitter of the host side.

`DeviceRunner` flies one controller's batch over the local devices (each device its slice,
with the single-device program compiled once and loaded onto the others); `compiled_batch`
sizes the compiled batch; `process_share` says which chunks this process flies when several
split a sweep (``--shard`` or ``jax.distributed``).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.errors import ConfigError
from qbjax.sweep import compile_cache
from qbjax.sweep.compile_cache import DiskCache

MIN_DEVICE_BATCH = 2
"""Fewest rollouts a device flies per call. XLA compiles a batch of one differently (with
a sensor delay, its metrics differed in the last bits from the same rollout in a larger
batch); from two on, a rollout's numbers do not depend on the batch it is flown in."""


def padded(rows: int, ndev: int) -> int:
    """Compiled batch for `rows` rollouts over `ndev` devices (a multiple of ndev)."""
    return max(-(-rows // ndev), MIN_DEVICE_BATCH) * ndev


def compiled_batch(rows: int, chunk: int, ndev: int) -> int:
    """Compiled batch of chunks of `rows` rollouts (`chunk`: the study's full chunk).

    A study smaller than one chunk flies a power of two per device (at most the full
    chunk's share), so that studies of other sizes reuse the same compiled programs (a
    rerun with another ``--n`` loads them from the compile cache); the padding rows are
    flown and dropped.
    """
    need = padded(rows, ndev)
    if rows >= chunk:
        return need
    per = 1 << (need // ndev - 1).bit_length()
    return max(min(per, padded(chunk, ndev) // ndev) * ndev, need)


def process_share(shard: tuple[int, int] | None) -> tuple[int, int, bool]:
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


def with_envelope(fn, keep: int):
    """A recording rollout `fn` whose record is cut down inside the same program.

    Every rollout keeps the norm of its position error at the recorded samples
    (``out["envelope"]``, batch x samples, what error envelopes are drawn from); only the
    first `keep` rollouts of the batch keep the whole record (``out["record"]``, absent when
    `keep` is 0). Outputs the program no longer returns are not kept by XLA either.
    """
    import jax.numpy as jnp

    def run(gains, nominal, scenarios):
        out = dict(fn(gains, nominal, scenarios))
        rec = out.pop("record")
        pos = rec["state"][..., jnp.array([0, 2, 4])]
        out["envelope"] = jnp.sqrt(jnp.sum((rec["ref"] - pos) ** 2, axis=-1))
        if keep:
            out["record"] = jax.tree.map(lambda r: r[:keep], rec)
        return out

    return jax.jit(run)


def _controller_module(name: str) -> str | bool:
    """The module a controller of another package comes from (False: a built-in one, all
    of whose code lies in qbjax), for `compile_cache.fingerprint`'s `user`."""
    from qbjax.core.controllers import ENTRY_POINT_GROUP, REGISTRY

    if name in REGISTRY:
        return False
    if ":" in name:
        return name.partition(":")[0]
    from importlib import metadata

    eps = {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return eps[name].module if name in eps else True


class DeviceRunner:
    """One controller's rollout over the local devices: each device flies its slice.

    The chunk is laid out over the device mesh along its batch axis (`NamedSharding`), and
    every device runs the *single-device* program on its shard, all dispatched before any
    is awaited, so the devices fly in parallel. A program partitioned over several devices
    (GSPMD or `shard_map`) is optimised differently by XLA (e.g. a division turned into a
    multiplication by a reciprocal in one place and not the other), which moves the last
    bits of some metrics; the single-device program keeps every number independent of the
    device count. It is compiled once, for the first device (or loaded from the on-disk
    cache), and the same executable is loaded onto the others (`on_device`).

    With `keep` (a recording `cfg`), the program is `with_envelope` of the rollout: the
    error envelope of every rollout, the whole record of the first `keep` of each device's
    slice.
    """

    def __init__(self, cfg: SimConfig, name: str, gains, nominal, mesh,
                 disk: DiskCache | None = None, keep: int | None = None):
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        self.cfg, self.name, self.mesh, self.disk, self.keep = cfg, name, mesh, disk, keep
        fn = make_rollout(cfg, name, split=False)  # this runner splits the batch itself
        self.fn = fn if keep is None else with_envelope(fn, keep)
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
            return ("rollout", self.cfg, self.name, self.keep, b, self.devices[i].id,
                    jax.tree.structure(self.gains[i]),
                    str(jax.tree.map(lambda x: x.dtype, shards[i])))

        def lower(i):
            return self.fn.lower(self.gains[i], self.nominal[i], shards[i])

        # Everything the program depends on, so that a warm run loads it without lowering:
        # the rollout's static config (its repr holds every field, a CSV path's spline
        # coefficients included), the controller and the code outside qbjax it may trace,
        # the record kept, and the arguments' tree, shapes and dtypes.
        fast = compile_cache.fingerprint(
            "rollout", repr(self.cfg), self.name, self.keep,
            compile_cache.signature(self.gains[0], self.nominal[0], shards[0]),
            user=_controller_module(self.name))
        first = compile_cache.compiled(key(0), lambda: lower(0), self.disk, self.devices[0],
                                       fast=fast)
        self.compiled = [first]
        for i in range(1, len(self.devices)):
            compile_cache.on_device_entry(key(i), key(0), self.devices[i])
            self.compiled.append(compile_cache.compiled(key(i), lambda i=i: lower(i)))
        self.compile_s = time.perf_counter() - t0
