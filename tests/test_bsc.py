"""Backstepping (thesis §4.3): hover, square, Lyapunov decrease, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import QUICK_COMPILE

from qbjax.core import plant
from qbjax.core.controllers import bsc, get_controller
from qbjax.core.integrators import rk4
from qbjax.core.params import hover_force, nominal_params
from qbjax.core.reference import Square, reference
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows, rollout_one
from qbjax.core.scenario import make_scenario, stack

BSC = get_controller("bsc")
DTC = 0.005  # control period of the default SimConfig [s]


def closed_loop(gains, nominal, truth, x0, sq, t0, n):
    """Plant + BSC from a full 16-state x0 (rotor forces included), n control periods.

    The rollout always starts with the rotors at 0 N; these tests need them at their
    steady forces. Same 200 Hz control and two 2.5 ms RK4 substeps as the rollout.
    Returns the measured states (n, 12), commands (n, 4) and times (n,).
    """

    def step(carry, k):
        x, cs = carry
        t = t0 + k * DTC
        F, cs = BSC.control(gains, nominal, x[:12], reference(t, sq), cs, t, DTC)
        Fs = plant.saturate(truth, F)
        x_new = x
        for _ in range(2):
            x_new = plant.ground_contact(
                rk4(plant.vector_field, x_new, DTC / 2, Fs, truth, jnp.ones(4)))
        return (x_new, cs), (x[:12], F, t)

    run = jax.jit(lambda: jax.lax.scan(step, (x0, BSC.init_state(gains, nominal)),
                                       jnp.arange(n)))
    _, (meas, F, t) = run()
    return meas, np.asarray(F), t


def test_bsc_holds_hover_with_zero_command_error():
    p = nominal_params(drag=False)
    sq = Square(altitude=0.4)
    g = BSC.default_gains()
    x0 = plant.hover_state(p, 0.4)
    F0, _ = BSC.control(g, p, x0[:12], reference(5.0, sq), BSC.init_state(g, p), 5.0, DTC)
    np.testing.assert_allclose(np.asarray(F0), float(hover_force(p)), rtol=1e-6)

    meas, F, _ = closed_loop(g, p, p, x0, sq, 5.0, 400)  # 2 s of the 5-15 s hover
    np.testing.assert_allclose(F, float(hover_force(p)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(meas), np.broadcast_to(np.asarray(x0[:12]), meas.shape),
                               atol=1e-5)


def test_bsc_flies_the_nominal_square():
    """Nominal square (no drag, no noise), from the ground with the rotors at 0 N.

    Bound: the position loop has the full feedforward, but the attitude loop takes the
    desired attitude rates as zero, so at each corner the tilt lags its command by about the
    attitude time constant 1/5.1 s while the reference speed changes by v = 0.1 m/s; the
    position loop (1.41 rad/s) then recovers an error of order v / omega = 7 cm. Max error
    must stay under that, RMSE (mostly straight legs) under 2 cm.
    """
    cfg = SimConfig(noise=False)
    p = nominal_params(drag=False)
    out = rollout_one(cfg, "bsc", BSC.default_gains(), p, make_scenario(p))
    assert not bool(out["crashed"])
    assert float(out["flight_time"]) == pytest.approx(cfg.square.duration)
    assert float(out["max_err"]) < 0.07
    assert float(out["rmse"]) < 0.02
    ref_mean, _ = reference_rows(cfg)
    np.testing.assert_allclose(np.asarray(out["win_mean"])[:5], ref_mean[:5], atol=5e-3)
    assert float(out["ctrl"]["floored_steps"]) == 0.0


def test_lyapunov_function_decays_at_the_designed_rate_with_fast_actuators():
    """eq. 4-43 with a5 = a6 = a: V' = -a e1^2 - a e2^2 = -2 a V, so log V of the z channel
    falls on a straight line of slope -2a. Checked on a closed-loop flight whose rotors lag
    by 1/400 s only (the designed dynamics ignore the lag): a V built from the wrong errors,
    or a law that does not realise it, gives another slope or no straight line."""
    p = nominal_params(drag=False)
    fast = p.replace(omega_act=400.0)
    g = BSC.default_gains()
    sq = Square(altitude=0.4)
    x0 = plant.hover_state(p, 0.4).at[plant.Z].add(0.05)
    n = 400  # 2 s
    meas, _, t = closed_loop(g, p, fast, x0, sq, 5.0, n)
    V = jax.vmap(lambda m, tt: bsc.lyapunov(g, m, reference(tt, sq), jnp.zeros(3)))(meas, t)
    Vz = np.asarray(V[:, 2], np.float64)
    a = float(g.alpha1[2])
    tt = np.arange(n) * DTC
    use = (tt > 0.05) & (Vz > 1e-6 * Vz[0])  # after the lag's first instants
    slope = np.polyfit(tt[use], np.log(Vz[use]), 1)[0]
    assert slope == pytest.approx(-2.0 * a, rel=0.02)
    resid = np.log(Vz[use]) - np.polyval(np.polyfit(tt[use], np.log(Vz[use]), 1), tt[use])
    assert np.max(np.abs(resid)) < 0.02


def test_lyapunov_function_decreases_along_the_position_channel():
    """z channel (u1 acts on z directly): V = (e1^2 + e2^2)/2 of eq. 4-43 never increases.

    With exact actuators V' = -a5 e1^2 - a6 e2^2 = -2 a V (a5 = a6 = a), so
    V(t) = V(0) exp(-2 a t). The plant's rotor lag makes V' = 0 at the first instant and
    delays the decrease by at most one lag time constant 1/omega_act: the run must satisfy
    V(t) <= V(0) exp(-2 a (t - 1/omega_act)), and decrease monotonically until it reaches
    float32 resolution (V / V(0) ~ 1e-9).
    """
    p = nominal_params(drag=False)
    g = BSC.default_gains()
    sq = Square(altitude=0.4)
    x0 = plant.hover_state(p, 0.4).at[plant.Z].add(0.05)  # 5 cm above the reference
    n = 800  # 4 s
    meas, _, t = closed_loop(g, p, p, x0, sq, 5.0, n)
    V = jax.vmap(lambda m, tt: bsc.lyapunov(g, m, reference(tt, sq), jnp.zeros(3)))(meas, t)
    Vz = np.asarray(V[:, 2], np.float64)
    above = Vz > 1e-8 * Vz[0]
    assert above.sum() > 600  # the monotone stretch covers most of the run
    dV = np.diff(Vz[above])
    assert np.all(dV <= 0.0)
    tt = np.arange(n) * DTC
    a = float(g.alpha1[2])
    assert float(g.alpha2[2]) == a
    bound = Vz[0] * np.exp(-2.0 * a * np.maximum(tt - 1.0 / float(p.omega_act), 0.0))
    assert np.all(Vz <= bound * (1.0 + 1e-4) + 1e-12)


def test_lyapunov_function_of_x_decays_through_the_attitude_loop():
    """x channel: between u_x and x'' sits the attitude loop, so V_x need not fall at every
    instant (V' = -a1 e1^2 - a2 e2^2 holds only once the tilt is reached); it must never
    exceed its start and must fall by 1e3 within 8 s."""
    p = nominal_params(drag=False)
    g = BSC.default_gains()
    sq = Square(altitude=0.4)
    x0 = plant.hover_state(p, 0.4).at[plant.X].add(0.05)
    meas, _, t = closed_loop(g, p, p, x0, sq, 5.0, 1600)
    V = jax.vmap(lambda m, tt: bsc.lyapunov(g, m, reference(tt, sq), jnp.zeros(3)))(meas, t)
    Vx = np.asarray(V[:, 0])
    assert Vx.max() <= Vx[0] * (1.0 + 1e-6)
    assert Vx[-1] < 1e-3 * Vx[0]


def test_bsc_commands_stay_finite_at_extreme_attitude():
    p = nominal_params()
    g = BSC.default_gains()
    ref = reference(20.0, Square())
    for meas in (jnp.zeros(12).at[8].set(jnp.pi / 2), jnp.zeros(12).at[6].set(1.5).at[5].set(-3.0)):
        F, st = BSC.control(g, p, meas, ref, BSC.init_state(g, p), 20.0, DTC)
        assert np.all(np.isfinite(np.asarray(F)))
        assert float(BSC.diagnostics(st)["floored_steps"]) == 1.0


def test_bsc_gradient_wrt_gains_is_finite():
    cfg = SimConfig(square=Square(duration=2.0), noise=False)
    p = nominal_params(drag=False)
    batch = stack([make_scenario(p)])
    rollout = make_rollout(cfg, "bsc")

    def loss(gains):
        return jnp.mean(rollout(gains, p, batch)["rmse"])

    g0 = BSC.default_gains()
    # Compiled with QUICK_COMPILE (conftest): a fraction of the compile time.
    grads = jax.jit(jax.grad(loss)).lower(g0).compile(QUICK_COMPILE)(g0)
    leaves = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert any(np.any(np.asarray(x) != 0.0) for x in leaves)
