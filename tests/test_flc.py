"""Feedback linearization (thesis §4.1): model, hover, square, guard, linear error dynamics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import QUICK_COMPILE
from scipy.linalg import expm

from qbjax.core import plant
from qbjax.core.controllers import flc, get_controller
from qbjax.core.integrators import rk4
from qbjax.core.params import hover_force, nominal_params
from qbjax.core.reference import Square, reference
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows, rollout_one
from qbjax.core.scenario import make_scenario, stack

FLC = get_controller("flc")
DTC = 0.005  # control period of the default SimConfig [s]


def closed_loop(ctrl, gains, nominal, truth, x0, sq, t0, n):
    """Plant + controller from a full 16-state x0 (rotor forces included), n periods.

    The rollout always starts with the rotors at 0 N; hover and small-error tests need the
    rotors already at their steady forces, so they use this loop (same 200 Hz control, two
    2.5 ms RK4 substeps, ground contact). Returns the measured states (n, 12), the commands
    (n, 4), the reference positions (n, 3) and the final controller state.
    """

    def step(carry, k):
        x, cs = carry
        t = t0 + k * DTC
        ref = reference(t, sq)
        F, cs = ctrl.control(gains, nominal, x[:12], ref, cs, t, DTC)
        Fs = plant.saturate(truth, F)
        x_new = x
        for _ in range(2):
            x_new = plant.ground_contact(
                rk4(plant.vector_field, x_new, DTC / 2, Fs, truth, jnp.ones(4)))
        return (x_new, cs), (x[:12], F, ref.pos)

    run = jax.jit(lambda: jax.lax.scan(step, (x0, ctrl.init_state(gains, nominal)),
                                       jnp.arange(n)))
    (_, cs), (meas, F, refp) = run()
    return np.asarray(meas), np.asarray(F), np.asarray(refp), cs


def _thesis_gprime(th, ph, u1, l):
    """G' of THESIS_NOTES (eq. 4-5, psi = 0), typed out independently."""
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    return np.array([
        [st * cp, l * u1 * ct * cp, -l * u1 * st * sp],
        [-sp, 0.0, -l * u1 * cp],
        [ct * cp, -l * u1 * st * cp, -l * u1 * ct * sp],
    ])


def test_gprime_is_the_thesis_matrix_at_zero_yaw():
    p = nominal_params()
    meas = jnp.zeros(12).at[6].set(0.3).at[8].set(-0.2).at[7].set(0.4).at[9].set(-0.1)
    _, _, _, Gp = flc.extension_model(p, meas, 8.0, 0.5, 0.0)
    np.testing.assert_allclose(np.asarray(Gp), _thesis_gprime(0.3, -0.2, 8.0, 0.2), atol=1e-6)


def test_guarded_solve_is_the_exact_inverse_when_well_conditioned():
    p = nominal_params()
    meas = jnp.zeros(12).at[6].set(0.3).at[8].set(-0.2).at[10].set(0.7)
    _, _, _, Gp = flc.extension_model(p, meas, 9.0, 0.0, 0.0)
    r = jnp.array([0.3, -1.2, 0.8])
    U, guarded = flc.guarded_solve(Gp, r, (p.l * 0.25 * p.g) ** 2)
    np.testing.assert_allclose(np.asarray(U), np.linalg.solve(np.asarray(Gp), np.asarray(r)),
                               rtol=1e-5)
    assert not bool(guarded)


def _extended_field(p, s, inputs):
    """Eq. 4-13 with the dynamic extension, state (pos, vel, q, qd, u1, u1dot).

    Written from THESIS_NOTES term by term (not from the controller's code).
    """
    x, y, z, xd, yd, zd, th, ph, ps, thd, phd, psd, u1, u1d = s
    u1dd, u2, u3, u4 = inputs
    st, ct, sp, cp, ss, cs = (jnp.sin(th), jnp.cos(th), jnp.sin(ph), jnp.cos(ph),
                              jnp.sin(ps), jnp.cos(ps))
    xdd = u1 * (cp * st * cs + sp * ss) - p.dx * xd
    ydd = u1 * (cp * st * ss - sp * cs) - p.dy * yd
    zdd = u1 * cp * ct - p.g - p.dz * zd
    thdd = (p.Jy - p.Jz) / p.Jx * phd * psd + p.l * u2 - p.dtheta * thd
    phdd = (p.Jz - p.Jx) / p.Jy * thd * psd + p.l * u3 - p.dphi * phd
    psdd = (p.Jx - p.Jy) / p.Jz * thd * phd + p.c * u4 - p.dpsi * psd
    return jnp.stack([xd, yd, zd, xdd, ydd, zdd, thd, phd, psd, thdd, phdd, psdd, u1d, u1dd])


def test_extension_model_is_the_fourth_derivative_of_position():
    """F' + G' U' equals the 4th Lie derivative of position along eq. 4-13 (drag, yaw on)."""
    p = nominal_params(drag=True).replace(dx=0.3, dy=0.2, dz=0.4, dtheta=0.3, dphi=0.2,
                                          dpsi=0.1)
    pos, vel = jnp.array([0.1, -0.2, 0.5]), jnp.array([0.3, -0.1, 0.2])
    q, qd = jnp.array([0.2, -0.15, 0.4]), jnp.array([0.5, -0.3, 0.2])
    u1, u1d = 10.5, 0.8
    U = jnp.array([1.3, -2.0, 1.5, 0.7])  # u1'', u2, u3, u4
    s = jnp.concatenate([pos, vel, q, qd, jnp.array([u1, u1d])])

    def f(s):
        return _extended_field(p, s, U)

    def lie(g):
        return lambda s: jax.jvp(g, (s,), (f(s),))[1]

    d2 = f  # d/dt of the state; its entries 3:6 are p''
    d3 = lie(d2)
    d4 = lie(d3)
    meas = jnp.stack([pos[0], vel[0], pos[1], vel[1], pos[2], vel[2],
                      q[0], qd[0], q[1], qd[1], q[2], qd[2]])
    acc, jerk, Fp, Gp = flc.extension_model(p, meas, u1, u1d, U[3])
    np.testing.assert_allclose(np.asarray(acc), np.asarray(f(s)[3:6]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jerk), np.asarray(d3(s)[3:6]), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(Fp + Gp @ U[:3]), np.asarray(d4(s)[3:6]),
                               rtol=1e-4, atol=1e-4)


def test_flc_holds_hover_with_zero_command_error():
    """From the hover equilibrium with the reference there, the commands are the hover
    forces and the vehicle stays put (the extension starts at u1 = g)."""
    p = nominal_params(drag=False)
    sq = Square(altitude=0.4)
    g = FLC.default_gains()
    x0 = plant.hover_state(p, 0.4)
    F0, st = FLC.control(g, p, x0[:12], reference(5.0, sq), FLC.init_state(g, p), 5.0, DTC)
    np.testing.assert_allclose(np.asarray(F0), float(hover_force(p)), rtol=1e-6)
    assert float(st.u1) == pytest.approx(float(p.g)) and float(st.u1dot) == 0.0

    meas, F, _, _ = closed_loop(FLC, g, p, p, x0, sq, 5.0, 400)  # 2 s of the 5-15 s hover
    np.testing.assert_allclose(F, float(hover_force(p)), rtol=1e-5)
    np.testing.assert_allclose(meas, np.broadcast_to(np.asarray(x0[:12]), meas.shape), atol=1e-5)


def test_flc_flies_the_nominal_square():
    """Nominal square (no drag, no noise), from the ground with the rotors at 0 N.

    Bound: the model is exact but for the rotor lag, which delays thrust by tau = 1/15 s.
    The reference's largest jerk is 0.75 m/s^3 (0.1 m/s corners smoothed over 1 s), so the
    lag misplaces the acceleration by about tau * 0.75 = 0.05 m/s^2 for about a corner's
    1 s, i.e. 0.05 / 2 = 2.5 cm unopposed: the loop must stay under 2 cm; an RMSE over
    5 mm (a quarter of that all flight long) would mean it does not track.
    """
    cfg = SimConfig(noise=False)
    p = nominal_params(drag=False)
    out = rollout_one(cfg, "flc", FLC.default_gains(), p, make_scenario(p))
    assert not bool(out["crashed"])
    assert float(out["flight_time"]) == pytest.approx(cfg.square.duration)
    assert float(out["max_err"]) < 0.02
    assert float(out["rmse"]) < 0.005
    ref_mean, _ = reference_rows(cfg)
    np.testing.assert_allclose(np.asarray(out["win_mean"])[:5], ref_mean[:5], atol=2e-3)
    assert float(out["ctrl"]["guarded_steps"]) == 0.0


def test_flc_commands_stay_finite_when_gprime_is_near_singular():
    p = nominal_params()
    g = FLC.default_gains()
    sq = Square(altitude=0.4)
    ref = reference(20.0, sq)
    cases = [
        (jnp.zeros(12).at[4].set(0.4), 0.0),  # u1 = 0: G' has rank one
        (jnp.zeros(12).at[4].set(0.4), 1e-6),
        (jnp.zeros(12).at[4].set(0.4).at[8].set(jnp.pi / 2), float(p.g)),  # phi = 90 deg
        (jnp.zeros(12).at[8].set(1.5707).at[9].set(3.0).at[7].set(-2.0), 0.5),
    ]
    for meas, u1 in cases:
        st = flc.FLCState(jnp.asarray(u1), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0))
        F, new = FLC.control(g, p, meas, ref, st, 20.0, DTC)
        assert np.all(np.isfinite(np.asarray(F))), (meas, u1)
        assert np.all(np.isfinite(np.asarray(jax.tree.leaves(new))))
        assert float(FLC.diagnostics(new)["guarded_steps"]) == 1.0
        # The floored inverse bounds the tilt inputs by the error over (l u1_floor)^2.
        assert float(jnp.max(jnp.abs(F))) < 1e5


def _companion(k):
    A = np.zeros((4, 4))
    A[0, 1] = A[1, 2] = A[2, 3] = 1.0
    A[3] = -np.asarray(k)[::-1]
    return A


@pytest.mark.parametrize("axis,idx,tol", [(0, plant.X, 0.02), (2, plant.Z, 0.05)])
def test_flc_small_error_dynamics_follow_the_gain_polynomial(axis, idx, tol):
    """A 2 cm offset from hover decays as e'''' + k1 e''' + k2 e'' + k3 e' + k4 e = 0.

    The nominal plant keeps its 15 rad/s rotor lag, which the linearization ignores: it
    moves the fast poles (module docstring) but barely the slow ones, so x follows the
    designed response to 2 % of the offset; z, where u1 acts through the lag alone, to 5 %.
    A 20 % faster slow pole already misses by more than the tolerance.
    """
    p = nominal_params(drag=False)
    g = FLC.default_gains()
    off = 0.02
    x0 = plant.hover_state(p, 0.4).at[idx].add(off)
    n = 1600  # 8 s
    meas, _, refp, _ = closed_loop(FLC, g, p, p, x0, Square(altitude=0.4), 5.0, n)
    e = refp[:, axis] - meas[:, idx]
    t = np.arange(n) * DTC
    e0 = np.array([-off, 0.0, 0.0, 0.0])  # at rest: e' = e'' = e''' = 0

    def predict(k):
        A = _companion(k)
        return np.array([(expm(A * tt) @ e0)[0] for tt in t[::10]])

    k = np.asarray(g.k[axis])
    assert np.max(np.abs(e[::10] - predict(k))) < tol * off
    slow = -1.0 if axis == 0 else -2.0
    wrong = np.asarray(flc.poly_gains([1.2 * slow, 1.2 * slow, -4.0, -4.0]))
    assert np.max(np.abs(e[::10] - predict(wrong))) > tol * off


def test_flc_gradient_wrt_gains_is_finite():
    cfg = SimConfig(square=Square(duration=2.0), noise=False)
    p = nominal_params(drag=False)
    batch = stack([make_scenario(p)])
    rollout = make_rollout(cfg, "flc")

    def loss(gains):
        return jnp.mean(rollout(gains, p, batch)["rmse"])

    g0 = FLC.default_gains()
    # Compiled with QUICK_COMPILE (conftest): a fraction of the compile time.
    grads = jax.jit(jax.grad(loss)).lower(g0).compile(QUICK_COMPILE)(g0)
    leaves = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert any(np.any(np.asarray(x) != 0.0) for x in leaves)
