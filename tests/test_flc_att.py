"""Attitude-loop feedback linearization (thesis eq. 4-9..4-11): hover, square, guards,
desired-angle derivatives, linear attitude error dynamics, gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import QUICK_COMPILE
from scipy.linalg import expm
from scipy.optimize import least_squares

from qbjax import tune
from qbjax.core import plant
from qbjax.core.controllers import flc_att, get_controller
from qbjax.core.integrators import rk4
from qbjax.core.params import hover_force, nominal_params
from qbjax.core.reference import Square, reference
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows, rollout_one
from qbjax.core.scenario import default_noise, make_scenario, stack

CTRL = get_controller("flc_att")
DTC = 0.005  # control period of the default SimConfig [s]
FAST_ROTORS = 400.0  # rad/s: a rotor lag of 2.5 ms, still well inside RK4's 2.5 ms step


def _substeps(truth, x, F):
    """Two 2.5 ms RK4 steps of the plant with ground contact (the rollout's physics)."""
    F = plant.saturate(truth, F)
    for _ in range(2):
        x = plant.ground_contact(rk4(plant.vector_field, x, DTC / 2, F, truth, jnp.ones(4)))
    return x


def closed_loop(gains, nominal, truth, x0, sq, t0, n):
    """The full law from a 16-state x0 (rotor forces included) for n periods.

    Returns the measured states (n, 12), the commands (n, 4), the reference positions
    (n, 3) and the desired attitude with the derivatives the law used, each (n, 3).
    """

    def step(x, k):
        t = t0 + k * DTC
        ref = reference(t, sq)
        U, ad, ad1, ad2, _, _ = flc_att.flc_att_inputs(gains, nominal, x[:12], ref)
        F = plant.mixer_inv(nominal, U)
        return _substeps(truth, x, F), (x[:12], F, ref.pos, ad, ad1, ad2)

    _, out = jax.jit(lambda: jax.lax.scan(step, x0, jnp.arange(n)))()
    return [np.asarray(o) for o in out]


def attitude_only(gains, nominal, truth, x0, att_d, n):
    """The attitude loop alone towards a constant att_d (q_d' = q_d'' = 0), the position
    loop replaced by the collective that holds altitude, g / (c(phi) c(theta))."""
    zero = jnp.zeros(3)

    def step(x, k):
        meas = x[:12]
        u234 = flc_att.attitude_inputs(gains, nominal, meas, att_d, zero, zero)
        u1 = nominal.g / (jnp.cos(meas[6]) * jnp.cos(meas[8]))
        F = plant.mixer_inv(nominal, jnp.concatenate([u1[None], u234]))
        return _substeps(truth, x, F), meas

    _, meas = jax.jit(lambda: jax.lax.scan(step, x0, jnp.arange(n)))()
    return np.asarray(meas)


def test_hover_at_rest_gives_the_hover_forces():
    """At the hover equilibrium with the reference there: u1 = g, level, no torque."""
    p = nominal_params(drag=False)
    g = CTRL.default_gains()
    x0 = plant.hover_state(p, 0.4)
    sq = Square(altitude=0.4)
    F0, st = CTRL.control(g, p, x0[:12], reference(5.0, sq), CTRL.init_state(g, p), 5.0, DTC)
    np.testing.assert_allclose(np.asarray(F0), float(hover_force(p)), rtol=1e-6)
    assert float(CTRL.diagnostics(st)["guarded_steps"]) == 0.0

    meas, F, _, _, ad1, ad2 = closed_loop(g, p, p, x0, sq, 5.0, 400)  # 2 s of the hover
    np.testing.assert_allclose(F, float(hover_force(p)), rtol=1e-5)
    np.testing.assert_allclose(meas, np.broadcast_to(np.asarray(x0[:12]), meas.shape), atol=1e-5)
    assert np.max(np.abs(ad1)) < 1e-6 and np.max(np.abs(ad2)) < 1e-6


def test_flies_the_nominal_square_and_the_angle_derivatives_matter():
    """Nominal square (no drag, no noise), from the ground with the rotors at 0 N.

    Bound (as for `flc`): the model is exact but for the 1/15 s rotor lag. At a corner the
    tilt turns at up to 0.08 rad/s; the lag leaves it behind by 0.08 / 15 = 5 mrad, i.e.
    0.05 m/s^2 of misplaced acceleration for about a corner's 1 s: 2.5 cm unopposed. The
    loop must stay under 2 cm, and an RMSE over 5 mm (a quarter of that all flight long)
    would mean it does not track. Without the desired angles' derivatives (att_ff = 0) the
    attitude loop lags the tilt by kd / kp = 0.5 s at every corner: the error must grow.
    """
    cfg = SimConfig(noise=False)
    p = nominal_params(drag=False)
    g = CTRL.default_gains()
    out = rollout_one(cfg, "flc_att", g, p, make_scenario(p))
    assert not bool(out["crashed"])
    assert float(out["flight_time"]) == pytest.approx(cfg.square.duration)
    assert float(out["max_err"]) < 0.02
    assert float(out["rmse"]) < 0.005
    ref_mean, _ = reference_rows(cfg)
    np.testing.assert_allclose(np.asarray(out["win_mean"])[:5], ref_mean[:5], atol=2e-3)
    assert float(out["ctrl"]["guarded_steps"]) == 0.0
    assert float(out["ctrl"]["tilt_limited_steps"]) == 0.0

    no_ff = rollout_one(cfg, "flc_att", dataclasses.replace(g, att_ff=jnp.asarray(0.0)), p,
                        make_scenario(p))
    assert not bool(no_ff["crashed"])
    assert float(no_ff["rmse"]) > 3.0 * float(out["rmse"])


def test_commands_stay_finite_at_zero_thrust_and_large_tilt():
    p = nominal_params()
    g = CTRL.default_gains()
    ref = reference(20.0, Square(altitude=0.4))
    cases = [
        jnp.zeros(12).at[4].set(4.0),  # 3.6 m above the reference: a_d,z < 0, u1 -> 0
        jnp.zeros(12).at[4].set(3.0).at[5].set(2.0),  # above and climbing
        jnp.zeros(12).at[4].set(0.4).at[8].set(jnp.pi / 2),  # phi = 90 deg: cos -> 0
        jnp.zeros(12).at[4].set(0.4).at[6].set(1.5707).at[7].set(3.0).at[9].set(-2.0),
        jnp.zeros(12).at[4].set(0.4).at[8].set(jnp.pi),  # upside down
    ]
    for meas in cases:
        F, new = CTRL.control(g, p, meas, ref, CTRL.init_state(g, p), 20.0, DTC)
        assert np.all(np.isfinite(np.asarray(F))), meas
        assert np.all(np.isfinite(np.asarray(jax.tree.leaves(new))))
        assert float(CTRL.diagnostics(new)["guarded_steps"]) == 1.0, meas
        assert float(jnp.max(jnp.abs(F))) < 1e3
    # A 6 m position error asks for asin(6 kp / g) = 38 deg > TILT_CMD_MAX: clipped, counted.
    meas = jnp.zeros(12).at[0].set(-6.0).at[4].set(0.4)
    F, new = CTRL.control(g, p, meas, ref, CTRL.init_state(g, p), 20.0, DTC)
    U, ad, *_ = flc_att.flc_att_inputs(g, p, meas, ref)
    assert np.all(np.isfinite(np.asarray(F)))
    assert float(CTRL.diagnostics(new)["tilt_limited_steps"]) == 1.0
    assert float(ad[0]) == pytest.approx(flc_att.TILT_CMD_MAX, abs=1e-5)


def test_desired_angle_derivatives_match_the_flown_desired_angles():
    """Over the first corner (15 s) with 2.5 ms rotors: q_d' (exact along the model) is the
    time derivative of the q_d the law produced, q_d'' (from the reference alone) that of
    q_d' up to the feedback part it neglects. Central differences of the 200 Hz record
    are exact to O(dt^2 q'''') ~ 1e-5 of the peaks here."""
    p = nominal_params(drag=False)
    g = CTRL.default_gains()
    _, _, _, ad, ad1, ad2 = closed_loop(g, p, p.replace(omega_act=FAST_ROTORS),
                                        plant.hover_state(p, 0.4), Square(altitude=0.4),
                                        14.0, 600)
    phi, phi1, phi2 = ad[:, 1], ad1[:, 1], ad2[:, 1]
    assert np.max(np.abs(phi)) > 0.015  # the corner asks for ~1.3 deg of roll
    fd1 = np.gradient(phi, DTC)[1:-1]
    fd2 = np.gradient(phi1, DTC)[1:-1]
    assert np.max(np.abs(fd1 - phi1[1:-1])) < 2e-3 * np.max(np.abs(phi1))
    assert np.max(np.abs(fd2 - phi2[1:-1])) < 5e-2 * np.max(np.abs(phi2))
    assert np.max(np.abs(ad[:, 0])) < 1e-4  # the first leg is along y: no pitch


def _step_fit(t, e, e0):
    """Rate a of the critically damped step response e0 (1 + a t) exp(-a t), least squares."""
    r = least_squares(lambda a: (e0 * (1 + a[0] * t) * np.exp(-a[0] * t) - e) / e0, [3.0])
    return float(r.x[0])


def test_attitude_error_dynamics_follow_the_gain_polynomial():
    """A 3 deg pitch and roll step from hover, the attitude loop alone.

    With 2.5 ms rotors the error follows ``e'' + kd e' + kp e = 0`` of the default gains,
    ``(s + 4)^2``: e = e0 (1 + 4 t) exp(-4 t). What is left unmodelled is ~5 ms of delay
    (the rotors' 2.5 ms and half the 5 ms zero-order hold); a delay tau moves the pair by
    about a tau kd / 2 = 2 % (to first order in s tau). Tolerances: the trajectory within
    2 % of the step, the fitted decay rate within 3 % of 4 rad/s; a 20 % faster polynomial
    misses the trajectory by more than 2 %. With the nominal 15 rad/s rotor lag the error
    follows the lag-augmented polynomial ``s^3 + 15 s^2 + 15 kd s + 15 kp`` (module
    docstring) within 2 %, and the bare polynomial no longer does.
    """
    p = nominal_params(drag=True)
    g = CTRL.default_gains()
    kd, kp = (float(v) for v in np.asarray(g.k_att[0]))
    a = np.sqrt(kp)
    assert kd == pytest.approx(2 * a)  # critically damped by design
    e0 = np.deg2rad(3.0)
    n = 600  # 3 s
    t = np.arange(n) * DTC
    x0 = plant.hover_state(p, 0.4)
    att_d = jnp.array([e0, -e0, 0.0])

    def poly(a):
        return e0 * (1 + a * t) * np.exp(-a * t)

    meas = attitude_only(g, p, p.replace(omega_act=FAST_ROTORS), x0, att_d, n)
    e_th, e_ph = e0 - meas[:, 6], -e0 - meas[:, 8]
    assert np.max(np.abs(e_th - poly(a))) < 0.02 * e0
    assert np.max(np.abs(e_ph + poly(a))) < 0.02 * e0
    assert _step_fit(t, e_th, e0) == pytest.approx(a, rel=0.03)
    assert np.max(np.abs(e_th - poly(1.2 * a))) > 0.02 * e0
    assert np.max(np.abs(meas[:, 10])) < 1e-6  # yaw stays put

    w = float(p.omega_act)
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-w * kp, -w * kd, -w]])
    lagged = np.array([(expm(A * tt) @ np.array([e0, 0.0, 0.0]))[0] for tt in t])
    e_th = e0 - attitude_only(g, p, p, x0, att_d, n)[:, 6]
    assert np.max(np.abs(e_th - lagged)) < 0.02 * e0
    assert np.max(np.abs(e_th - poly(a))) > 0.02 * e0


def test_gradient_finite_and_tuning_space_holds_att_ff():
    # Sensor noise moves the attitude in a 2 s take-off, so every loop has a gradient.
    cfg = SimConfig(square=Square(duration=2.0), noise=True)
    p = nominal_params(drag=False)
    batch = stack([make_scenario(p, noise=default_noise(), seed=3)])
    rollout = make_rollout(cfg, "flc_att")

    def loss(gains):
        return jnp.mean(rollout(gains, p, batch)["rmse"])

    g0 = CTRL.default_gains()
    # Compiled with QUICK_COMPILE (conftest): a fraction of the compile time.
    grads = jax.jit(jax.grad(loss)).lower(g0).compile(QUICK_COMPILE)(g0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))
    assert np.any(np.asarray(grads.k_pos) != 0.0) and np.any(np.asarray(grads.k_att) != 0.0)

    space = tune.make_space("flc_att")
    assert not bool(np.asarray(space.free.att_ff))
    assert space.n_free() == 12
    g0 = space.gains(space.zeros())
    np.testing.assert_allclose(np.asarray(g0.k_att), np.asarray(CTRL.default_gains().k_att),
                               rtol=1e-5)
