"""The Qball-X4 plant: rigid body (thesis eq. 4-13), rotor lags (eq. 3-7), mixer (eq. 5-7).

State layout (16,): ``[x, xd, y, yd, z, zd, theta, thetad, phi, phid, psi, psid, F1..F4]`` —
earth-frame position and velocity, pitch, roll, yaw and their rates, then the force each
rotor delivers before any loss of effectiveness [N]. The first 12 entries are what the
sensors measure.
"""

from __future__ import annotations

import jax.numpy as jnp

from qbjax.params import Params

# Indices into the state vector, named as in the thesis.
X, XD, Y, YD, Z, ZD, TH, THD, PH, PHD, PS, PSD = range(12)
F_SLICE = slice(12, 16)
N_RIGID = 12
N_STATE = 16
POS = jnp.array([X, Y, Z])
VEL = jnp.array([XD, YD, ZD])


def mixer(p: Params, F: jnp.ndarray) -> jnp.ndarray:
    """U = Gamma F (thesis eq. 5-7): rotor forces (..., 4) [N] to (u1, u2, u3, u4).

    u1 = sum(F)/m, u2 = (F1 - F2)/Jx, u3 = (F3 - F4)/Jy, u4 = (F1 + F2 - F3 - F4)/Jz.
    """
    F1, F2, F3, F4 = F[..., 0], F[..., 1], F[..., 2], F[..., 3]
    return jnp.stack(
        [
            (F1 + F2 + F3 + F4) / p.m,
            (F1 - F2) / p.Jx,
            (F3 - F4) / p.Jy,
            (F1 + F2 - F3 - F4) / p.Jz,
        ],
        axis=-1,
    )


def mixer_inv(p: Params, U: jnp.ndarray) -> jnp.ndarray:
    """F = Gamma^-1 U, the exact inverse of `mixer` (solved by hand, no matrix solve)."""
    u1, u2, u3, u4 = U[..., 0], U[..., 1], U[..., 2], U[..., 3]
    s12 = 0.5 * (p.m * u1 + p.Jz * u4)  # F1 + F2
    s34 = 0.5 * (p.m * u1 - p.Jz * u4)  # F3 + F4
    d12 = p.Jx * u2  # F1 - F2
    d34 = p.Jy * u3  # F3 - F4
    return jnp.stack(
        [0.5 * (s12 + d12), 0.5 * (s12 - d12), 0.5 * (s34 + d34), 0.5 * (s34 - d34)], axis=-1
    )


def saturate(p: Params, F_cmd: jnp.ndarray) -> jnp.ndarray:
    """Per-rotor thrust limits: a rotor pushes, it cannot pull, and at most F_max."""
    return jnp.clip(F_cmd, 0.0, p.F_max)


def vector_field(
    state: jnp.ndarray,
    F_cmd: jnp.ndarray,
    p: Params,
    eff: jnp.ndarray,
    Omega: jnp.ndarray | float = 0.0,
    wind: jnp.ndarray | float = 0.0,
) -> jnp.ndarray:
    """Time derivative of the 16-state plant (thesis eq. 4-13 with eq. 3-7 actuators).

    Args:
        state: (16,) plant state, see the module docstring.
        F_cmd: (4,) saturated force command of each rotor, Ka * PWM [N].
        p: the true (sampled) parameters.
        eff: (4,) effectiveness of each rotor, 1 - k_i (1 healthy, 0 lost).
        Omega: net rotor speed Omega1 + Omega2 - Omega3 - Omega4 of the gyroscopic term [rad/s].
        wind: (3,) external acceleration from wind [m/s^2], earth frame.

    Returns:
        (16,) d state / dt.
    """
    xd, yd, zd = state[XD], state[YD], state[ZD]
    th, thd = state[TH], state[THD]
    ph, phd = state[PH], state[PHD]
    ps, psd = state[PS], state[PSD]
    F_lag = state[F_SLICE]

    F = eff * F_lag  # forces actually delivered
    u1 = (F[0] + F[1] + F[2] + F[3]) / p.m
    sth, cth = jnp.sin(th), jnp.cos(th)
    sph, cph = jnp.sin(ph), jnp.cos(ph)
    sps, cps = jnp.sin(ps), jnp.cos(ps)
    wind = jnp.broadcast_to(jnp.asarray(wind, state.dtype), (3,))

    xdd = u1 * (cph * sth * cps + sph * sps) - p.dx * xd + wind[0]
    ydd = u1 * (cph * sth * sps - sph * cps) - p.dy * yd + wind[1]
    zdd = u1 * cph * cth - p.g - p.dz * zd + wind[2]
    thdd = (
        (p.Jy - p.Jz) / p.Jx * phd * psd
        + p.l * (F[0] - F[1]) / p.Jx
        - p.Jr / p.Jx * phd * Omega
        - p.dtheta * thd
    )
    phdd = (
        (p.Jz - p.Jx) / p.Jy * thd * psd
        + p.l * (F[2] - F[3]) / p.Jy
        + p.Jr / p.Jy * thd * Omega
        - p.dphi * phd
    )
    psdd = (
        (p.Jx - p.Jy) / p.Jz * thd * phd
        + p.c * (F[0] + F[1] - F[2] - F[3]) / p.Jz
        - p.dpsi * psd
    )
    F_dot = p.omega_act * (F_cmd - F_lag)  # eq. 3-7: F = Ka w/(s + w) W

    return jnp.concatenate(
        [
            jnp.stack([xd, xdd, yd, ydd, zd, zdd, thd, thdd, phd, phdd, psd, psdd]),
            F_dot,
        ]
    )


def ground_contact(state: jnp.ndarray) -> jnp.ndarray:
    """Project a state that sank below the ground back onto it.

    The landing gear sits flat on level ground: below z = 0 the vehicle is put back at z = 0
    and the ground takes its downward speed, its horizontal speed (friction) and its tilt and
    tilt rates. Lift-off happens by itself once thrust exceeds weight.
    """
    below = state[Z] < 0.0
    on = jnp.array([0, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0, 1] + [0] * 4, dtype=bool)
    grounded = jnp.where(on, 0.0, state)
    grounded = grounded.at[ZD].set(jnp.maximum(state[ZD], 0.0))
    return jnp.where(below, grounded, state)


def hover_state(p: Params, z: float = 1.0, dtype=jnp.float32) -> jnp.ndarray:
    """The hover equilibrium at height z: at rest, every rotor at m g / 4 (no drag needed)."""
    s = jnp.zeros(N_STATE, dtype)
    s = s.at[Z].set(z)
    return s.at[F_SLICE].set(p.m * p.g / 4.0)
