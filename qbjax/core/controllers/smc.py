"""Sliding mode control (thesis §4.2, eq. 4-14..4-25).

Per channel i in (x, y, z, theta, phi, psi) an integral sliding surface
``s_i = de_i + lambda_i e_i + kp_i int(e_i)`` with ``e_i = ref_i - measured_i``. The
equivalent control cancels the nominal model and carries the thesis' second proportional
term (eq. 4-16, 4-21, 4-24), e.g.

    u1 = (zdd_d + g + dz zd + lambda_z de_z + 2 kp_z e_z) / (cos phi cos theta) + ks_z sw(s_z)
    ux = (xdd_d + dx xd + lambda_x de_x + 2 kp_x e_x) / u1 + ks_x sw(s_x)

so that without uncertainty ``s_dot = -kp e - (gain) ks sw(s)``: the error obeys
``e'' + lambda e' + 2 kp e = -(gain) ks sw(s)``. The position loop gives u1 and the virtual
inputs (ux, uy); the desired pitch and roll follow from them (`desired_attitude`), and the
attitude loop tracks them (desired attitude rates taken as zero, as the thesis' SMC does not
differentiate the commanded angles; the ``smc_ff`` variant takes them and their
accelerations along the model, as `qbjax.core.controllers.flc_att` does: `desired_attitude_rates`).
`sw` is sign(s) (eq. 4-25) or the boundary layer
sat(s/delta) (eq. 5-3), chosen per channel by delta.

Default gains. lambda and kp: pole placement of ``e'' + lambda e' + 2 kp e`` with time-scale
separation — critically damped at 1 rad/s for x and y, 2 rad/s for z, 4 rad/s for pitch and
roll (well below the 15 rad/s rotor lag the controller does not model) and 2 rad/s for yaw.
ks: the sliding condition (eq. 4-19) needs ``b ks`` (b the channel's input gain: u1, 1, l, c)
above the bound of the unmodelled accelerations: ~0.3 m/s^2 in x, y (drag and wind);
2 m/s^2 in z (a 20 % mass error); 4 rad/s^2 in pitch and roll and 0.4 rad/s^2 in yaw (a 15 %
loss of one rotor's hover force, 0.52 N at l = 0.2 m). Outside its boundary layer the law
can reject no more than that, and the error integral acts only through sw(s): with smaller
ks a constant disturbance leaves a steady error (e ~ (d - b ks) / 2 kp). delta: the
boundary layer keeps the extra loop gain ``b ks / delta`` at 3-8, so each closed loop stays
below the next faster one. Boundary layers are on by default: at a 200 Hz control rate pure
sign switching (delta = 0) chatters the rotors.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.controllers.base import Controller, desired_attitude, gyro_coupling, switch
from qbjax.core.params import Params
from qbjax.core.plant import mixer_inv

CHANNELS = ("x", "y", "z", "theta", "phi", "psi")
TILT_CMD_MAX = 0.5  # rad; largest pitch/roll the position loop may ask for (~29 deg)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SMCGains:
    """Sliding-mode gains, each (6,) over channels (x, y, z, theta, phi, psi).

    Attributes:
        lam: surface slope lambda_i [1/s].
        kp: integral weight kp_i of the surface [1/s^2] (also the doubled proportional term).
        ks: switching gain ks_i, in the units of the channel's control input.
        delta: boundary-layer width delta_i of sat(s/delta); <= 0 selects sign(s).
    """

    lam: jax.Array
    kp: jax.Array
    ks: jax.Array
    delta: jax.Array


def default_gains() -> SMCGains:
    return SMCGains(
        lam=jnp.array([2.0, 2.0, 4.0, 8.0, 8.0, 4.0]),
        kp=jnp.array([0.5, 0.5, 2.0, 8.0, 8.0, 2.0]),
        ks=jnp.array([0.03, 0.03, 2.0, 20.0, 20.0, 20.0]),
        delta=jnp.array([0.1, 0.1, 0.5, 0.5, 0.5, 0.2]),
    )


class SMCState(NamedTuple):
    """Integral of each channel's tracking error (6,) [m s or rad s]."""

    int_e: jnp.ndarray


def init_state(gains: SMCGains, nominal: Params) -> SMCState:
    return SMCState(int_e=jnp.zeros(6, jnp.result_type(nominal.m, jnp.float32)))


def _position_loop(gains: SMCGains, p: Params, pos, vel, q, r_pos, r_vel, r_acc, int_e, dt,
                   smooth):
    """Position loop (eq. 4-16, 4-21, 4-24 for z): ``(u1, theta_d, phi_d, int_p)``.

    pos, vel, r_pos, r_vel, r_acc, int_e: per-channel scalars (x, y, z); q: (theta, phi,
    psi) scalars. Written on scalars (see `smc_inputs`).
    """
    lam, kp, ks, delta = gains.lam, gains.kp, gains.ks, gains.delta
    th, ph, ps = q
    drag_p = (p.dx, p.dy, p.dz)
    int_p, sw_p, a_p = [], [], []
    for i in range(3):
        e = r_pos[i] - pos[i]
        de = r_vel[i] - vel[i]
        int_p.append(int_e[i] + e * dt)
        s_i = de + lam[i] * e + kp[i] * int_p[i]
        sw_p.append(switch(s_i, delta[i], smooth))
        # desired acceleration
        a_p.append(r_acc[i] + drag_p[i] * vel[i] + lam[i] * de + 2.0 * kp[i] * e)
    tilt = jnp.maximum(jnp.cos(ph) * jnp.cos(th), 0.5)
    u1 = (a_p[2] + p.g) / tilt + ks[2] * sw_p[2]
    u1 = jnp.maximum(u1, 0.0)
    u1_div = jnp.maximum(u1, 0.25 * p.g)  # u1 "as a constant" in eq. 4-16; floored at take-off
    ux = a_p[0] / u1_div + ks[0] * sw_p[0]
    uy = a_p[1] / u1_div + ks[1] * sw_p[1]
    th_d, ph_d = desired_attitude(ux, uy, ps, TILT_CMD_MAX)
    return u1, th_d, ph_d, int_p


def desired_attitude_rates(gains: SMCGains, p: Params, meas, ref, int_e, dt, smooth=False):
    """Desired pitch and roll, their time derivatives along the model, and u1.

    As `qbjax.core.controllers.flc_att` does for its position loop: the position loop's
    (theta_d, phi_d) is a function of the measured position, velocity and attitude, the
    reference and the error integral; its derivative is a forward-mode jvp along the model,
    with position moving at the measured velocity, velocity at the model acceleration
    ``u1 a(q) - D v - g e_z`` (measured angles, this period's u1), the angles at the
    measured rates, the reference at its own derivatives and the integral at the error.
    Nothing is differentiated numerically. The second derivatives are those of the
    attitude realising the reference's feed-forward (`flc_att.reference_attitude_ddot`).

    Returns:
        ``(u1, att_d (2,), att_d_dot (2,), att_d_ddot (2,), int_p)``.
    """
    from qbjax.core.controllers.flc import thrust_direction
    from qbjax.core.controllers.flc_att import reference_attitude_ddot

    pos = tuple(meas[2 * i] for i in range(3))
    vel = tuple(meas[2 * i + 1] for i in range(3))
    q = (meas[6], meas[8], meas[10])
    rates = (meas[7], meas[9], meas[11])
    r_pos = tuple(ref.pos[i] for i in range(3))
    r_vel = tuple(ref.vel[i] for i in range(3))
    r_acc = tuple(ref.acc[i] for i in range(3))
    r_jerk = tuple(ref.jerk[i] for i in range(3))
    ints = tuple(int_e[i] for i in range(3))

    def loop(pos, vel, q, r_pos, r_vel, r_acc, ints):
        u1, th_d, ph_d, int_p = _position_loop(gains, p, pos, vel, q, r_pos, r_vel, r_acc,
                                               ints, dt, smooth)
        return jnp.stack([th_d, ph_d]), (u1, int_p)

    _, (u1, _) = loop(pos, vel, q, r_pos, r_vel, r_acc, ints)
    a = u1 * thrust_direction(jnp.stack(q))
    drag = (p.dx, p.dy, p.dz)
    acc = tuple(a[i] - drag[i] * vel[i] - (p.g if i == 2 else 0.0) for i in range(3))
    err = tuple(r_pos[i] - pos[i] for i in range(3))  # d/dt of the integral
    primals = (pos, vel, q, r_pos, r_vel, r_acc, ints)
    tangents = jax.tree.map(lambda t, x: jnp.asarray(t, jnp.result_type(x)),
                            (vel, acc, rates, r_vel, r_acc, r_jerk, err), primals)
    att_d, att_d_dot, (u1, int_p) = jax.jvp(loop, primals, tangents, has_aux=True)
    return u1, att_d, att_d_dot, reference_attitude_ddot(p, ref), int_p


def smc_inputs(gains: SMCGains, nominal: Params, meas, ref, int_e, dt, smooth=False,
               att_ff: bool = False):
    """The SMC law: (u1, u2, u3, u4) and the updated error integral.

    Shared by SMC, PFTC and AFTC, which differ in gains, switching law and allocation.
    Written channel by channel on scalars: vmapped over a batch, each quantity is then one
    vector of the batch, where (3,) channel vectors became gathers, transposes and
    concatenates between XLA's kernels. The arithmetic of each channel is unchanged.

    With `att_ff` (the ``smc_ff`` controller) the attitude loop tracks the desired pitch
    and roll with their derivatives along the model (`desired_attitude_rates`):
    ``de = q_d' - q'`` in the surface and ``q_d''`` added to the equivalent control. The
    thesis' law (default) takes them as zero.
    """
    p = nominal
    lam, kp, ks, delta = gains.lam, gains.kp, gains.ks, gains.delta
    th, ph, ps = meas[6], meas[8], meas[10]
    rates = (meas[7], meas[9], meas[11])

    if att_ff:
        u1, att_d, att_d_dot, att_d_ddot, int_p = desired_attitude_rates(
            gains, p, meas, ref, int_e, dt, smooth)
        th_d, ph_d = att_d[0], att_d[1]
        ff_rate = (att_d_dot[0], att_d_dot[1], 0.0)
        ff_acc = (att_d_ddot[0], att_d_ddot[1], 0.0)
    else:
        u1, th_d, ph_d, int_p = _position_loop(
            gains, p, tuple(meas[2 * i] for i in range(3)),
            tuple(meas[2 * i + 1] for i in range(3)), (th, ph, ps),
            tuple(ref.pos[i] for i in range(3)), tuple(ref.vel[i] for i in range(3)),
            tuple(ref.acc[i] for i in range(3)), int_e, dt, smooth)

    # Attitude loop (eq. 4-24): cancel the inertia coupling and the drag, divide by l or c.
    coup = gyro_coupling(p, meas)
    drag_a = (p.dtheta, p.dphi, p.dpsi)
    b_a = (p.l, p.l, p.c)
    int_a, u234 = [], []
    for i, (target, angle) in enumerate(((th_d, th), (ph_d, ph), (ref.psi, ps))):
        c = 3 + i
        e = target - angle
        de = -rates[i] if not att_ff else ff_rate[i] - rates[i]
        int_a.append(int_e[c] + e * dt)
        s_i = de + lam[c] * e + kp[c] * int_a[i]
        sw = switch(s_i, delta[c], smooth)
        acc = -coup[i] + drag_a[i] * rates[i] + lam[c] * de + 2.0 * kp[c] * e
        if att_ff:
            acc = acc + ff_acc[i]
        u234.append(acc / b_a[i] + ks[c] * sw)

    U = jnp.stack([u1, *u234])
    return U, jnp.stack(int_p + int_a)


def _build(att_ff: bool) -> Controller:
    """SMC (``smc``) or SMC with the desired attitude's derivatives (``smc_ff``)."""

    def control(gains: SMCGains, nominal: Params, meas, ref, state: SMCState, t, dt,
                smooth=False):
        U, int_e = smc_inputs(gains, nominal, meas, ref, state.int_e, dt, smooth, att_ff)
        return mixer_inv(nominal, U), SMCState(int_e)

    return Controller(name="smc_ff" if att_ff else "smc", gains_type=SMCGains,
                      default_gains=default_gains, init_state=init_state, control=control,
                      diagnostics=diagnostics)


def diagnostics(state: SMCState) -> dict[str, jnp.ndarray]:
    return {}


CONTROLLER = _build(att_ff=False)
"""SMC of the thesis, eq. 4-24 (registered ``smc``)."""

FF = _build(att_ff=True)
"""SMC with the desired pitch and roll derivatives along the model (registered ``smc_ff``)."""


def make_controller(att_ff: bool = False) -> Controller:
    """The registry's factory: SMC (``smc``) or, with `att_ff`, ``smc_ff``."""
    return FF if att_ff else CONTROLLER
