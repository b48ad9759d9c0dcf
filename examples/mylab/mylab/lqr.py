"""LQR position and attitude control of the Qball-X4, written against qbjax's protocol.

Each of the six channels (x, y, z, pitch, roll, yaw) is treated as a double integrator
``e'' = v`` of its tracking error, the plant's couplings left to the feedback. For the
cost ``int q_pos e^2 + q_vel e'^2 + v^2 dt`` the Riccati equation of a double integrator
has a closed form, so the optimal state feedback ``v = -k_p e - k_d e'`` is

    k_p = sqrt(q_pos),    k_d = sqrt(q_vel + 2 sqrt(q_pos)),

computed inside the control law from the weights, which are the gains (so that `jax.grad`
and `qbjax tune` act on the LQR weights, not on the feedback gains). An integral of each
error (gain ``ki``) removes the steady error a rotor fault or a mass error leaves.

The position loop gives the thrust acceleration u1 and the virtual inputs ux, uy, turned
into the pitch and roll demands by `qbjax.core.controllers.base.desired_attitude`; the attitude
loop's angular accelerations are divided by the input gains (l for pitch and roll, c for
yaw) and the mixer inverse gives the rotor forces.

Default gains: ``q_pos = 9 w^4``, ``q_vel = 3 w^2`` and ``ki = w^3`` (``k_p = 3 w^2``,
``k_d = 3 w``) put the three poles of each loop with its integral at ``s = -w``: w = 1 rad/s
for x and y, 2 for z, 5 for pitch and roll (a third of the 15 rad/s rotor lag the design
ignores), 2 for yaw. A 15 % loss of one rotor (0.1 N m of roll torque, 3.5 rad/s^2) then
tilts the vehicle by 0.05 rad before the integral takes it up.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.controllers.base import Controller, desired_attitude, gyro_coupling
from qbjax.core.plant import mixer_inv

TILT_MAX = 0.5  # rad; largest pitch or roll the position loop asks for
_W = (1.0, 1.0, 2.0, 5.0, 5.0, 2.0)  # closed-loop bandwidth of each channel [rad/s]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LQRGains:
    """LQR weights per channel (x, y, z, theta, phi, psi), each (6,).

    Attributes:
        q_pos: weight of the squared error (the input weight is 1).
        q_vel: weight of the squared error rate.
        ki: integral gain [1/s^3 in the channel's acceleration units].
    """

    q_pos: jax.Array
    q_vel: jax.Array
    ki: jax.Array


def default_gains() -> LQRGains:
    w = jnp.asarray(_W)
    return LQRGains(q_pos=9.0 * w**4, q_vel=3.0 * w**2, ki=w**3)


class LQRState(NamedTuple):
    int_e: jax.Array  # (6,) integral of each channel's error


def init_state(gains: LQRGains, nominal) -> LQRState:
    return LQRState(jnp.zeros(6, jnp.result_type(nominal.m, jnp.float32)))


def feedback(gains: LQRGains):
    """(k_p, k_d) of the double-integrator LQR (module docstring)."""
    kp = jnp.sqrt(gains.q_pos)
    return kp, jnp.sqrt(gains.q_vel + 2.0 * kp)


def control(gains: LQRGains, nominal, meas, ref, state: LQRState, t, dt):
    p = nominal
    kp, kd = feedback(gains)
    ki = gains.ki
    int_e = []
    acc = []
    for i in range(3):  # position loop: x, y, z
        e = ref.pos[i] - meas[2 * i]
        de = ref.vel[i] - meas[2 * i + 1]
        int_e.append(state.int_e[i] + e * dt)
        acc.append(ref.acc[i] + kp[i] * e + kd[i] * de + ki[i] * int_e[i])
    th, ph, ps = meas[6], meas[8], meas[10]
    tilt = jnp.maximum(jnp.cos(th) * jnp.cos(ph), 0.5)
    u1 = jnp.maximum((acc[2] + p.g) / tilt, 0.0)
    u1_div = jnp.maximum(u1, 0.25 * p.g)
    th_d, ph_d = desired_attitude(acc[0] / u1_div, acc[1] / u1_div, ps, TILT_MAX)

    coup = gyro_coupling(p, meas)
    b = (p.l, p.l, p.c)
    u = []
    for j, (target, angle, rate) in enumerate(((th_d, th, meas[7]), (ph_d, ph, meas[9]),
                                               (ref.psi, ps, meas[11]))):
        c = 3 + j
        e = target - angle
        int_e.append(state.int_e[c] + e * dt)
        u.append((-coup[j] + kp[c] * e - kd[c] * rate + ki[c] * int_e[c]) / b[j])
    F = mixer_inv(p, jnp.stack([u1, *u]))
    return F, LQRState(jnp.stack(int_e))


def diagnostics(state: LQRState) -> dict[str, jax.Array]:
    return {}


CONTROLLER = Controller(
    name="mylab_lqr",
    gains_type=LQRGains,
    default_gains=default_gains,
    init_state=init_state,
    control=control,
    diagnostics=diagnostics,
)
