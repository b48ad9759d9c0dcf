"""The gain space: a bounded, positive parametrisation of a controller's gains.

Gains are parametrised in an unconstrained space `z` (`GainSpace`): every tuned entry is
``g = lo * (hi / lo) ** sigmoid(z + z0)``, positive and inside ``[lo, hi]`` for every `z`,
with ``z = 0`` at the hand-chosen default. Entries whose default is not positive (e.g. a
``delta <= 0`` that selects sign switching) and integer leaves are held fixed.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core.controllers import get_controller
from qbjax.errors import ConfigError


@dataclasses.dataclass(frozen=True, eq=False)
class GainSpace:
    """Bounded, positive parametrisation of a controller's gains pytree.

    Attributes:
        default: the hand-chosen gains (the point ``z = 0``).
        lo: lower bounds, same tree as `default` (NumPy float64 leaves).
        hi: upper bounds, same tree.
        free: boolean masks, same tree: which entries are tuned.
        z0: offsets so that ``z = 0`` maps to `default`.
    """

    default: Any
    lo: Any
    hi: Any
    free: Any
    z0: Any

    def zeros(self, dtype=jnp.float32) -> Any:
        """The unconstrained point of the defaults (a tree of zeros)."""
        return jax.tree.map(lambda d: jnp.zeros(np.shape(d), dtype), self.default)

    def gains(self, z: Any) -> Any:
        """Gains of the unconstrained point `z` (differentiable, jit-safe)."""

        def one(zi, d, lo, hi, free, z0):
            if not np.any(free):  # fixed leaf (integers included): the default, as it is
                return jnp.asarray(d)
            dtype = zi.dtype
            llo, lhi = np.log(lo), np.log(hi)
            u = jax.nn.sigmoid(zi + jnp.asarray(z0, dtype))
            g = jnp.exp(jnp.asarray(llo, dtype) + jnp.asarray(lhi - llo, dtype) * u)
            # Rounding of exp(log(hi)) may land one ulp outside: clip keeps the promise.
            g = jnp.clip(g, jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))
            return jnp.where(free, g, jnp.asarray(d, dtype))

        return jax.tree.map(one, z, self.default, self.lo, self.hi, self.free, self.z0)

    def z_of(self, gains: Any, dtype=jnp.float32) -> Any:
        """The unconstrained point of `gains` (entries clipped just inside the bounds)."""

        def one(g, lo, hi, free, z0):
            g = np.asarray(g, np.float64)
            llo, lhi = np.log(lo), np.log(hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                u = (np.log(np.clip(g, lo, hi)) - llo) / np.where(free, lhi - llo, 1.0)
            u = np.clip(u, 1e-6, 1.0 - 1e-6)
            z = np.log(u) - np.log1p(-u) - z0
            return jnp.asarray(np.where(free, z, 0.0), dtype)

        return jax.tree.map(one, gains, self.lo, self.hi, self.free, self.z0)

    def n_free(self) -> int:
        return int(sum(np.sum(f) for f in jax.tree.leaves(self.free)))

    def flatten(self, z: Any) -> np.ndarray:
        """The free entries of `z` as one vector (for the gradient-free baseline)."""
        return np.concatenate([np.asarray(zi).ravel()[np.asarray(f).ravel()]
                               for zi, f in zip(jax.tree.leaves(z), jax.tree.leaves(self.free),
                                                strict=True)])

    def unflatten(self, v: np.ndarray, dtype=jnp.float32) -> Any:
        """Inverse of `flatten` (fixed entries are zero)."""
        leaves, treedef = jax.tree.flatten(self.free)
        out, i = [], 0
        for f in leaves:
            f = np.asarray(f)
            z = np.zeros(f.size)
            k = int(f.sum())
            z[f.ravel()] = v[i:i + k]
            i += k
            out.append(jnp.asarray(z.reshape(f.shape), dtype))
        return jax.tree.unflatten(treedef, out)


DEFAULT_RATIO = 10.0
"""Default bounds ``[d / ratio, d * ratio]`` around every tuned default d."""

NOT_TUNED: dict[str, tuple[str, ...]] = {
    # The fault detector's thresholds act through discrete events (a flag raised after a
    # persistence count): their gradient is zero almost everywhere, so they stay as designed.
    "aftc": ("fdd", "k_max"),
    "aftc_oracle": ("fdd", "k_max"),
    # The weight of the desired angles' derivatives chooses the law (1: as derived, 0: left
    # out), it is not a loop gain: a tuned 0.3 or 4 would mean no law of the design.
    "flc_att": ("att_ff",),
}
"""Gain fields held fixed by default, per controller (`make_space` ``fields`` overrides)."""


def _path_name(path) -> str:
    parts = []
    for p in path:
        for attr in ("name", "key", "idx"):
            if hasattr(p, attr):
                parts.append(str(getattr(p, attr)))
                break
    return ".".join(parts)


def gain_names(gains) -> list[str]:
    """Dotted names of the leaves of a gains pytree (``"lam"``, ``"reconf.ks"``, ...)."""
    return [_path_name(p) for p, _ in jax.tree_util.tree_flatten_with_path(gains)[0]]


def make_space(controller: str, default: Any = None, ratio: float = DEFAULT_RATIO,
               fields: Mapping[str, Mapping[str, Any]] | None = None) -> GainSpace:
    """The tuning space of `controller`'s gains around `default`.

    Args:
        controller: registered controller name.
        default: the gains at ``z = 0``; the controller's own defaults if None.
        ratio: default bounds ``[d / ratio, d * ratio]`` for every positive entry d.
        fields: overrides per gains field, by dotted name (a nested gains tree's
            ``"reconf.ks"``, or ``"reconf"`` for its whole subtree; the longest matching
            name wins): ``{"ratio": r}``, ``{"lo": x, "hi": y}`` (scalars or per-entry
            lists, absolute units), or ``{"fixed": true}``. `NOT_TUNED` adds its fields as
            fixed unless they are named here.

    Raises:
        ConfigError: unknown field, bounds not strictly around the default, ratio <= 1.
    """
    ctrl = get_controller(controller)
    default = ctrl.default_gains() if default is None else default
    fields = {k: dict(v) for k, v in (fields or {}).items()}
    for name in NOT_TUNED.get(controller, ()):
        fields.setdefault(name, {"fixed": True})
    flat, treedef = jax.tree_util.tree_flatten_with_path(default)
    names = [_path_name(p) for p, _ in flat]
    prefixes = {".".join(n.split(".")[:i]) for n in names for i in range(1, n.count(".") + 2)}
    for name in fields:
        if name not in prefixes:
            raise ConfigError(f"bounds.fields: {controller} has no gain {name!r}; "
                              f"known: {', '.join(names)}")
    if not ratio > 1.0:
        raise ConfigError(f"bounds.ratio: must be > 1, got {ratio}")
    lo_l, hi_l, free_l, z0_l, d_l = [], [], [], [], []
    for name, (_, leaf) in zip(names, flat, strict=True):
        d = np.asarray(leaf)
        match = [k for k in fields if name == k or name.startswith(k + ".")]
        spec = fields[max(match, key=len)] if match else {}
        unknown = set(spec) - {"ratio", "lo", "hi", "fixed"}
        if unknown:
            raise ConfigError(f"bounds.fields.{name}: unknown keys {sorted(unknown)}")
        d64 = d.astype(np.float64)
        if not np.issubdtype(d.dtype, np.floating) or spec.get("fixed", False):
            free = np.zeros(d.shape, bool)
        else:
            free = d64 > 0.0
        r = float(spec.get("ratio", ratio))
        if not r > 1.0:
            raise ConfigError(f"bounds.fields.{name}.ratio: must be > 1, got {r}")
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = np.broadcast_to(np.asarray(spec.get("lo", d64 / r), np.float64), d.shape).copy()
            hi = np.broadcast_to(np.asarray(spec.get("hi", d64 * r), np.float64), d.shape).copy()
        if np.any(free & ~((0.0 < lo) & (lo < d64) & (d64 < hi))):
            raise ConfigError(f"bounds.fields.{name}: need 0 < lo < default < hi, got "
                              f"lo={lo.tolist()} default={d64.tolist()} hi={hi.tolist()}")
        lo = np.where(free, lo, 1.0)
        hi = np.where(free, hi, 2.0)
        dd = np.where(free, d64, 1.5)
        u0 = (np.log(dd) - np.log(lo)) / (np.log(hi) - np.log(lo))
        lo_l.append(lo)
        hi_l.append(hi)
        free_l.append(free)
        d_l.append(d)
        z0_l.append(np.where(free, np.log(u0) - np.log1p(-u0), 0.0))
    mk = functools.partial(jax.tree_util.tree_unflatten, treedef)
    return GainSpace(default=mk(d_l), lo=mk(lo_l), hi=mk(hi_l), free=mk(free_l), z0=mk(z0_l))
