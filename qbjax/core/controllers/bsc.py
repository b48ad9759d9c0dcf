"""Backstepping control (thesis §4.3, eq. 4-26..4-44).

Every channel i in (x, y, z, theta, phi, psi) is a double integrator ``x1' = x2``,
``x2' = b_i u_i + f_i`` of the expanded model (eq. 4-13), stabilised in two steps:

1. ``e1 = x1_d - x1`` with ``V1 = e1^2 / 2`` (eq. 4-27); the virtual rate
   ``phi = x1_d' + alpha1 e1`` (eq. 4-29) gives ``V1' = -alpha1 e1^2`` once x2 = phi.
2. ``e2 = x2 - phi`` with ``V = (e1^2 + e2^2) / 2`` (eq. 4-31); choosing

       b_i u_i = e1 + x1_d'' + alpha1 e1' - f_i - alpha2 e2          (eq. 4-34, 4-39, 4-44)

   gives ``V' = -alpha1 e1^2 - alpha2 e2^2 <= 0`` (eq. 4-35).

Concretely (Omega unknown to the controller: its gyroscopic terms are nominally 0):

    u1 = (e1z + z_d'' + a5 e1z' + g + dz z' - a6 e2z) / (cos phi cos theta)
    ux = (e1x + x_d'' + a1 e1x' + dx x' - a2 e2x) / u1,       uy likewise (eq. 4-34, 4-39)
    u2 = (e1th + th_d'' + a7 e1th' - (Jy - Jz)/Jx phi' psi' + dth th' - a8 e2th) / l
    u3 = (e1ph + ph_d'' + a9 e1ph' - (Jz - Jx)/Jy th' psi' + dph ph' - a10 e2ph) / l
    u4 = (e1ps + ps_d'' + a11 e1ps' - (Jx - Jy)/Jz th' ph' + dps ps' - a12 e2ps) / c

The position loop gives u1 and the virtual inputs (ux, uy); the desired pitch and roll follow
from them (`desired_attitude`), and the attitude loop tracks them. As in the SMC, the desired
attitude's rate and acceleration are taken as zero: the thesis' eq. 4-44 leaves them
undefined, and differentiating the commanded angles would need the unmeasured acceleration.
The ``bsc_ff`` variant takes them along the model instead (the model acceleration for the
unmeasured one, as `qbjax.core.controllers.flc_att` does; `desired_attitude_rates`).

Error dynamics. In (e1, e2) each channel is ``e1' = -alpha1 e1 - e2``, ``e2' = e1 - alpha2 e2``,
i.e. ``e1'' + (alpha1 + alpha2) e1' + (1 + alpha1 alpha2) e1 = 0``: natural frequency
``sqrt(1 + alpha1 alpha2)``, damping ``(alpha1 + alpha2) / (2 sqrt(1 + alpha1 alpha2))`` —
the unit cross term of the Lyapunov design keeps every channel at >= 1 rad/s and underdamped.

Default gains (time-scale separation below the 15 rad/s rotor lag, as smc.py): alpha1 =
alpha2 = 1 for x and y (1.41 rad/s, zeta 0.71, the slowest the design allows short of
zeta -> 0), 2 for z and yaw (2.24 rad/s, zeta 0.89), 5 for pitch and roll (5.10 rad/s,
zeta 0.98): 3.6x above the position loop, 2.9x below the rotor lag.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.controllers.base import Controller, desired_attitude, gyro_coupling
from qbjax.core.params import Params
from qbjax.core.plant import mixer_inv

CHANNELS = ("x", "y", "z", "theta", "phi", "psi")
TILT_CMD_MAX = 0.5  # rad; largest pitch/roll the position loop may ask for (as SMC)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BSCGains:
    """Backstepping gains, each (6,) over channels (x, y, z, theta, phi, psi).

    Attributes:
        alpha1: first-step gain (virtual rate x1_d' + alpha1 e1) [1/s]; the thesis' odd
            alphas (a1, a3, a5, a7, a9, a11).
        alpha2: second-step gain on e2 [1/s]; the thesis' even alphas (a2, .., a12).
    """

    alpha1: jax.Array
    alpha2: jax.Array


def default_gains() -> BSCGains:
    a = jnp.array([1.0, 1.0, 2.0, 5.0, 5.0, 2.0])
    return BSCGains(alpha1=a, alpha2=a)


class BSCState(NamedTuple):
    """BSC is static; the state only counts control periods with a floored divisor."""

    floored: jnp.ndarray


def init_state(gains: BSCGains, nominal: Params) -> BSCState:
    return BSCState(floored=jnp.zeros((), jnp.result_type(nominal.m, jnp.float32)))


def errors(gains: BSCGains, meas, ref, att_d, att_d_dot=None
           ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Backstepping errors of all six channels.

    Args:
        gains: the gains (alpha1 enters e2).
        meas: (12,) measured rigid-body state.
        ref: the position reference (`qbjax.core.reference.Ref`).
        att_d: (3,) desired (theta, phi, psi).
        att_d_dot: (3,) their rates; None: taken as zero (the thesis' law).

    Returns:
        ``(e1, de1, e2)`` each (6,): tracking error, its rate, and ``x2 - (x1_d' + a1 e1)``.
    """
    x1 = meas[jnp.array([0, 2, 4, 6, 8, 10])]
    x2 = meas[jnp.array([1, 3, 5, 7, 9, 11])]
    x1_d = jnp.concatenate([ref.pos, att_d])
    rates_d = jnp.zeros(3, x2.dtype) if att_d_dot is None else att_d_dot.astype(x2.dtype)
    x2_d = jnp.concatenate([ref.vel, rates_d])
    e1 = x1_d - x1
    de1 = x2_d - x2
    e2 = x2 - x2_d - gains.alpha1 * e1
    return e1, de1, e2


def lyapunov(gains: BSCGains, meas, ref, att_d) -> jnp.ndarray:
    """The thesis' augmented Lyapunov functions ``(e1^2 + e2^2) / 2`` (eq. 4-31, 4-43), (6,)."""
    e1, _, e2 = errors(gains, meas, ref, att_d)
    return 0.5 * (e1 * e1 + e2 * e2)


def _position_loop(gains: BSCGains, p: Params, meas, ref):
    """Position loop (eq. 4-34, 4-39, 4-44 for u1): ``(u1, th_d, ph_d, cc)``."""
    th, ph, ps = meas[6], meas[8], meas[10]
    vel = meas[jnp.array([1, 3, 5])]
    a1, a2 = gains.alpha1, gains.alpha2
    # desired accelerations b u = ...
    e1, de1, e2 = errors(gains, meas, ref, jnp.zeros(3, meas.dtype))
    drag_p = jnp.stack([p.dx, p.dy, p.dz])
    a_p = e1[:3] + ref.acc + a1[:3] * de1[:3] + drag_p * vel - a2[:3] * e2[:3]
    cc = jnp.cos(ph) * jnp.cos(th)
    tilt = jnp.maximum(cc, 0.5)  # as SMC: no blow-up of 1/cos beyond 60 deg of tilt
    u1 = jnp.maximum((a_p[2] + p.g) / tilt, 0.0)
    u1_div = jnp.maximum(u1, 0.25 * p.g)  # eq. 4-34 divides by u1; floored at take-off
    ux = a_p[0] / u1_div
    uy = a_p[1] / u1_div
    th_d, ph_d = desired_attitude(ux, uy, ps, TILT_CMD_MAX)
    return u1, th_d, ph_d, cc


def desired_attitude_rates(gains: BSCGains, p: Params, meas, ref):
    """Desired pitch and roll with their derivatives along the model, as in SMC's
    `qbjax.core.controllers.smc.desired_attitude_rates` (a jvp of the position loop: position at
    the measured velocity, velocity at the model acceleration, angles at the measured
    rates, the reference at its derivatives; second derivatives from the reference alone).

    Returns:
        ``(u1, cc, att_d (2,), att_d_dot (2,), att_d_ddot (2,))``.
    """
    from qbjax.core.controllers.flc import thrust_direction
    from qbjax.core.controllers.flc_att import reference_attitude_ddot

    def loop(meas, pos, vel, acc):
        u1, th_d, ph_d, cc = _position_loop(gains, p, meas, ref._replace(pos=pos, vel=vel,
                                                                          acc=acc))
        return jnp.stack([th_d, ph_d]), (u1, cc)

    _, (u1, cc) = loop(meas, ref.pos, ref.vel, ref.acc)
    q = meas[jnp.array([6, 8, 10])]
    vel = meas[jnp.array([1, 3, 5])]
    acc = u1 * thrust_direction(q) - jnp.stack([p.dx, p.dy, p.dz]) * vel
    acc = acc.at[2].add(-p.g)
    dmeas = jnp.zeros_like(meas)
    dmeas = dmeas.at[jnp.array([0, 2, 4])].set(vel).at[jnp.array([1, 3, 5])].set(acc)
    dmeas = dmeas.at[jnp.array([6, 8, 10])].set(meas[jnp.array([7, 9, 11])])
    primals = (meas, ref.pos, ref.vel, ref.acc)
    tangents = jax.tree.map(lambda t, x: jnp.asarray(t, jnp.result_type(x)),
                            (dmeas, ref.vel, ref.acc, ref.jerk), primals)
    att_d, att_d_dot, (u1, cc) = jax.jvp(loop, primals, tangents, has_aux=True)
    return u1, cc, att_d, att_d_dot, reference_attitude_ddot(p, ref)


def bsc_inputs(gains: BSCGains, nominal: Params, meas, ref, att_ff: bool = False):
    """The BSC law: ``(U, att_d, floored)`` with U = (u1, u2, u3, u4).

    With `att_ff` (the ``bsc_ff`` controller) the attitude loop takes the desired pitch and
    roll's rates into x2_d and their accelerations as x1_d'' (`desired_attitude_rates`);
    the thesis' law (default) takes them as zero.
    """
    p = nominal
    rates = meas[jnp.array([7, 9, 11])]
    a1, a2 = gains.alpha1, gains.alpha2

    if att_ff:
        u1, cc, ang, ang_dot, ang_ddot = desired_attitude_rates(gains, p, meas, ref)
        th_d, ph_d = ang[0], ang[1]
        zero = jnp.zeros((1,), meas.dtype)
        att_d_dot = jnp.concatenate([ang_dot, zero])
        att_d_ddot = jnp.concatenate([ang_ddot, zero]).astype(meas.dtype)
    else:
        u1, th_d, ph_d, cc = _position_loop(gains, p, meas, ref)
        att_d_dot = None
    att_d = jnp.stack([th_d, ph_d, ref.psi])

    # Attitude loop (eq. 4-44): cancel inertia coupling and drag, divide by l or c.
    e1, de1, e2 = errors(gains, meas, ref, att_d, att_d_dot)
    drag_a = jnp.stack([p.dtheta, p.dphi, p.dpsi])
    acc_a = (e1[3:] + a1[3:] * de1[3:] - gyro_coupling(p, meas) + drag_a * rates
             - a2[3:] * e2[3:])
    if att_ff:
        acc_a = acc_a + att_d_ddot
    u234 = acc_a / jnp.stack([p.l, p.l, p.c])
    floored = (cc < 0.5) | (u1 < 0.25 * p.g)
    return jnp.concatenate([u1[None], u234]), att_d, floored


def _make_control(att_ff: bool):
    def control(gains: BSCGains, nominal: Params, meas, ref, state: BSCState, t, dt,
                smooth=False):
        """One BSC period: rotor force commands (4,) [N].

        `smooth` is accepted for the common interface; the law has no switching to smooth.
        """
        U, _, floored = bsc_inputs(gains, nominal, meas, ref, att_ff)
        one = jnp.ones_like(state.floored)
        return mixer_inv(nominal, U), BSCState(state.floored + jnp.where(floored, one, 0.0))

    return control


control = _make_control(False)


def diagnostics(state: BSCState) -> dict[str, jnp.ndarray]:
    """Periods in which the tilt or u1 divisor was floored (take-off, large tilt)."""
    return {"floored_steps": state.floored}


CONTROLLER = Controller(
    name="bsc",
    gains_type=BSCGains,
    default_gains=default_gains,
    init_state=init_state,
    control=control,
    diagnostics=diagnostics,
)

FF = Controller(
    name="bsc_ff",
    gains_type=BSCGains,
    default_gains=default_gains,
    init_state=init_state,
    control=_make_control(True),
    diagnostics=diagnostics,
)
"""BSC with the desired pitch and roll derivatives along the model (registered ``bsc_ff``)."""


def make_controller(att_ff: bool = False) -> Controller:
    """The registry's factory: BSC (``bsc``) or, with `att_ff`, ``bsc_ff``."""
    return FF if att_ff else CONTROLLER
