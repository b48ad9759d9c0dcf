"""The calibration loss: the simulated window statistics against the flight tests'.

The flight tests (`qbjax.calibrate.flight_tests`) give, per controller, axis and window, the
mean and the variance of the flown position. In the constant-reference windows of an axis
(where its reference is held, `qbjax.calibrate.flight_tests.window_class`) the variance
measures how rough the world was: what turbulence, thrust noise and sensor noise leave of a
hover or a straight leg. Calibration finds the world parameters theta (intensities,
correlation times, sensor noise; `qbjax.calibrate.world`) under which the simulator's
distribution of those statistics, over a batch of sampled flights of one controller,
matches the flights:

    L(theta) = w_var  mean_targets ( E_b[log v_b(w, a)] - log v_flight(w, a) )^2
             + w_off  mean_axes    ( log(E_b,w[o_b(w, a)^2] + eps^2)
                                     - log(mean_w o_flight(w, a)^2 + eps^2) )^2
             + w_prior sum_params ((log theta_p - log median_p) / log_sd_p)^2

over the fitted controller's usable constant-reference entries (w, a); b runs over the
batch. ``v_b`` and ``o_b`` are the window's variance and mean offset (mean minus the
reference's mean) *as measured*: the tables were computed from the position the motion
capture logged, i.e. the true position plus the sensor's bias and white noise, so
``v = win_var + sigma_pos^2`` and ``o = win_mean + bias - ref_mean`` (the noise of a sample
is independent of the true position at that sample: the controller responds to it one
control period later). The variance term matches the mean of the log-variance, i.e. the
median of a log-normal spread, which is what the report compares with; the offset term
matches the second moment of the offsets (the flights' offsets are single draws of a
distribution centred near zero, so only their size is a target), with eps = 1 mm against
log 0.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.calibrate.flight_tests import AXES, FAULT_ONSET, FlightTests, constant_windows
from qbjax.calibrate.world import Space
from qbjax.core.reference import WINDOW_NAMES, WINDOWS
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows
from qbjax.core.scenario import Scenario
from qbjax.errors import ConfigError

POS_CHANNELS = (0, 2, 4)  # x, y, z in the 12 rigid-body channels
OFFSET_EPS = 1e-3  # m: offsets below a millimetre are all alike to the offset term


# --- Targets -------------------------------------------------------------------------------


class Targets(NamedTuple):
    """What the flights say, as arrays (host NumPy; static for one fit).

    Attributes:
        var_idx: (T, 2) (window, axis) indices of the variance targets.
        log_var: (T,) log of the flights' variances there [log m^2].
        off_idx: (K, 2) (window, axis) indices of the mean-offset entries.
        off_axis: (K,) axis of each offset entry.
        off_sq: (3,) per axis, the mean of the flights' squared offsets [m^2] (NaN: none).
    """

    var_idx: np.ndarray
    log_var: np.ndarray
    off_idx: np.ndarray
    off_axis: np.ndarray
    off_sq: np.ndarray


def flight_targets(ft: FlightTests, controllers: Sequence[str],
                   tables: Sequence[str] | None = None,
                   until: float = math.inf) -> Targets:
    """The usable constant-reference entries of `controllers` (in `tables`, if given) of
    the windows that start before `until` [s] (a shorter flight fits the windows it flies;
    one that ends inside a window fits the part it flies).

    Several controllers pool their offsets per axis and list their variances side by side;
    the calibration fits one controller (its own rollouts), so pass one.
    """
    vi, lv, oi, oa = [], [], [], []
    off_by_axis: dict[int, list[float]] = {0: [], 1: [], 2: []}
    for c in controllers:
        for a, ax in enumerate(AXES):
            tab = ft.table[ft.mask(controller=c, axis=ax)]
            onset = FAULT_ONSET.get(tab[0]) if len(tab) else None
            for w in constant_windows(ax, fault_onset=onset):
                k = WINDOW_NAMES.index(w)
                if WINDOWS[k][0] >= until:
                    continue
                m = ft.mask(controller=c, axis=ax, window=w)
                if tables is not None:
                    m &= ft.mask(table=tuple(tables))
                if not m.any():
                    continue
                var = ft.get(c, ax, w, "variance")
                if np.isfinite(var):
                    vi.append((k, a))
                    lv.append(math.log(var))
                off = ft.offset(c, ax, w)
                if np.isfinite(off):
                    oi.append((k, a))
                    oa.append(a)
                    off_by_axis[a].append(off * off)
    if not vi:
        raise ConfigError(f"no usable constant-reference entries for {list(controllers)}")
    off_sq = np.array([np.mean(off_by_axis[a]) if off_by_axis[a] else np.nan
                       for a in range(3)])
    return Targets(np.asarray(vi, np.int32).reshape(-1, 2), np.asarray(lv, np.float64),
                   np.asarray(oi, np.int32).reshape(-1, 2), np.asarray(oa, np.int32), off_sq)


def measured_stats(out: Mapping[str, jax.Array], sc: Scenario, ref_mean) -> tuple:
    """Per-rollout window variance and mean offset (B, 6, 3) as the sensors saw them.

    ``var = win_var + sigma_pos^2``, ``off = win_mean + bias_pos - ref_mean`` (module
    docstring).
    """
    sig = sc.noise.sigma[:, POS_CHANNELS]
    bias = sc.noise.bias[:, POS_CHANNELS]
    var = out["win_var"] + (sig * sig)[:, None, :]
    off = out["win_mean"] + bias[:, None, :] - ref_mean[None]
    return var, off


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the loss terms (module docstring)."""

    variance: float = 1.0
    offset: float = 0.25
    prior: float = 0.02

    def __post_init__(self):
        for f in ("variance", "offset", "prior"):
            if not getattr(self, f) >= 0:
                raise ConfigError(f"weights.{f}: must be >= 0, got {getattr(self, f)}")
        if self.variance == 0 and self.offset == 0:
            raise ConfigError("weights: variance and offset cannot both be 0")


def make_loss(cfg: SimConfig, controller: str, space: Space, targets: Targets,
              weights: Weights) -> Callable:
    """``loss(u, gains, nominal, scenarios, log_var, off_sq) -> (L, aux)`` (differentiable
    in u).

    `scenarios` are the calibration's unit-sampled batch (module docstring); `log_var` and
    `off_sq` the flights' values (`Targets`; arguments, so that one compiled loss serves
    any tables of the same layout). `targets` gives the layout: which (window, axis)
    entries, and which axes have offsets. Crashed rollouts are left out of the batch
    averages (a crash freezes the vehicle; its window statistics say nothing about the
    world).
    """
    rollout = make_rollout(cfg, controller)
    ref_np, _ = reference_rows(cfg)
    vi = np.asarray(targets.var_idx)
    oi = np.asarray(targets.off_idx)
    axes_off = np.flatnonzero(np.isfinite(targets.off_sq))

    def loss(u, gains, nominal, scenarios, log_var, off_sq):
        dtype = scenarios.init.dtype
        theta = space.values(u)
        sc = space.apply(theta, scenarios)
        out = rollout(gains, nominal, sc)
        var, off = measured_stats(out, sc, jnp.asarray(np.nan_to_num(ref_np), dtype))
        ok = (~out["crashed"]).astype(dtype)
        n_ok = jnp.maximum(jnp.sum(ok), 1.0)
        # Variance: mean over the batch of log v at each target (median-like).
        v_t = var[:, vi[:, 0], vi[:, 1]]  # (B, T)
        logv = jnp.sum(ok[:, None] * jnp.log(jnp.maximum(v_t, 1e-12)), axis=0) / n_ok
        r_var = logv - log_var.astype(dtype)
        l_var = jnp.mean(r_var * r_var)
        # Offsets: per axis, second moment over the batch and the axis' windows.
        l_off = jnp.zeros((), dtype)
        r_off = jnp.zeros((3,), dtype)
        if len(oi) and len(axes_off):
            o_t = off[:, oi[:, 0], oi[:, 1]]  # (B, K)
            eps2 = OFFSET_EPS**2
            terms = []
            for a in axes_off:
                cols = np.flatnonzero(targets.off_axis == a)
                m2 = jnp.sum(ok[:, None] * o_t[:, cols] ** 2) / (n_ok * len(cols))
                r = jnp.log(m2 + eps2) - jnp.log(off_sq[a].astype(dtype) + eps2)
                terms.append(r * r)
                r_off = r_off.at[a].set(r)
            l_off = sum(terms) / len(terms)
        prior = space.prior(theta)
        total = weights.variance * l_var + weights.offset * l_off + weights.prior * prior
        aux = {"var_loss": l_var, "off_loss": l_off, "prior": prior, "theta": theta,
               "log_ratio": r_var, "off_log_ratio": r_off,
               "crash": 1.0 - n_ok / scenarios.init.shape[0]}
        return total, aux

    return loss


def target_args(targets: Targets, dtype=jnp.float32) -> tuple[jax.Array, jax.Array]:
    """The traced arguments ``(log_var, off_sq)`` of the loss."""
    return (jnp.asarray(targets.log_var, dtype),
            jnp.asarray(np.nan_to_num(targets.off_sq, nan=1.0), dtype))
