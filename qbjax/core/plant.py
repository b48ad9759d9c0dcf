"""The Qball-X4 plant: rigid body (thesis eq. 4-13), rotor lags (eq. 3-7), mixer (eq. 5-7).

State layout (16,): ``[x, xd, y, yd, z, zd, theta, thetad, phi, phid, psi, psid, F1..F4]`` —
earth-frame position and velocity, pitch, roll, yaw and their rates, then the force each
rotor delivers before any loss of effectiveness [N]. The first 12 entries are what the
sensors measure.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core.params import Params

# Indices into the state vector, named as in the thesis.
X, XD, Y, YD, Z, ZD, TH, THD, PH, PHD, PS, PSD = range(12)
F_SLICE = slice(12, 16)
N_RIGID = 12
N_STATE = 16
# Strided slices (rows x, y, z and their rates), not index arrays: indexing with them is a
# static slice, and no JAX array is built at import (that would start the JAX backend,
# which must wait for `jax.distributed.initialize()` and the CPU device count).
POS = slice(X, Z + 1, 2)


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


def _columns(v, batch: tuple[int, ...]) -> jnp.ndarray:
    """A (n,) vector as (n, 1, ...) so that it broadcasts against (n, *batch)."""
    v = jnp.asarray(v)
    if v.ndim == 1 and batch:
        return v.reshape(v.shape + (1,) * len(batch))
    return v


_F32 = np.float32
# Cephes sinf/cosf: pi/4 in three parts for an exact-enough reduction, minimax polynomials
# of sin and cos on [-pi/4, pi/4].
_DP = (_F32(0.78515625), _F32(2.4187564849853515625e-4), _F32(3.77489497744594108e-8))
_SIN = (_F32(-1.9515295891e-4), _F32(8.3321608736e-3), _F32(-1.6666654611e-1))
_COS = (_F32(2.443315711809948e-5), _F32(-1.388731625493765e-3), _F32(4.166664568298827e-2))


def sincos(a: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """sin(a), cos(a) together; in float32 by polynomials that XLA vectorises.

    XLA on the CPU calls the C library's scalar sinf/cosf, one element at a time (about
    2.5 ns each; the plant needs six per RK4 stage), while the same reduction and
    polynomials written as array arithmetic run as SIMD code at a fraction of that. In
    float32 the result is within 1.5 ulp of the exact value for |a| <= 10 rad, the range
    of the angles the plant and the controllers pass (the C library's 0.5 ulp is not needed
    below the float32 rounding of the state itself). Beyond, the reduction's absolute error
    grows with |a|: about 14 ulp near 50-100 rad, 1e3 ulp near 8,000 rad. Other dtypes use
    `jnp.sin` and `jnp.cos`.
    """
    a = jnp.asarray(a)
    if a.dtype != jnp.float32:
        return jnp.sin(a), jnp.cos(a)
    x = jnp.abs(a)
    j = jnp.floor((x * _F32(4.0 / np.pi) + _F32(1.0)) * _F32(0.5)) * _F32(2.0)  # even octant
    z = ((x - j * _DP[0]) - j * _DP[1]) - j * _DP[2]  # x - j pi/4, in [-pi/4, pi/4]
    zz = z * z
    s = ((_SIN[0] * zz + _SIN[1]) * zz + _SIN[2]) * zz * z + z
    c = ((_COS[0] * zz + _COS[1]) * zz + _COS[2]) * zz * zz - _F32(0.5) * zz + _F32(1.0)
    q = j - _F32(8.0) * jnp.floor(j * _F32(0.125))  # octant 0, 2, 4 or 6
    swap = (q == 2.0) | (q == 6.0)
    s, c = jnp.where(swap, c, s), jnp.where(swap, s, c)
    s = jnp.where((q >= 4.0) != (a < 0.0), -s, s)
    c = jnp.where((q == 2.0) | (q == 4.0), -c, c)
    return s, c


def computed_once(*arrays):
    """The arrays (one dtype), unchanged, but computed once, into one buffer.

    XLA's CPU fusion copies cheap producers into every kernel that reads them, so a value
    of many readers (a controller's desired attitude, the plant's held inputs) is
    re-derived in each, and a dynamic-slice of a time block's arrays inside those kernels
    also keeps their loops from vectorising. An `optimization_barrier` alone does not stop
    this (it is expanded before fusion); a concatenate behind one becomes a kernel of its
    own, read by the others.
    """
    flat = [jnp.reshape(a, (-1,)) for a in arrays]
    joined = jax.lax.optimization_barrier(jnp.concatenate(flat))
    out, i = [], 0
    for a, f in zip(arrays, flat, strict=True):
        out.append(jnp.reshape(joined[i: i + f.shape[0]], jnp.shape(a)))
        i += f.shape[0]
    return tuple(out)


def row_sum(x: jnp.ndarray) -> jnp.ndarray:
    """``x.sum(axis=0)``, written as adds in row order: the same in every column at every
    batch size.

    Above about a thousand columns XLA's CPU backend hands a reduction over the leading axis
    of a batch-last array to a library kernel (a ``ynn_fusion``) whose rounding differs from
    its own loop's, so a rollout's error norm and effort moved by an ulp with the size of the
    batch it flew in. Elementwise adds are never handed over.
    """
    total = x[0]
    for i in range(1, x.shape[0]):
        total = total + x[i]
    return total


GROUND_RHO_MAX = 0.5
"""Cap of R / (4 z_r) in `ground_effect`: z_r >= R / 2, so the factor stays <= 4/3."""
GROUND_Z_MIN = 1e-3  # m: floor of the rotor height (finite even for a zero offset)


def ground_effect(z: jnp.ndarray, radius: jnp.ndarray, height: jnp.ndarray) -> jnp.ndarray:
    """Thrust in ground effect over thrust out of it (Cheeseman and Bennett, 1955).

    T_IGE / T_OGE = 1 / (1 - (R / (4 z_r))^2), with z_r = z + height the height of the
    rotor plane above the ground (z = 0 is the vehicle resting on its landing gear, so
    `height` is the rotor plane's height when landed). The formula diverges at
    z_r = R / 4; ``R / (4 z_r)`` is capped at `GROUND_RHO_MAX` = 1/2 (z_r >= R / 2, where
    the image-rotor model stops applying), so the factor lies in [1, 4/3] and stays finite
    at touchdown. One factor for all four rotors: the tilt's effect on each rotor's height
    (l sin(theta) <= 4 cm at the square's tilts) is left out. ``radius = 0`` gives exactly 1.

    Args:
        z: height of the vehicle [m] (any shape, broadcast against the others).
        radius: rotor radius R [m].
        height: rotor-plane height above the ground when landed [m].
    """
    zr = jnp.maximum(z + height, GROUND_Z_MIN)
    rho = jnp.minimum(radius / (4.0 * zr), GROUND_RHO_MAX)
    return 1.0 / (1.0 - rho * rho)


def vector_field(
    state: jnp.ndarray,
    F_cmd: jnp.ndarray,
    p: Params,
    eff: jnp.ndarray,
    Omega: jnp.ndarray | float = 0.0,
    wind: jnp.ndarray | float = 0.0,
    torque: jnp.ndarray | None = None,
    ground: tuple[jnp.ndarray, jnp.ndarray] | None = None,
) -> jnp.ndarray:
    """Time derivative of the 16-state plant (thesis eq. 4-13 with eq. 3-7 actuators).

    Every argument may carry trailing batch axes, shared by all of them: a state of shape
    (16, B) with parameters of shape (B,), commands (4, B), eff (4, B) and wind (3, B) is B
    vehicles at once, with the batch as the fastest-varying axis (what the batched rollout
    uses, so that each state component is a contiguous vector). Vectors without the batch
    axes, e.g. eff (4,), broadcast.

    Args:
        state: (16, ...) plant state, see the module docstring.
        F_cmd: (4, ...) saturated force command of each rotor, Ka * PWM [N].
        p: the true (sampled) parameters, scalars or (...).
        eff: (4, ...) effectiveness of each rotor, 1 - k_i (1 healthy, 0 lost).
        Omega: net rotor speed Omega1 + Omega2 - Omega3 - Omega4 of the gyroscopic term [rad/s].
        wind: (3, ...) external acceleration from wind [m/s^2], earth frame.
        torque: (3, ...) external angular acceleration on pitch, roll and yaw [rad/s^2]
            (turbulence), or None for none (the same program as before the term existed).
        ground: ``(radius, height)`` of `ground_effect` [m], or None for no ground effect.

    Returns:
        (16, ...) d state / dt.
    """
    xd, yd, zd = state[XD], state[YD], state[ZD]
    th, thd = state[TH], state[THD]
    ph, phd = state[PH], state[PHD]
    ps, psd = state[PS], state[PSD]
    F_lag = state[F_SLICE]
    batch = state.shape[1:]
    eff = _columns(eff, batch)
    F_cmd = _columns(F_cmd, batch)

    F = eff * F_lag  # forces actually delivered
    if ground is not None:
        F = F * ground_effect(state[Z], *ground)
    u1 = (F[0] + F[1] + F[2] + F[3]) / p.m
    s, c = sincos(jnp.stack([th, ph, ps]))
    # XLA counts the sin/cos polynomials as cheap and re-derives them inside the kernel of
    # each translational row that uses them (three times per RK4 stage); the barrier has
    # them computed once. Values are unchanged. (`computed_once` does the same through a
    # flattened buffer; here that measured 5-7 % slower at batch 1,000.)
    sth, sph, sps, cth, cph, cps = jax.lax.optimization_barrier(jnp.concatenate([s, c]))
    wind = jnp.broadcast_to(_columns(jnp.asarray(wind, state.dtype), batch), (3, *batch))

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
    if torque is not None:
        torque = jnp.broadcast_to(_columns(jnp.asarray(torque, state.dtype), batch), (3, *batch))
        thdd, phdd, psdd = thdd + torque[0], phdd + torque[1], psdd + torque[2]
    F_dot = p.omega_act * (F_cmd - F_lag)  # eq. 3-7: F = Ka w/(s + w) W

    # The six rates are one strided slice of the state and the six accelerations one stack,
    # interleaved by a reshape: XLA then builds each RK4 stage in a few (16, ...) kernels
    # instead of one kernel per row (81 kernels per SMC control period instead of 179; at
    # batch 100 on one device 1.3x as fast). Values are unchanged.
    rates = state[XD:N_RIGID:2]  # (6, ...) xd, yd, zd, thd, phd, psd
    accels = jnp.stack([xdd, ydd, zdd, thdd, phdd, psdd])
    rigid = jnp.stack([rates, accels], axis=1).reshape((N_RIGID, *batch))
    return jnp.concatenate([rigid, F_dot])


def ground_contact(state: jnp.ndarray) -> jnp.ndarray:
    """Project a state (16, ...) that sank below the ground back onto it.

    The landing gear sits flat on level ground: below z = 0 the vehicle is put back at z = 0
    and the ground takes its downward speed, its horizontal speed (friction) and its tilt and
    tilt rates. Lift-off happens by itself once thrust exceeds weight.
    """
    below = state[Z] < 0.0
    on = _columns(jnp.array([0, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0, 1] + [0] * 4, dtype=bool),
                  state.shape[1:])
    grounded = jnp.where(on, 0.0, state)
    grounded = grounded.at[ZD].set(jnp.maximum(state[ZD], 0.0))
    return jnp.where(below, grounded, state)


def hover_state(p: Params, z: float = 1.0, dtype=jnp.float32) -> jnp.ndarray:
    """The hover equilibrium at height z: at rest, every rotor at m g / 4 (no drag needed)."""
    s = jnp.zeros(N_STATE, dtype)
    s = s.at[Z].set(z)
    return s.at[F_SLICE].set(p.m * p.g / 4.0)
