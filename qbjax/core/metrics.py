"""The metrics of a rollout, accumulated in the scan carry and finished at the end.

Per control period `accumulate` adds the state at t (before it is advanced) to `Acc`: the
thesis' table windows (per-window sums of the position), the tracking error, tilt, rates,
effort and saturation, and the same after the fault's onset (``pf_*``, recovery). A
crashed vehicle adds nothing more (`qbjax.core.crash`). `finalize` turns the sums into the
per-rollout metrics; `fdd_verdict` scores a controller's FDD record against the true
fault, which only the rollout knows. Everything is pure arithmetic under jit, batch last
(the accumulators carry the batch as their last axis).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax.numpy as jnp

from qbjax.core import plant
from qbjax.core.controllers.fdd import detection_report
from qbjax.core.reference import window_masks

if TYPE_CHECKING:
    from qbjax.core.rollout import SimConfig
    from qbjax.core.scenario import Scenario


class Acc(NamedTuple):
    """Metric accumulators carried through the scan (one rollout)."""

    win_n: jnp.ndarray  # (6,) samples in each window
    win_sum: jnp.ndarray  # (6, 3) sum of (pos - shift)
    win_sq: jnp.ndarray  # (6, 3) sum of (pos - shift)^2
    n: jnp.ndarray  # samples flown before any crash
    err_sq: jnp.ndarray  # sum |e|^2
    err_sq_xyz: jnp.ndarray  # (3,) sum e_i^2
    err_max: jnp.ndarray  # max |e|
    tilt_max: jnp.ndarray  # max of max(|theta|, |phi|)
    rate_sq: jnp.ndarray  # sum of theta'^2 + phi'^2
    effort: jnp.ndarray  # sum of sum_i F_i^2 (saturated commands)
    sat: jnp.ndarray  # control periods with some rotor at a thrust limit
    pf_n: jnp.ndarray  # samples after the fault onset
    pf_err_sq: jnp.ndarray
    pf_z_sq: jnp.ndarray
    pf_err_max: jnp.ndarray
    last_above: jnp.ndarray  # last time after onset with |e| > recovery_tol
    crashed: jnp.ndarray
    crash_time: jnp.ndarray
    crash_cause: jnp.ndarray  # index into CRASH_CAUSES


def init_acc(dtype) -> Acc:
    """Accumulators of one rollout before its first control period."""
    z = jnp.zeros((), dtype)
    return Acc(
        win_n=jnp.zeros(6, dtype), win_sum=jnp.zeros((6, 3), dtype),
        win_sq=jnp.zeros((6, 3), dtype), n=z, err_sq=z, err_sq_xyz=jnp.zeros(3, dtype),
        err_max=z, tilt_max=z, rate_sq=z, effort=z, sat=z, pf_n=z, pf_err_sq=z, pf_z_sq=z,
        pf_err_max=z,
        last_above=jnp.asarray(-jnp.inf, dtype), crashed=jnp.asarray(False),
        crash_time=jnp.asarray(jnp.inf, dtype), crash_cause=jnp.asarray(0, jnp.int32),
    )


def sqrt0(v):
    """sqrt with a zero gradient at 0 (e.g. no error or no motion), not an infinite one."""
    pos = v > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, v, 1.0)), 0.0)


def accumulate(acc: Acc, cfg: SimConfig, t, x, ref_pos, F_cmd, F_sat, cmd_ok, onset, F_max,
               shift) -> tuple[Acc, jnp.ndarray]:
    """`acc` with the state x (16, B) at time t added, and the position error |e| (B,).

    Args:
        acc: the accumulators so far (batch last); its ``crashed`` masks the crashed.
        cfg: the rollout's settings (reference, recovery tolerance).
        t: time [s].
        x: (16, B) plant state at t.
        ref_pos: (3,) reference position at t.
        F_cmd: (4, B) rotor commands of this period (the saturation count reads them).
        F_sat: (4, B) the commands as saturated (the effort reads them).
        cmd_ok: (B,) whether every command is finite (else it counts in neither).
        onset: (B,) fault onset [s] (+inf for none).
        F_max: (B,) true thrust limit [N].
        shift: (6, 3) reference window means the window sums are centred on.
    """
    dtype = acc.n.dtype
    alive = ~acc.crashed
    pos = x[plant.POS]  # (3, B) x, y, z (a strided slice)
    e = ref_pos[:, None] - pos
    e2 = plant.row_sum(e * e)
    en = sqrt0(e2)  # |e|; e = 0 at t = 0, where sqrt' would be infinite
    tilt_now = jnp.maximum(jnp.abs(x[plant.TH]), jnp.abs(x[plant.PH]))
    a = alive.astype(dtype)
    wm = window_masks(t, cfg.square).astype(dtype)[:, None] * a  # (6, B)
    d = pos[None] - shift[:, :, None]  # (6, 3, B)
    after = (t >= onset) & alive
    af = after.astype(dtype)
    at_limit = jnp.any((F_cmd <= 0.0) | (F_cmd >= F_max), axis=0)
    acc = acc._replace(
        win_n=acc.win_n + wm,
        win_sum=acc.win_sum + wm[:, None] * d,
        win_sq=acc.win_sq + wm[:, None] * d * d,
        n=acc.n + a,
        err_sq=acc.err_sq + a * e2,
        err_sq_xyz=acc.err_sq_xyz + a * e * e,
        err_max=jnp.where(alive, jnp.maximum(acc.err_max, en), acc.err_max),
        tilt_max=jnp.where(alive, jnp.maximum(acc.tilt_max, tilt_now), acc.tilt_max),
        rate_sq=acc.rate_sq + a * (x[plant.THD] ** 2 + x[plant.PHD] ** 2),
        effort=acc.effort + jnp.where(cmd_ok, a * plant.row_sum(F_sat * F_sat), 0.0),
        sat=acc.sat + (a * cmd_ok) * at_limit.astype(dtype),
        pf_n=acc.pf_n + af,
        pf_err_sq=acc.pf_err_sq + af * e2,
        pf_z_sq=acc.pf_z_sq + af * e[2] * e[2],
        pf_err_max=jnp.where(after, jnp.maximum(acc.pf_err_max, en), acc.pf_err_max),
        last_above=jnp.where(after & (en > cfg.recovery_tol), t, acc.last_above),
    )
    return acc, en


def finalize(acc: Acc, cfg: SimConfig, sc: Scenario, shift) -> dict[str, Any]:
    """Per-rollout metrics from the accumulators (inside jit; pure arithmetic)."""
    dtc = cfg.dt_control
    wn = jnp.maximum(acc.win_n, 1.0)[:, None]
    m = acc.win_sum / wn
    var = jnp.maximum(acc.win_sq / wn - m * m, 0.0)
    n = jnp.maximum(acc.n, 1.0)
    pfn = jnp.maximum(acc.pf_n, 1.0)
    has_fault = jnp.isfinite(sc.fault.onset) & (acc.pf_n > 0)
    recovery = jnp.where(
        acc.last_above >= sc.fault.onset, acc.last_above + dtc - sc.fault.onset, 0.0
    )
    return {
        # (6, 3) per-window mean and variance of x, y, z [m, m^2]; NaN where not flown.
        "win_mean": jnp.where(acc.win_n[:, None] > 0, m + shift, jnp.nan),
        "win_var": jnp.where(acc.win_n[:, None] > 0, var, jnp.nan),
        "rmse": jnp.sqrt(acc.err_sq / n),
        "rmse_xyz": jnp.sqrt(acc.err_sq_xyz / n),
        "max_err": acc.err_max,
        "max_tilt": acc.tilt_max,  # largest |pitch| or |roll| flown [rad]
        "rate_rms": sqrt0(acc.rate_sq / n),  # RMS pitch and roll rate [rad/s]
        "effort": acc.effort / n,  # mean sum_i F_i^2 [N^2]
        "sat_time": acc.sat * dtc,
        "flight_time": acc.n * dtc,
        "crashed": acc.crashed,
        "crash_time": acc.crash_time,
        "crash_cause": acc.crash_cause,
        "has_fault": has_fault,
        "pf_rmse": jnp.where(has_fault, jnp.sqrt(acc.pf_err_sq / pfn), jnp.nan),
        "pf_z_rmse": jnp.where(has_fault, jnp.sqrt(acc.pf_z_sq / pfn), jnp.nan),
        "pf_max_err": jnp.where(has_fault, acc.pf_err_max, jnp.nan),
        "recovery_time": jnp.where(has_fault & ~acc.crashed, recovery, jnp.nan),
        # Error still above recovery_tol at the last sample after the onset: recovery_time
        # is then a censoring time (the flight ended first), not a recovery.
        "recovery_censored": ~acc.crashed & (acc.last_above + 1.5 * dtc >= acc.n * dtc),
    }


def fdd_verdict(diag: dict[str, Any], fault) -> dict[str, jnp.ndarray]:
    """The score of a controller's FDD record against the true fault (batched or not).

    For a controller whose `diagnostics` report an FDD record (``fdd_time``, ``fdd_rotor``;
    `qbjax.core.controllers.fdd.diagnostics`): ``fdd_delay``, ``fdd_false_alarm`` and
    ``fdd_correct`` of `qbjax.core.controllers.fdd.detection_report`; else nothing. Computed
    here, with the other metrics, because only the rollout knows the truth.
    """
    if "fdd_time" not in diag or "fdd_rotor" not in diag:
        return {}
    rep = detection_report(diag, fault)
    return {"fdd_delay": rep["delay"], "fdd_false_alarm": rep["false_alarm"],
            "fdd_correct": rep["correct"]}
