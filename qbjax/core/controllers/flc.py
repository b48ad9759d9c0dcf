"""Feedback linearization control (thesis §4.1, eq. 4-1..4-11).

Position loop with dynamic extension. The collective u1 cannot reach x, y, z through an
invertible map at the second derivative (its 3x4 input matrix has rank one in u1 and none in
u2, u3), so u1 and its rate become controller states and the outputs are differentiated four
times (eq. 4-5):

    p'''' = F'(X) + G'(X) U',      U' = [u1'', u2, u3],      p = (x, y, z)

With ``a(theta, phi, psi) = (c(phi) s(theta) c(psi) + s(phi) s(psi),
c(phi) s(theta) s(psi) - s(phi) c(psi), c(phi) c(theta))`` the thrust direction of eq. 4-13,
``q = (theta, phi, psi)``, ``J = da/dq`` and ``D = diag(dx, dy, dz)``:

    p''   = u1 a - D p' - g e_z                           (eq. 4-13)
    p'''  = u1' a + u1 J q' - D p''
    p'''' = u1'' a + 2 u1' J q' + u1 (J q'' + (dJ/dt) q') - D p'''

and ``q'' = f(q') + (l u2, l u3, c u4)`` with f the inertia coupling and angular drag
(the gyroscopic term is left out: the controllers do not know Omega, nominally 0). Hence

    G' = [a, l u1 J[:, theta], l u1 J[:, phi]]
    F' = 2 u1' J q' + u1 (J (f + (0, 0, c u4)) + (dJ/dt) q') - D p'''

At psi = 0, G' is the thesis' matrix (THESIS_NOTES, eq. 4-5). The thesis sets psi = 0 in the
position loop; here the measured psi is used, which changes nothing at psi = 0 and keeps the
inversion exact when yaw wanders. u4 comes first, from the yaw channel of the attitude
inversion (eq. 4-9..4-11: G = diag(l, l, c) is invertible, no extension), and its psi'' enters
F'. J q' and (dJ/dt) q' are forward-mode derivatives of `thrust_direction`, not hand algebra.

Measured: position, velocity, attitude and rates. Acceleration and jerk are not measured;
they follow from the model with the controller's own u1, u1' state (and measured angles and
rates), as the extension prescribes. The outer law is, per axis (eq. 4-6..4-8),

    v = p_d'''' + k1 e''' + k2 e'' + k3 e' + k4 e,   e = p_d - p,   U' = G'^-1 (v - F')

so that with an exact model the error obeys ``e'''' + k1 e''' + k2 e'' + k3 e' + k4 e = 0``.
u1 follows from u1'' by two integrations over the control period (exact for u1'' held).

Inversion guard. The columns of G' are orthogonal (a is a unit vector; its theta and phi
derivatives are orthogonal to it and to each other), with squared norms
``1, (l u1 c(phi))^2, (l u1)^2``, so ``det G' = +-l^2 u1^2 c(phi)``: singular at u1 = 0 or
phi = +-90 deg. The controller inverts it column by column, ``U'_j = G'_j . r / |G'_j|^2``,
which equals ``G'^-1 r`` exactly, and floors each squared norm at ``(l u1_floor)^2`` with
u1_floor = g / 4 (the floor SMC uses for its u1 divisor). Where the floor binds (u1 c(phi)
or u1 below g / 4) the tilt inputs are those of a vehicle with thrust g / 4: finite and
bounded by the error, never NaN or inf. Such control periods are counted in
``diagnostics()["guarded_steps"]``. The u1 state is kept in [0, 4 F_max / m] (what the
rotors can give); where it is clipped its rate is zeroed so the extension does not wind up,
and ``u1_clipped_steps`` counts those periods.

Ground and take-off. The u1 state starts at g (hover, m g of thrust) with zero rate, so on
the ground at rest with the reference at the pad the model's acceleration and jerk are zero,
v - F' = 0 and the commands are the hover forces. The rotors spin up through their lag
while the ground carries the weight; the z reference leaves the pad at 0.5 s, when the
rotors are within 0.1 % of hover thrust, and the loop raises u1 through u1''. While the
vehicle sits on the ground the model's z'' = u1 c c - g disagrees with the truth (zero) only
if u1 exceeds hover: then the climb starts at once, so no error integrates on the ground.

Default gains (pole placement with time-scale separation, like smc.py). x and y:
``(s + 1)^2 (s + 4)^2`` — the slow pair is the position response, the fast pair plays the
attitude loop's part; 4 rad/s stays well below the 15 rad/s rotor lag, which the controller
does not model: with the lag the closed loop's slow poles move to -0.93 and -1.12 and the fast
pair to -5.3 +- 8.3j (still damped, zeta = 0.54). z: ``(s + 2)^2 (s + 4)^2``, faster because
u1 acts on z without an attitude in between (with the lag: -1.2, -1.6 +- 2.0j, -8.9, -13.7).
Yaw: ``(s + 2)^2``, as SMC's yaw.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.controllers.base import Controller, gyro_coupling
from qbjax.core.params import Params
from qbjax.core.plant import mixer_inv, row_sum

U1_FLOOR_G = 0.25  # u1 floor of the guarded inversion, as a fraction of g


def poly_gains(poles) -> jnp.ndarray:
    """Coefficients (k1, .., kn) of ``prod(s - pole)`` for real poles, highest power first.

    Args:
        poles: sequence of real poles (negative for a stable loop).

    Returns:
        (n,) coefficients of ``s^n + k1 s^(n-1) + ... + kn``.

    Example:
        >>> poly_gains([-1.0, -1.0, -4.0, -4.0]).tolist()
        [10.0, 33.0, 40.0, 16.0]
    """
    c = jnp.array([1.0])
    for p in poles:
        c = jnp.convolve(c, jnp.array([1.0, -float(p)]))
    return c[1:]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FLCGains:
    """Feedback-linearization gains.

    Attributes:
        k: (3, 4) rows x, y, z; columns (k1, k2, k3, k4) of the error polynomial
            ``s^4 + k1 s^3 + k2 s^2 + k3 s + k4`` [1/s, 1/s^2, 1/s^3, 1/s^4].
        k_psi: (2,) yaw gains of ``s^2 + k_psi1 s + k_psi2`` [1/s, 1/s^2].
    """

    k: jax.Array
    k_psi: jax.Array


def default_gains() -> FLCGains:
    xy = poly_gains([-1.0, -1.0, -4.0, -4.0])
    z = poly_gains([-2.0, -2.0, -4.0, -4.0])
    return FLCGains(k=jnp.stack([xy, xy, z]), k_psi=poly_gains([-2.0, -2.0]))


class FLCState(NamedTuple):
    """The dynamic extension and the guard counters (all scalars).

    Attributes:
        u1: collective thrust per unit mass [m/s^2].
        u1dot: its rate [m/s^3].
        guarded: control periods in which the inversion guard bound.
        clipped: control periods in which the u1 state hit its limits.
    """

    u1: jnp.ndarray
    u1dot: jnp.ndarray
    guarded: jnp.ndarray
    clipped: jnp.ndarray


def init_state(gains: FLCGains, nominal: Params) -> FLCState:
    """The extension at hover (u1 = g, i.e. m g of thrust, no rate), counters at zero."""
    dtype = jnp.result_type(nominal.m, jnp.float32)
    z = jnp.zeros((), dtype)
    return FLCState(u1=jnp.asarray(nominal.g, dtype), u1dot=z, guarded=z, clipped=z)


def thrust_direction(q: jnp.ndarray) -> jnp.ndarray:
    """Unit thrust direction a(theta, phi, psi) of eq. 4-13 (earth frame), q = (th, ph, ps)."""
    th, ph, ps = q[0], q[1], q[2]
    sth, cth = jnp.sin(th), jnp.cos(th)
    sph, cph = jnp.sin(ph), jnp.cos(ph)
    sps, cps = jnp.sin(ps), jnp.cos(ps)
    return jnp.stack([cph * sth * cps + sph * sps, cph * sth * sps - sph * cps, cph * cth])


def extension_model(nominal: Params, meas: jnp.ndarray, u1, u1dot, u4):
    """Model derivatives of the position for the measured state and the extension's u1, u1'.

    Args:
        nominal: controller model.
        meas: (12,) measured rigid-body state.
        u1, u1dot: the extension's thrust per unit mass [m/s^2] and its rate [m/s^3].
        u4: the yaw input already chosen [1/s^2 per unit c] (its psi'' enters F').

    Returns:
        ``(acc, jerk, Fp, Gp)``: model acceleration (3,) and jerk (3,) of (x, y, z), and the
        drift F' (3,) and input matrix G' (3, 3) of ``p'''' = F' + G' [u1'', u2, u3]``.
    """
    p = nominal
    vel = meas[jnp.array([1, 3, 5])]
    q = meas[jnp.array([6, 8, 10])]
    qd = meas[jnp.array([7, 9, 11])]
    D = jnp.stack([p.dx, p.dy, p.dz])
    ez = jnp.array([0.0, 0.0, 1.0], q.dtype)

    a = thrust_direction(q)
    J = jax.jacfwd(thrust_direction)(q)  # (3, 3) da/dq
    a_dot = J @ qd
    # (dJ/dt) q' = d/dq (J q') . q', second directional derivative along the rates.
    Jdot_qd = jax.jvp(lambda qq: jax.jvp(thrust_direction, (qq,), (qd,))[1], (q,), (qd,))[1]

    acc = u1 * a - D * vel - p.g * ez
    jerk = u1dot * a + u1 * a_dot - D * acc
    drag_a = jnp.stack([p.dtheta, p.dphi, p.dpsi])
    f_q = gyro_coupling(p, meas) - drag_a * qd  # q'' without u2, u3 (Omega unknown: 0)
    f_q = f_q.at[2].add(p.c * u4)  # yaw is chosen first; its psi'' is known here
    Fp = 2.0 * u1dot * a_dot + u1 * (J @ f_q + Jdot_qd) - D * jerk
    Gp = jnp.stack([a, p.l * u1 * J[:, 0], p.l * u1 * J[:, 1]], axis=1)
    return acc, jerk, Fp, Gp


def guarded_solve(Gp: jnp.ndarray, r: jnp.ndarray, n_floor):
    """``G'^-1 r`` for the orthogonal-column G', each squared column norm floored.

    Args:
        Gp: (3, 3) input matrix with orthogonal columns.
        r: (3,) right-hand side ``v - F'``.
        n_floor: floor on the squared norms of the 2nd and 3rd columns.

    Returns:
        ``(U', guarded)``: the solution (3,) and whether any floor bound.
    """
    n = row_sum(Gp * Gp)  # (1, (l u1 c phi)^2, (l u1)^2)
    floor = jnp.stack([jnp.zeros_like(n_floor), n_floor, n_floor])
    n_safe = jnp.maximum(n, floor)
    return (Gp.T @ r) / n_safe, jnp.any(n < floor)


def flc_inputs(gains: FLCGains, nominal: Params, meas, ref, state: FLCState):
    """The FLC law: ``(U, u1ddot, guarded)`` with U = (u1, u2, u3, u4) for this period."""
    p = nominal
    pos = meas[jnp.array([0, 2, 4])]
    vel = meas[jnp.array([1, 3, 5])]
    ps, psd = meas[10], meas[11]
    u1, u1dot = state.u1, state.u1dot

    # Yaw (eq. 4-9..4-11): psi'' = f_psi + c u4, psi_d' = psi_d'' = 0 on the square.
    coup = gyro_coupling(p, meas)
    v_psi = gains.k_psi[0] * (0.0 - psd) + gains.k_psi[1] * (ref.psi - ps)
    u4 = (v_psi - coup[2] + p.dpsi * psd) / p.c

    # Position (eq. 4-5..4-8) with the dynamic extension.
    acc, jerk, Fp, Gp = extension_model(p, meas, u1, u1dot, u4)
    k = gains.k
    e = ref.pos - pos
    v = (ref.snap + k[:, 0] * (ref.jerk - jerk) + k[:, 1] * (ref.acc - acc)
         + k[:, 2] * (ref.vel - vel) + k[:, 3] * e)
    n_floor = (p.l * U1_FLOOR_G * p.g) ** 2
    Up, guarded = guarded_solve(Gp, v - Fp, n_floor)
    U = jnp.stack([u1, Up[1], Up[2], u4])
    return U, Up[0], guarded


def control(gains: FLCGains, nominal: Params, meas, ref, state: FLCState, t, dt, smooth=False):
    """One FLC period: rotor force commands (4,) [N] and the advanced extension.

    `smooth` is accepted for the common interface; the law has no switching to smooth.
    """
    U, u1dd, guarded = flc_inputs(gains, nominal, meas, ref, state)
    # Two integrations of u1'' held over the period, then the rotors' range (anti-windup).
    u1_new = state.u1 + dt * state.u1dot + 0.5 * dt * dt * u1dd
    u1dot_new = state.u1dot + dt * u1dd
    u1_max = 4.0 * nominal.F_max / nominal.m
    clipped = (u1_new < 0.0) | (u1_new > u1_max)
    u1_new = jnp.clip(u1_new, 0.0, u1_max)
    u1dot_new = jnp.where(clipped, 0.0, u1dot_new)
    one = jnp.ones_like(state.guarded)
    new = FLCState(
        u1=u1_new,
        u1dot=u1dot_new,
        guarded=state.guarded + jnp.where(guarded, one, 0.0),
        clipped=state.clipped + jnp.where(clipped, one, 0.0),
    )
    return mixer_inv(nominal, U), new


def diagnostics(state: FLCState) -> dict[str, jnp.ndarray]:
    """Guard counters: periods with a floored inversion and with a clipped u1 state."""
    return {"guarded_steps": state.guarded, "u1_clipped_steps": state.clipped}


CONTROLLER = Controller(
    name="flc",
    gains_type=FLCGains,
    default_gains=default_gains,
    init_state=init_state,
    control=control,
    diagnostics=diagnostics,
)
