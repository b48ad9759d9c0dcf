"""Active fault-tolerant sliding-mode control (thesis §5.2.2, eq. 5-4..5-21).

Two sliding-mode controllers and a switch on the fault knowledge:

- before a fault is known: the nominal SMC of eq. 4-24 (`qbjax.core.controllers.smc`), its
  forces allocated by F = Gamma^-1 U;
- once it is known: a reconfigured SMC with its own gains whose forces "eliminate the lost
  force": delivered forces are (I - K) F (eq. 5-9), so demanding
  F = (I - K)^-1 Gamma^-1 U (eq. 5-13..5-19) restores the virtual inputs U, within the
  thrust limits (`allocate`).

The knowledge K comes from one of two sources, chosen when the controller is built
(``make_controller(knowledge=...)``, a study's ``knowledge:``):

- ``"oracle"`` (registered as ``aftc_oracle``): told the true fault, as in the thesis,
  which switches at the known time with the known magnitude. The rollout hands it, each
  control period and as its only input beyond the measurements, the fault's
  `qbjax.core.scenario.FaultKnowledge` (``control(..., fault=...)``; see
  `qbjax.core.controllers.base`): it switches at the onset of a non-zero fault and
  compensates the fault's true current loss k_i(t).
- ``"fdd"`` (registered as ``aftc``): the effectiveness estimator of
  `qbjax.core.controllers.fdd`, fed only the measured states and the commanded forces. It
  switches at the first detection and from then on compensates the current estimated loss of
  the rotors flagged at that moment (the flags follow the estimate; see
  `qbjax.core.controllers.fdd`), so an intermittent fault is compensated while it is present
  and the reconfigured SMC alone rejects what is left.

No Python branching on traced values: both controllers run every period and `jnp.where`
picks one; they share one error integral (the reconfigured SMC takes over the nominal's
integral at the switch, a bumpless transfer).

Gains. The nominal controller keeps SMC's defaults, so before a fault AFTC flies exactly
like SMC. The reconfigured controller takes PFTC's loop shape and layer authority
(`qbjax.core.controllers.pftc`, sized for 1.5 times a 25 % single-rotor loss): with the loss
compensated only the knowledge error (FDD's estimate lags an abrupt fault for ~0.1 s and
scatters by ~0.01 after it) is left to reject, and keeping PFTC's authority means a wrong
estimate is rejected at least as well as PFTC rejects an unknown fault. Against PFTC the
post-fault difference is then the compensation alone.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.controllers import fdd, pftc, smc
from qbjax.core.controllers.base import Controller
from qbjax.core.controllers.smc import SMCGains, smc_inputs
from qbjax.core.params import Params
from qbjax.core.plant import computed_once, mixer_inv
from qbjax.core.scenario import FaultKnowledge

KNOWLEDGE = ("fdd", "oracle")
K_MAX = 0.9  # largest loss the allocation compensates: (1 - k)^-1 stays <= 10


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AFTCGains:
    """Gains of both controllers and the estimator's tuning.

    Attributes:
        nominal: SMC gains used before a fault is known (eq. 4-24, 4-25).
        reconf: SMC gains of the reconfigured controller (lambda_ai, k_api, k_asi of
            eq. 5-21), in SMC's form ``ks sat(s / delta)``.
        fdd: the effectiveness estimator's tuning (`qbjax.core.controllers.fdd.FDDParams`).
        k_max: largest loss the allocation compensates, in [0, 1).
    """

    nominal: SMCGains
    reconf: SMCGains
    fdd: fdd.FDDParams
    k_max: jax.Array


def default_gains() -> AFTCGains:
    return AFTCGains(
        nominal=smc.default_gains(),
        reconf=pftc.as_smc_gains(pftc.default_gains()),
        fdd=fdd.default_params(),
        k_max=jnp.asarray(K_MAX),
    )


class AFTCState(NamedTuple):
    """Controller state.

    Attributes:
        int_e: (6,) error integral shared by both SMCs.
        fdd: the estimator's state (it runs, and is reported, under either knowledge
            source; only the ``"fdd"`` source acts on it).
        switch_time: time the reconfigured controller took over [s]; +inf before.
    """

    int_e: jnp.ndarray
    fdd: fdd.FDDState
    switch_time: jnp.ndarray


def allocate(nominal: Params, U: jnp.ndarray, k: jnp.ndarray, k_max) -> jnp.ndarray:
    """Rotor commands F that deliver U through the losses k, within the thrust limits.

    The delivered forces ``Fd = Gamma^-1 U`` split into an attitude part a (from u2, u3:
    ``+-Jx u2 / 2`` on rotors 1, 2 and ``+-Jy u3 / 2`` on rotors 3, 4), a collective c
    (``m u1 / 4`` on each) and a yaw part ``y sigma`` (``y = Jz u4 / 4``,
    ``sigma = [1, 1, -1, -1]``). Each rotor can deliver ``0 <= Fd_i <= (1 - k_i) F_max``.
    With ``p = c + y`` (rotors 1, 2) and ``q = c - y`` (rotors 3, 4) the limits are two
    independent intervals, ``p in [P_lo, P_hi]`` and ``q in [Q_lo, Q_hi]``, so the demand is
    met in the order attitude, collective, yaw, each in closed form:

    1. attitude: scaled by the largest beta in [0, 1] for which both intervals are
       non-empty (pitch and roll keep the vehicle upright and the position loop working);
    2. collective: clipped to ``[(P_lo + Q_lo) / 2, (P_hi + Q_hi) / 2]``, all it can be
       once yaw is free (it is scaled down when the compensated demand exceeds F_max);
    3. yaw: clipped to what is left, ``[max(P_lo - c, c - Q_hi), min(P_hi - c, c - Q_lo)]``.
       A quadrotor survives a yaw drift; it does not survive losing altitude or tilt. (A
       rotor that cannot carry its hover share, e.g. beyond a ~56 % loss, forces a yaw
       torque: the vehicle hovers but spins up.)

    Finally ``F = Fd / (1 - k)`` (eq. 5-19). Without saturation this is exactly
    ``(I - K)^-1 Gamma^-1 U``.

    Args:
        nominal: model parameters (m, Jx, Jy, Jz, F_max).
        U: (4,) virtual inputs (u1, u2, u3, u4).
        k: (4,) loss to compensate, each in [0, 1].
        k_max: losses are capped at this value before inverting.

    Returns:
        (4,) rotor force commands [N], in [0, F_max].
    """
    p = nominal
    # Entry by entry (as `smc_inputs`): vmapped, (4,) vectors became batch-first arrays.
    eta = [1.0 - jnp.clip(k[i], 0.0, k_max) for i in range(4)]
    hi = [e * p.F_max for e in eta]
    u1, u2, u3, u4 = U[0], U[1], U[2], U[3]
    h12, h34 = 0.5 * p.Jx * u2, 0.5 * p.Jy * u3  # attitude forces (+h, -h) per pair
    c = p.m * u1 / 4.0
    y = p.Jz * u4 / 4.0

    # 1. Attitude: a pair (+b h, -b h) fits a common p in [0, hi] iff 2 b |h| <= hi of the
    # rotor that h pushes up.
    def pair_limit(h, hi_plus, hi_minus):
        top = jnp.where(h >= 0, hi_plus, hi_minus)
        return jnp.where(jnp.abs(h) > 0, top / jnp.maximum(2.0 * jnp.abs(h), 1e-30), jnp.inf)

    beta = jnp.clip(jnp.minimum(pair_limit(h12, hi[0], hi[1]), pair_limit(h34, hi[2], hi[3])),
                    0.0, 1.0)
    att = [beta * h12, beta * -h12, beta * h34, beta * -h34]

    # 2. Collective, with p = c + y on rotors 1, 2 and q = c - y on rotors 3, 4.
    P_lo, P_hi = jnp.maximum(-att[0], -att[1]), jnp.minimum(hi[0] - att[0], hi[1] - att[1])
    Q_lo, Q_hi = jnp.maximum(-att[2], -att[3]), jnp.minimum(hi[2] - att[2], hi[3] - att[3])
    P_hi, Q_hi = jnp.maximum(P_hi, P_lo), jnp.maximum(Q_hi, Q_lo)  # rounding
    c = jnp.clip(c, 0.5 * (P_lo + Q_lo), 0.5 * (P_hi + Q_hi))

    # 3. Yaw: what is left.
    y_lo = jnp.maximum(P_lo - c, c - Q_hi)
    y_hi = jnp.maximum(jnp.minimum(P_hi - c, c - Q_lo), y_lo)
    y = jnp.clip(y, y_lo, y_hi)

    Fd = [att[0] + c + y, att[1] + c + y, att[2] + c - y, att[3] + c - y]  # y sigma
    return jnp.stack([jnp.clip(Fd[i] / eta[i], 0.0, p.F_max) for i in range(4)])


def init_state(gains: AFTCGains, nominal: Params) -> AFTCState:
    dtype = jnp.result_type(nominal.m, jnp.float32)
    return AFTCState(
        int_e=jnp.zeros(6, dtype),
        fdd=fdd.init(gains.fdd, nominal, dtype),
        switch_time=jnp.asarray(jnp.inf, dtype),
    )


def _control(gains: AFTCGains, nominal: Params, meas, ref, state: AFTCState, t, dt,
             smooth=False, fault: FaultKnowledge | None = None):
    """One period; with `fault` (the oracle's knowledge) the switch and loss are its own,
    else the estimator's first detection and its estimated loss of the flagged rotors."""
    fdd_state = fdd.update(gains.fdd, nominal, state.fdd, meas, t, dt)
    if fault is None:
        known, k = fdd.detected(fdd_state), fdd.known_loss(fdd_state)
    else:
        # The told fault has many readers (the allocation reads each k_i in several
        # kernels): computed once into one buffer, not re-derived from the fault profile
        # in each of them. Values are unchanged.
        told = computed_once(fault.known.astype(fault.loss.dtype), fault.loss)
        known, k = told[0] > 0.5, told[1]

    U_n, int_n = smc_inputs(gains.nominal, nominal, meas, ref, state.int_e, dt, smooth)
    U_r, int_r = smc_inputs(gains.reconf, nominal, meas, ref, state.int_e, dt, smooth)
    F_n = mixer_inv(nominal, U_n)
    F_r = allocate(nominal, U_r, k.astype(U_r.dtype), gains.k_max)

    F = jnp.stack([jnp.where(known, F_r[i], F_n[i]) for i in range(4)])  # entry by entry
    int_e = jnp.stack([jnp.where(known, int_r[i], int_n[i]) for i in range(6)])
    switch_time = jnp.where(known & ~jnp.isfinite(state.switch_time),
                            jnp.asarray(t, state.switch_time.dtype), state.switch_time)
    fdd_state = fdd.record_command(nominal, fdd_state, F)
    return F, state._replace(int_e=int_e, fdd=fdd_state, switch_time=switch_time)


def diagnostics(state: AFTCState) -> dict[str, jnp.ndarray]:
    """FDD record (`qbjax.core.controllers.fdd.diagnostics`) and the time the reconfigured
    SMC took over. The rollout scores the record against the true fault
    (`qbjax.core.metrics.fdd_verdict`)."""
    out = fdd.diagnostics(state.fdd)
    out["switch_time"] = state.switch_time
    return out


def control(gains: AFTCGains, nominal: Params, meas, ref, state: AFTCState, t, dt,
            smooth=False):
    """AFTC on its own FDD: commands from measurements and its own past commands only."""
    return _control(gains, nominal, meas, ref, state, t, dt, smooth)


def control_oracle(gains: AFTCGains, nominal: Params, meas, ref, state: AFTCState, t, dt,
                   smooth=False, *, fault: FaultKnowledge):
    """AFTC told the fault: `fault` is the rollout's `FaultKnowledge` of this period."""
    return _control(gains, nominal, meas, ref, state, t, dt, smooth, fault)


CONTROLLER = Controller(name="aftc", gains_type=AFTCGains, default_gains=default_gains,
                        init_state=init_state, control=control, diagnostics=diagnostics)
"""AFTC on the effectiveness estimator (registered ``aftc``)."""

ORACLE = Controller(name="aftc_oracle", gains_type=AFTCGains, default_gains=default_gains,
                    init_state=init_state, control=control_oracle, diagnostics=diagnostics,
                    oracle=True)
"""The thesis' AFTC, told the fault (registered ``aftc_oracle``)."""


def make_controller(knowledge: str = "fdd") -> Controller:
    """The registry's factory: AFTC with the fault knowledge ``"fdd"`` or ``"oracle"``."""
    if knowledge not in KNOWLEDGE:
        raise ValueError(f"knowledge: must be one of {KNOWLEDGE}, got {knowledge!r}")
    return ORACLE if knowledge == "oracle" else CONTROLLER
