"""Feedback linearization, attitude-loop variant (thesis §4.1, eq. 4-9..4-11).

The cascaded form of the thesis' FLC: instead of the dynamic extension on x, y, z (`flc`),
a position loop linearizes the translational dynamics with the thrust vector as its input,
and an attitude loop inverts the diagonal attitude model ``G = diag(l, l, c)``, which needs
no extension (eq. 4-9..4-11).

Position loop. Eq. 4-13 reads ``p'' = u1 a(q) - D p' - g e_z`` with ``a`` the thrust
direction (`qbjax.core.controllers.flc.thrust_direction`) and ``D = diag(dx, dy, dz)``. The law
cancels the modelled drag and gravity and places the poles of the error, per axis
``e = p_d - p``:

    a_d = p_d'' + kd e' + kp e + D p' + g e_z       (desired thrust per unit mass, earth frame)
    u1  = a_d,z / (c(phi) c(theta)),   ux = a_d,x / u1,   uy = a_d,y / u1

with the measured angles, and the desired pitch and roll realise (ux, uy) at the measured
yaw (`desired_attitude`, as SMC and BSC). z is then exactly linear,
``e_z'' + kd e_z' + kp e_z = 0``, and x, y are once the attitude loop has converged.

Attitude loop (eq. 4-11). ``q'' = f(q') + G u`` with ``q = (theta, phi, psi)``,
``u = (u2, u3, u4)`` and f the inertia coupling and angular drag (the gyroscopic term is left
out: the controllers do not know Omega, nominally 0):

    u = G^-1 (q_d'' + kd (q_d' - q') + kp (q_d - q) - f(q')),   G = diag(l, l, c)

so that ``e_q'' + kd e_q' + kp e_q = 0`` for an exact model and exact q_d', q_d''.

Desired angles' derivatives. q_d is a function of the measured position, velocity and
attitude and of the reference; nothing is differentiated numerically.

- q_d' is its exact time derivative along the model (a forward-mode jvp of the position
  loop): position moves with the measured velocity, velocity with the model acceleration
  ``u1 a(q) - D p' - g e_z`` (measured angles, this period's u1), the angles with the
  measured rates and the reference with its own derivatives. This is what keeps the cascade
  at its design: leaving q_d' out puts the attitude loop's lag (kd / kp = 0.5 s) into the
  position loop and turns its slow pair from -1, -1 into -0.6 +- 1.9j (with the rotor lag).
- q_d'' would need the jerk, i.e. the rate of u1 and the angular accelerations, which depend
  on this period's u: an algebraic loop. It is taken instead from the reference alone: the
  second derivative of the attitude that realises ``p_d'' + D p_d' + g e_z`` (the
  reference's jerk and snap; exact along a zero-error flight, noise free). The neglected
  part is the second derivative of the feedback terms, small while the error is.
- psi_d is the reference's yaw, constant on the square: its derivatives are zero.

The gain ``att_ff`` scales both (1: as above; 0: neglected, as SMC and BSC do). It is a
choice of the law, not a loop gain, and stays fixed while tuning (`qbjax.tune.NOT_TUNED`).

Guards. The divisions are by ``c(phi) c(theta)`` (floored at 0.5, i.e. at 60 deg of tilt, as
SMC and BSC), by u1 (floored at g / 4, as SMC, BSC and FLC) and, inside `desired_attitude`,
by ``c(phi_d)`` (the demand is clipped at TILT_CMD_MAX, so c(phi_d) >= cos 0.5). G has the
constant, non-zero diagonal (l, l, c). With u1 -> 0 (a commanded fall) or the vehicle tilted
beyond 60 deg the commands stay finite; the periods in which a floor binds are counted in
``diagnostics()["guarded_steps"]``, those in which the tilt demand was clipped in
``tilt_limited_steps``. Derivatives through the floors and clips are those of the floored
law (zero beyond a clip), finite too.

Default gains (pole placement with time-scale separation, the bandwidths of SMC's defaults):
critically damped ``(s + 1)^2`` for x and y, ``(s + 2)^2`` for z (u1 reaches z without an
attitude in between), ``(s + 4)^2`` for pitch and roll, 4x the position loop's and 3.75x
below the 15 rad/s rotor lag, which the law does not model, and ``(s + 2)^2`` for yaw (no
position loop above it). With the lag, pitch and roll have the poles of
``s^3 + 15 s^2 + 15 kd s + 15 kp``: -2.8 and -6.1 +- 7.0j (zeta 0.66); the x, y cascade
-0.86 +- 0.21j (the slow pair, near the design's -1, -1), -5.7 and -3.8 +- 6.2j (zeta 0.52);
z -1.5, -4.3, -9.2. A faster attitude loop (5 or 6 rad/s) damps worse with the lag (cascade
zeta 0.44, 0.37).

Ground and take-off: at rest on the pad with the reference there the law asks for u1 = g,
level attitude and no torque, the hover forces; the rotors spin up through their lag while
the ground carries the weight, as for the other controllers.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.controllers.base import Controller, desired_attitude, gyro_coupling
from qbjax.core.controllers.flc import poly_gains, thrust_direction
from qbjax.core.params import Params
from qbjax.core.plant import mixer_inv

TILT_CMD_MAX = 0.5  # rad; largest pitch/roll the position loop may ask for (as SMC, BSC)
CC_FLOOR = 0.5  # floor of c(phi) c(theta) in the u1 divisor (60 deg of tilt)
U1_FLOOR_G = 0.25  # floor of the u1 divisor of ux, uy, as a fraction of g
_LIMIT_TOL = 1e-5  # rad; a desired angle this close to TILT_CMD_MAX counts as clipped


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FLCAttGains:
    """Gains of the attitude-loop FLC.

    Attributes:
        k_pos: (3, 2) rows x, y, z; columns (kd, kp) of the error polynomial
            ``s^2 + kd s + kp`` [1/s, 1/s^2].
        k_att: (3, 2) rows theta, phi, psi; columns (kd, kp), likewise.
        att_ff: weight of the desired angles' derivatives q_d', q_d'' in the attitude loop
            (1: the derivatives of the module docstring; 0: neglected). Not tuned.
    """

    k_pos: jax.Array
    k_att: jax.Array
    att_ff: jax.Array


def _pd(pole: float) -> jnp.ndarray:
    """(kd, kp) of ``(s - pole)^2``."""
    return poly_gains([pole, pole])


def default_gains() -> FLCAttGains:
    return FLCAttGains(
        k_pos=jnp.stack([_pd(-1.0), _pd(-1.0), _pd(-2.0)]),
        k_att=jnp.stack([_pd(-4.0), _pd(-4.0), _pd(-2.0)]),
        att_ff=jnp.asarray(1.0),
    )


class FLCAttState(NamedTuple):
    """The law is static; the state counts the guards' control periods (scalars).

    Attributes:
        guarded: periods in which the c(phi) c(theta) or the u1 divisor was floored.
        limited: periods in which the tilt demand was clipped at TILT_CMD_MAX.
    """

    guarded: jnp.ndarray
    limited: jnp.ndarray


def init_state(gains: FLCAttGains, nominal: Params) -> FLCAttState:
    z = jnp.zeros((), jnp.result_type(nominal.m, jnp.float32))
    return FLCAttState(guarded=z, limited=z)


def position_loop(gains: FLCAttGains, nominal: Params, pos, vel, q, r_pos, r_vel, r_acc):
    """Collective and desired pitch, roll of the position loop.

    Args:
        gains: the gains (k_pos).
        nominal: controller model.
        pos, vel: (3,) measured position [m] and velocity [m/s].
        q: (3,) measured (theta, phi, psi) [rad].
        r_pos, r_vel, r_acc: (3,) reference position and its first two derivatives.

    Returns:
        ``((u1, att_d), guarded)``: u1 [m/s^2], att_d (2,) desired (theta, phi) [rad], and
        whether a divisor floor bound.
    """
    p = nominal
    kd, kp = gains.k_pos[:, 0], gains.k_pos[:, 1]
    drag = jnp.stack([p.dx, p.dy, p.dz])
    a_d = r_acc + kd * (r_vel - vel) + kp * (r_pos - pos) + drag * vel
    a_d = a_d.at[2].add(p.g)
    cc = jnp.cos(q[1]) * jnp.cos(q[0])
    u1 = jnp.maximum(a_d[2] / jnp.maximum(cc, CC_FLOOR), 0.0)
    u1_div = jnp.maximum(u1, U1_FLOOR_G * p.g)
    th_d, ph_d = desired_attitude(a_d[0] / u1_div, a_d[1] / u1_div, q[2], TILT_CMD_MAX)
    guarded = (cc < CC_FLOOR) | (u1 < U1_FLOOR_G * p.g)
    return (u1, jnp.stack([th_d, ph_d])), guarded


def reference_attitude(nominal: Params, a_ff: jnp.ndarray, psi) -> jnp.ndarray:
    """Pitch and roll (2,) whose thrust direction is that of `a_ff` (thrust per unit mass)."""
    n = jnp.maximum(jnp.linalg.norm(a_ff), U1_FLOOR_G * nominal.g)
    th, ph = desired_attitude(a_ff[0] / n, a_ff[1] / n, psi, TILT_CMD_MAX)
    return jnp.stack([th, ph])


def reference_attitude_ddot(nominal: Params, ref) -> jnp.ndarray:
    """Second time derivative (2,) of `reference_attitude` along the reference.

    ``a_ff = p_d'' + D p_d' + g e_z`` moves with ``a_ff' = p_d''' + D p_d''`` and
    ``a_ff'' = p_d'''' + D p_d'''``; along ``s -> a_ff + s a_ff' + s^2/2 a_ff''`` the second
    derivative at s = 0 is ``D^2 h[a_ff', a_ff'] + D h a_ff''`` (nested forward mode).
    """
    p = nominal
    drag = jnp.stack([p.dx, p.dy, p.dz])
    a0 = (ref.acc + drag * ref.vel).at[2].add(p.g)
    a1 = ref.jerk + drag * ref.acc
    a2 = ref.snap + drag * ref.jerk

    def curve(s):
        return reference_attitude(p, a0 + s * a1 + 0.5 * s * s * a2, ref.psi)

    zero, one = jnp.zeros((), a0.dtype), jnp.ones((), a0.dtype)

    def rate(s):
        return jax.jvp(curve, (s,), (one,))[1]

    return jax.jvp(rate, (zero,), (one,))[1]


def attitude_inputs(gains: FLCAttGains, nominal: Params, meas, att_d, att_d_dot, att_d_ddot):
    """Eq. 4-11: (u2, u3, u4) that give ``e'' + kd e' + kp e = 0`` per attitude channel.

    Args:
        gains: the gains (k_att).
        nominal: controller model.
        meas: (12,) measured rigid-body state.
        att_d, att_d_dot, att_d_ddot: (3,) desired (theta, phi, psi) and its derivatives.

    Returns:
        (3,) inputs u2, u3 [1/s^2 per unit l], u4 [1/s^2 per unit c].
    """
    p = nominal
    q = meas[jnp.array([6, 8, 10])]
    rates = meas[jnp.array([7, 9, 11])]
    kd, kp = gains.k_att[:, 0], gains.k_att[:, 1]
    v = att_d_ddot + kd * (att_d_dot - rates) + kp * (att_d - q)
    f = gyro_coupling(p, meas) - jnp.stack([p.dtheta, p.dphi, p.dpsi]) * rates
    return (v - f) / jnp.stack([p.l, p.l, p.c])


def flc_att_inputs(gains: FLCAttGains, nominal: Params, meas, ref):
    """The law: ``(U, att_d, att_d_dot, att_d_ddot, guarded, limited)``.

    U = (u1, u2, u3, u4); att_d* (3,) are the desired (theta, phi, psi) and the derivatives
    the attitude loop used (already weighted by att_ff).
    """
    p = nominal
    pos = meas[jnp.array([0, 2, 4])]
    vel = meas[jnp.array([1, 3, 5])]
    q = meas[jnp.array([6, 8, 10])]
    rates = meas[jnp.array([7, 9, 11])]

    def loop(pos, vel, q, r_pos, r_vel, r_acc):
        return position_loop(gains, p, pos, vel, q, r_pos, r_vel, r_acc)

    (u1, _), _ = loop(pos, vel, q, ref.pos, ref.vel, ref.acc)
    acc = u1 * thrust_direction(q) - jnp.stack([p.dx, p.dy, p.dz]) * vel
    acc = acc.at[2].add(-p.g)  # model acceleration: measured angles, this period's u1
    (_, ang), (_, ang_dot), guarded = jax.jvp(
        loop, (pos, vel, q, ref.pos, ref.vel, ref.acc),
        (vel, acc, rates, ref.vel, ref.acc, ref.jerk), has_aux=True)
    ang_ddot = reference_attitude_ddot(p, ref)

    zero = jnp.zeros((1,), ang.dtype)
    att_d = jnp.concatenate([ang, jnp.reshape(ref.psi, (1,)).astype(ang.dtype)])
    att_d_dot = gains.att_ff * jnp.concatenate([ang_dot, zero])
    att_d_ddot = gains.att_ff * jnp.concatenate([ang_ddot, zero])
    u234 = attitude_inputs(gains, p, meas, att_d, att_d_dot, att_d_ddot)
    limited = jnp.any(jnp.abs(ang) >= TILT_CMD_MAX - _LIMIT_TOL)
    U = jnp.concatenate([u1[None], u234])
    return U, att_d, att_d_dot, att_d_ddot, guarded, limited


def control(gains: FLCAttGains, nominal: Params, meas, ref, state: FLCAttState, t, dt,
            smooth=False):
    """One period: rotor force commands (4,) [N] and the guard counters.

    `smooth` is accepted for the common interface; the law has no switching to smooth.
    """
    U, _, _, _, guarded, limited = flc_att_inputs(gains, nominal, meas, ref)
    one = jnp.ones_like(state.guarded)
    new = FLCAttState(guarded=state.guarded + jnp.where(guarded, one, 0.0),
                      limited=state.limited + jnp.where(limited, one, 0.0))
    return mixer_inv(nominal, U), new


def diagnostics(state: FLCAttState) -> dict[str, jnp.ndarray]:
    """Guard counters: periods with a floored divisor and with a clipped tilt demand."""
    return {"guarded_steps": state.guarded, "tilt_limited_steps": state.limited}


CONTROLLER = Controller(
    name="flc_att",
    gains_type=FLCAttGains,
    default_gains=default_gains,
    init_state=init_state,
    control=control,
    diagnostics=diagnostics,
)
