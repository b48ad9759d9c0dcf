"""The fitted world parameters: which scenario leaf each sets, their bounds and priors.

Every fitted parameter is positive and bounded, ``theta = lo * (hi / lo) ** sigmoid(u)``;
the optimiser works on u. Parameters act on the study's sampled scenarios in one of two
ways:

- ``value``: every rollout flies theta (a noise sigma, a turbulence intensity or time
  constant): the leaf is set to theta.
- ``std``: each rollout draws N(0, theta^2) (a sensor bias, a steady wind): the calibration
  samples its scenarios from the study with that factor drawn N(0, 1) and multiplies the
  leaf by theta (the reparametrisation trick). A study with the factor N(0, theta^2) draws
  theta times the same standard normal from the same stream, so the preset study flies the
  very scenarios the calibration saw.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.calibrate.flight_tests import AXES
from qbjax.core.scenario import Scenario
from qbjax.errors import ConfigError
from qbjax.study import CHANNELS

KINDS = ("value", "std")


# --- Which scenario leaf a config key sets -------------------------------------------------


def _leaf_table() -> dict[str, tuple[tuple[str, ...], int | None]]:
    """Study-config key -> (attribute path in `Scenario`, index on the last axis or None)."""
    t: dict[str, tuple[tuple[str, ...], int | None]] = {}
    for j, c in enumerate(CHANNELS):
        t[f"noise.{c}.sigma"] = (("noise", "sigma"), j)
        t[f"noise.{c}.bias"] = (("noise", "bias"), j)
    for j, ax in enumerate(AXES):
        t[f"disturbance.wind_{ax}"] = (("disturbance", "wind_mean"), j)
        t[f"disturbance.gust_{ax}"] = (("disturbance", "gust_amp"), j)
    for f in ("gyro_mean", "gyro_amp", "gyro_freq", "gust_freq"):
        t[f"disturbance.{f}"] = (("disturbance", f), None)
    # The disturbances of a real indoor flight (`qbjax.core.scenario.Rough`); a study flies a
    # term only when its intensity is given and not 0, so the calibration's own study
    # gives every fitted intensity its starting value.
    for j, ax in enumerate(AXES):
        t[f"disturbance.turb_force_sigma_{ax}"] = (("rough", "force", "sigma"), j)
    for j, ax in enumerate(("theta", "phi", "psi")):
        t[f"disturbance.turb_torque_sigma_{ax}"] = (("rough", "torque", "sigma"), j)
    t["disturbance.turb_force_tau"] = (("rough", "force", "tau"), None)
    t["disturbance.turb_torque_tau"] = (("rough", "torque", "tau"), None)
    t["disturbance.rotor_noise_sigma"] = (("rough", "rotor", "sigma"), None)
    t["disturbance.rotor_noise_tau"] = (("rough", "rotor", "tau"), None)
    t["disturbance.rotor_gain_std"] = (("rough", "rotor_gain_std"), None)
    return t


LEAVES: dict[str, tuple[tuple[str, ...], int | None]] = _leaf_table()
"""The config keys a calibration parameter may set, and the `Scenario` leaf of each.
Disturbance models add their own entries with `register_leaf`."""


def register_leaf(key: str, path: Sequence[str], index: int | None = None) -> None:
    """Declare that study-config `key` sets the Scenario leaf at `path` (and `index`)."""
    LEAVES[key] = (tuple(path), index)


def _get(obj, path):
    for p in path:
        obj = getattr(obj, p, None)
        if obj is None:
            raise ConfigError(f"the scenarios have no {'.'.join(path)}: the study does not "
                              "fly the term this parameter sets (give it a non-zero value)")
    return obj


def _set(obj, path, value):
    if not path:
        return value
    child = getattr(obj, path[0])
    return dataclasses.replace(obj, **{path[0]: _set(child, path[1:], value)})


def _apply(sc: Scenario, key: str, kind: str, theta) -> Scenario:
    """The batch `sc` (batch axis first) with `key`'s leaf set to theta (``value``) or
    multiplied by it (``std``, on a batch sampled with that factor ~ N(0, 1))."""
    path, idx = LEAVES[key]
    leaf = _get(sc, path)
    theta = jnp.asarray(theta, leaf.dtype)
    if idx is None:
        new = jnp.full_like(leaf, theta) if kind == "value" else leaf * theta
    else:
        new = (leaf.at[..., idx].set(theta) if kind == "value"
               else leaf.at[..., idx].multiply(theta))
    return _set(sc, path, new)


# --- Parameters ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CalibParam:
    """One fitted parameter.

    Attributes:
        name: its name in the history and the report.
        keys: the study-config keys it sets (several keys share one value, e.g. the x and y
            channels of one sensor).
        kind: "value" or "std" (module docstring).
        init: starting value.
        lo, hi: bounds, 0 < lo < init < hi.
        prior_median: median of a weak log-normal prior (None: no prior).
        prior_log_sd: its standard deviation in log.
        unit: unit of the value (for the report).
    """

    name: str
    keys: tuple[str, ...]
    kind: str
    init: float
    lo: float
    hi: float
    prior_median: float | None = None
    prior_log_sd: float = 1.0
    unit: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"{self.name}.kind: must be one of {KINDS}, got {self.kind!r}")
        if not self.keys:
            raise ConfigError(f"{self.name}.keys: needs at least one study key")
        for k in self.keys:
            if k not in LEAVES:
                raise ConfigError(f"{self.name}.keys: {k!r} is no calibratable study key; "
                                  f"known: {', '.join(sorted(LEAVES))}")
        if not (0.0 < self.lo < self.init < self.hi and math.isfinite(self.hi)):
            raise ConfigError(f"{self.name}: need 0 < lo < init < hi (finite), got lo="
                              f"{self.lo}, init={self.init}, hi={self.hi}")
        if self.prior_median is not None and not self.prior_median > 0:
            raise ConfigError(f"{self.name}.prior.median: must be > 0")
        if not self.prior_log_sd > 0:
            raise ConfigError(f"{self.name}.prior.log_sd: must be > 0")


@dataclasses.dataclass(frozen=True)
class Space:
    """The bounded parametrisation of a tuple of `CalibParam` (hashable)."""

    params: tuple[CalibParam, ...]

    def __post_init__(self):
        names = [p.name for p in self.params]
        keys = [k for p in self.params for k in p.keys]
        if len(set(names)) != len(names):
            raise ConfigError(f"params: repeated names {names}")
        if len(set(keys)) != len(keys):
            raise ConfigError("params: a study key is set by two parameters")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def _logs(self, dtype):
        lo = jnp.asarray([math.log(p.lo) for p in self.params], dtype)
        hi = jnp.asarray([math.log(p.hi) for p in self.params], dtype)
        return lo, hi

    def values(self, u: jax.Array) -> jax.Array:
        """(P,) parameter values of the unconstrained point u (differentiable)."""
        lo, hi = self._logs(u.dtype)
        # Rounding of exp(log(hi)) may land an ulp outside: the clip keeps the promise.
        return jnp.clip(jnp.exp(lo + (hi - lo) * jax.nn.sigmoid(u)), jnp.exp(lo), jnp.exp(hi))

    def u_of(self, values: Sequence[float]) -> np.ndarray:
        """The unconstrained point of `values` (each strictly inside its bounds)."""
        out = []
        for p, v in zip(self.params, values, strict=True):
            f = (math.log(v) - math.log(p.lo)) / (math.log(p.hi) - math.log(p.lo))
            f = min(max(f, 1e-6), 1.0 - 1e-6)
            out.append(math.log(f) - math.log1p(-f))
        return np.asarray(out, np.float32)

    def init(self) -> np.ndarray:
        return self.u_of([p.init for p in self.params])

    def apply(self, values: jax.Array, sc: Scenario) -> Scenario:
        """The scenarios with every parameter's leaves set (or scaled) by its value."""
        for i, p in enumerate(self.params):
            for k in p.keys:
                sc = _apply(sc, k, p.kind, values[i])
        return sc

    def prior(self, values: jax.Array) -> jax.Array:
        terms = [((jnp.log(values[i]) - math.log(p.prior_median)) / p.prior_log_sd) ** 2
                 for i, p in enumerate(self.params) if p.prior_median is not None]
        return sum(terms) if terms else jnp.zeros((), values.dtype)
