"""The rollout's random numbers: counter-based streams of each scenario's key.

Every random number a rollout draws is a pure function of the scenario's key and a
counter (control period, stream, slot): not of the batch it flies in, the device, nor where
a block of the time loop starts. The sensor noise is ``jax.random.normal(fold_in(key, k),
(12,))`` bit for bit (`sensor_noise`); the `Rough` terms draw from streams that never meet
its counters (`rough_noise`, `rotor_gains`), so turning them on leaves the sensor noise
unchanged. The Threefry hash is written out (`_threefry2x32`) so that XLA fuses it into the
surrounding elementwise code.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core import plant
from qbjax.core.scenario import Rough
from qbjax.errors import ConfigError

NOISE_RNGS = ("threefry",)
"""Generators of the sensor noise (`qbjax.core.rollout.SimConfig.noise_rng`)."""


def _threefry2x32(k1, k2, x1, x2):
    """The Threefry-2x32 hash (20 rounds), unrolled; bit-identical to `jax.random`'s.

    JAX lowers its own threefry on the CPU as a rolled loop; inside the rollout's scan that
    loop costs a dozen small kernels per control period. Written out, XLA fuses it into the
    surrounding elementwise code.
    """
    rotations = ((13, 15, 26, 6), (17, 29, 16, 24))
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x1 = x1 + ks[0]
    x2 = x2 + ks[1]
    for i in range(5):
        for r in rotations[i % 2]:
            x1 = x1 + x2
            x2 = (x2 << np.uint32(r)) | (x2 >> np.uint32(32 - r))
            x2 = x1 ^ x2
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x1, x2


def _bits_to_normal(bits: jnp.ndarray, dtype) -> jnp.ndarray:
    """Standard normal from uniform 32-bit words, exactly as `jax.random.normal` does it."""
    dtype = jnp.dtype(dtype)
    nbits = 8 * dtype.itemsize
    nmant = jnp.finfo(dtype).nmant
    uint = jnp.uint32 if nbits == 32 else jnp.uint64
    if nbits == 64:
        bits = bits.astype(uint) << np.uint64(32) | bits.astype(uint)
    one = np.array(1.0, dtype).view(uint)
    floats = jax.lax.bitcast_convert_type((bits >> uint(nbits - nmant)) | one, dtype) - 1.0
    lo = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype), dtype=dtype)
    u = jnp.maximum(lo, floats * (np.array(1.0, dtype) - lo) + lo)
    return np.array(np.sqrt(2.0), dtype) * jax.lax.erf_inv(u)


def sensor_noise(key: jnp.ndarray, k: jnp.ndarray, rng: str, dtype) -> jnp.ndarray:
    """Standard-normal sensor noise (12, ...) of control period k for each rollout's key.

    A rollout's noise depends only on its own key and k: not on the batch it is flown in,
    nor on where a time block starts.

    Args:
        key: (2, ...) uint32 key data of each rollout (the `Scenario.key`, batch last).
        k: control-period index (int32 scalar).
        rng: "threefry": the values of ``jax.random.normal(jax.random.fold_in(key, k),
            (12,))``.
        dtype: float dtype of the result.
    """
    k0, k1 = key[0], key[1]
    shape = k0.shape
    ku = jnp.broadcast_to(k.astype(jnp.uint32), shape)
    zero = jnp.zeros(shape, jnp.uint32)
    if rng == "threefry":
        # fold_in(key, k), computed once per rollout and period: fused into its consumer,
        # it was re-hashed for each of the 12 normals (two hashes per normal instead of one).
        f1, f2 = plant.computed_once(*_threefry2x32(k0, k1, zero, ku))
        j = jnp.arange(plant.N_RIGID, dtype=jnp.uint32).reshape((-1,) + (1,) * len(shape))
        b1, b2 = _threefry2x32(f1[None], f2[None], jnp.zeros_like(j), j)
        bits = b1 ^ b2
    else:
        raise ConfigError(f"noise_rng: unknown {rng!r}")
    return _bits_to_normal(bits, dtype)


ROUGH_SLOTS: dict[str, tuple[int, ...]] = {
    "force": (0, 1, 2), "torque": (3, 4, 5), "rotor": (6, 7, 8, 9),
}
"""Which normals of `rough_noise` drive each OU term of `qbjax.core.scenario.Rough`: a term's
draws do not depend on which other terms exist."""
_ROUGH_STREAM = 1  # first counter word of the OU noise's per-period fold (sensors: 0)
_GAIN_STREAM = 2  # first counter word of the per-rotor gain errors


def _hashed_normals(key: jnp.ndarray, stream: int, k: jnp.ndarray, slots, dtype):
    """Standard normals (len(slots), ...) from the words of hash(hash(key, (stream, k)), j).

    Slot s is word s % 2 of the hash with counter (0, s // 2); only the hashes the slots
    need are computed. The sensor noise uses counters (0, k) and one word per hash
    (`sensor_noise`), so a stream >= 1 never meets its counters: these draws are
    independent of the sensor noise, and turning them on leaves it unchanged.
    """
    k0, k1 = key[0], key[1]
    shape = k0.shape
    ku = jnp.broadcast_to(jnp.asarray(k).astype(jnp.uint32), shape)
    f1, f2 = _threefry2x32(k0, k1, jnp.full(shape, stream, jnp.uint32), ku)
    pairs = sorted({s // 2 for s in slots})
    j = jnp.asarray(pairs, jnp.uint32).reshape((-1,) + (1,) * len(shape))
    b1, b2 = _threefry2x32(f1[None], f2[None], jnp.zeros_like(j), j)
    words = [(b1, b2)[s % 2][pairs.index(s // 2)] for s in slots]
    return _bits_to_normal(jnp.stack(words), dtype)


def rough_noise(key: jnp.ndarray, k: jnp.ndarray, slots, dtype) -> jnp.ndarray:
    """Standard normals (len(slots), ...) driving the OU terms at control period k.

    Args:
        key: (2, ...) uint32 key data of each rollout (`Scenario.key`, batch last).
        k: control-period index.
        slots: which normals (see `ROUGH_SLOTS`).
        dtype: float dtype of the result.
    """
    return _hashed_normals(key, _ROUGH_STREAM, k, tuple(slots), dtype)


def rotor_gains(rough: Rough, key: jnp.ndarray, dtype) -> jnp.ndarray:
    """(4, ...) per-rotor thrust gains ``max(1 + rotor_gain_std n_i, 0)`` of each rollout.

    n_i are standard normals of the rollout's own stream (its key), fixed for the flight.

    Args:
        rough: the (batch-last) terms; `rough.rotor_gain_std` must be present.
        key: (2, ...) uint32 key data (batch last).
        dtype: float dtype.
    """
    n = _hashed_normals(key, _GAIN_STREAM, jnp.zeros((), jnp.uint32), (0, 1, 2, 3), dtype)
    return jnp.maximum(1.0 + rough.rotor_gain_std * n, 0.0)
