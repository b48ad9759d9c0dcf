"""The plant against hand-derived values and an independent SciPy integration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from qbjax.core import plant
from qbjax.core.integrators import euler, rk4
from qbjax.core.params import Params, hover_force, nominal_params


def test_hover_is_an_equilibrium():
    """Four rotors at m g / 4 in the air: every state derivative is zero (drag included)."""
    p = nominal_params()
    x = plant.hover_state(p, z=1.0)
    F = jnp.full(4, hover_force(p))
    dx = plant.vector_field(x, F, p, jnp.ones(4))
    np.testing.assert_allclose(np.asarray(dx), 0.0, atol=1e-6)
    # And it stays so over many steps.
    for _ in range(400):
        x = rk4(plant.vector_field, x, 0.0025, F, p, jnp.ones(4))
    np.testing.assert_allclose(np.asarray(x), np.asarray(plant.hover_state(p, 1.0)), atol=1e-5)


def test_mixer_inverse_is_exact():
    p = nominal_params()
    Gamma = jax.vmap(lambda f: plant.mixer(p, f), in_axes=1, out_axes=1)(jnp.eye(4))
    Gamma_inv = jax.vmap(lambda u: plant.mixer_inv(p, u), in_axes=1, out_axes=1)(jnp.eye(4))
    np.testing.assert_allclose(np.asarray(Gamma @ Gamma_inv), np.eye(4), atol=1e-5)
    np.testing.assert_allclose(np.asarray(Gamma_inv @ Gamma), np.eye(4), atol=1e-5)
    # Gamma as written in the thesis (eq. 5-7).
    m, Jx, Jy, Jz = 1.422, 0.03, 0.03, 0.04
    expected = np.array([
        [1 / m, 1 / m, 1 / m, 1 / m],
        [1 / Jx, -1 / Jx, 0, 0],
        [0, 0, 1 / Jy, -1 / Jy],
        [1 / Jz, 1 / Jz, -1 / Jz, -1 / Jz],
    ])
    np.testing.assert_allclose(np.asarray(Gamma), expected, rtol=1e-6)


def test_free_fall_single_step_by_hand():
    """No thrust, at rest at 2 m: one Euler step gives zd = -g dt, z unchanged."""
    p = nominal_params(drag=False)
    x = jnp.zeros(16).at[plant.Z].set(2.0)
    x1 = euler(plant.vector_field, x, 0.01, jnp.zeros(4), p, jnp.ones(4))
    assert float(x1[plant.ZD]) == pytest.approx(-9.81 * 0.01, rel=1e-6)
    assert float(x1[plant.Z]) == pytest.approx(2.0)
    # RK4 is exact for constant acceleration: z = 2 - g t^2 / 2.
    x2 = rk4(plant.vector_field, x, 0.1, jnp.zeros(4), p, jnp.ones(4))
    assert float(x2[plant.Z]) == pytest.approx(2.0 - 0.5 * 9.81 * 0.01, rel=1e-6)


def test_rotor_lag_step_response():
    """A step command W: F(t) = Ka W (1 - exp(-omega t)) (eq. 3-7)."""
    p = nominal_params()
    with jax.enable_x64(True):
        p64 = p.astype(jnp.float64)
        x = plant.hover_state(p64, 5.0, jnp.float64).at[plant.F_SLICE].set(0.0)
        F_cmd = jnp.full(4, 5.0, jnp.float64)
        dt, ts, out = 0.0025, [], []
        for k in range(1, 201):
            x = rk4(plant.vector_field, x, dt, F_cmd, p64, jnp.ones(4, jnp.float64))
            ts.append(k * dt)
            out.append(float(x[12]))
    expect = 5.0 * (1.0 - np.exp(-15.0 * np.array(ts)))
    np.testing.assert_allclose(out, expect, atol=1e-9)


def test_effectiveness_scales_delivered_force_only():
    """A 15 % loss on rotor 4 removes 15 % of its force from u1 and the roll torque."""
    p = nominal_params(drag=False)
    x = plant.hover_state(p, 1.0)
    eff = jnp.array([1.0, 1.0, 1.0, 0.85])
    dx = plant.vector_field(x, jnp.full(4, hover_force(p)), p, eff)
    F4_lost = 0.15 * hover_force(p)
    assert float(dx[plant.ZD]) == pytest.approx(-F4_lost / p.m, rel=1e-5)
    assert float(dx[plant.PHD]) == pytest.approx(p.l * F4_lost / p.Jy, rel=1e-5)
    # The lag state itself is untouched by the fault.
    np.testing.assert_allclose(np.asarray(dx[plant.F_SLICE]), 0.0, atol=1e-6)


def test_ground_holds_a_resting_vehicle():
    p = nominal_params()
    x = jnp.zeros(16)
    for _ in range(100):
        x = plant.ground_contact(rk4(plant.vector_field, x, 0.0025, jnp.full(4, 1.0), p,
                                     jnp.ones(4)))
    assert float(x[plant.Z]) == 0.0 and float(x[plant.ZD]) == 0.0


def _independent_rhs(p: dict):
    """The thesis' equations (4-13, 3-7) written again, in plain NumPy, for solve_ivp."""

    def F_cmd(t):
        base = p["m"] * p["g"] / 4
        return base * np.array([
            1.0 + 0.05 * np.sin(2.0 * t),
            1.0 - 0.05 * np.sin(2.0 * t),
            1.0 + 0.04 * np.cos(1.5 * t),
            1.0 - 0.03 * np.cos(1.5 * t) + 0.02 * np.sin(3.0 * t),
        ])

    def rhs(t, s):
        x, xd, y, yd, z, zd, th, thd, ph, phd, ps, psd = s[:12]
        F = s[12:] * p["eff"]
        u1 = F.sum() / p["m"]
        Om = p["Omega"]
        return np.concatenate([
            [
                xd,
                u1 * (np.cos(ph) * np.sin(th) * np.cos(ps) + np.sin(ph) * np.sin(ps))
                - p["dx"] * xd,
                yd,
                u1 * (np.cos(ph) * np.sin(th) * np.sin(ps) - np.sin(ph) * np.cos(ps))
                - p["dy"] * yd,
                zd,
                u1 * np.cos(ph) * np.cos(th) - p["g"] - p["dz"] * zd,
                thd,
                (p["Jy"] - p["Jz"]) / p["Jx"] * phd * psd + p["l"] * (F[0] - F[1]) / p["Jx"]
                - p["Jr"] / p["Jx"] * phd * Om - p["dth"] * thd,
                phd,
                (p["Jz"] - p["Jx"]) / p["Jy"] * thd * psd + p["l"] * (F[2] - F[3]) / p["Jy"]
                + p["Jr"] / p["Jy"] * thd * Om - p["dph"] * phd,
                psd,
                (p["Jx"] - p["Jy"]) / p["Jz"] * thd * phd
                + p["c"] * (F[0] + F[1] - F[2] - F[3]) / p["Jz"] - p["dps"] * psd,
            ],
            p["omega"] * (F_cmd(t) - s[12:]),
        ])

    return rhs, F_cmd


def test_plant_matches_independent_solve_ivp():
    """Open loop, prescribed force profile, 3 s: RK4 at 2.5 ms vs solve_ivp (DOP853, 1e-12).

    The bound 1e-7 (m, rad) is RK4's global error at this step for these time scales
    (measured ~1e-9); any wrong sign or missing term gives errors of order 1e-2 or more.
    """
    d = dict(m=1.3, g=9.81, Jx=0.033, Jy=0.028, Jz=0.045, l=0.21, c=0.025, Jr=5e-5,
             dx=0.1, dy=0.07, dz=0.05, dth=0.2, dph=0.15, dps=0.1, omega=14.0,
             eff=np.array([1.0, 0.9, 1.0, 0.8]), Omega=150.0)
    rhs, F_cmd = _independent_rhs(d)
    s0 = np.zeros(16)
    s0[4] = 2.0
    s0[7], s0[9], s0[11] = 0.1, -0.2, 0.3
    s0[12:] = F_cmd(0.0)
    T, dt = 3.0, 0.0025
    ref = solve_ivp(rhs, (0.0, T), s0, method="DOP853", rtol=1e-12, atol=1e-12,
                    t_eval=np.arange(0, int(T / dt) + 1) * dt)

    with jax.enable_x64(True):
        p = Params(m=d["m"], Jx=d["Jx"], Jy=d["Jy"], Jz=d["Jz"], l=d["l"], omega_act=d["omega"],
                   c=d["c"], Jr=d["Jr"], dx=d["dx"], dy=d["dy"], dz=d["dz"], dtheta=d["dth"],
                   dphi=d["dph"], dpsi=d["dps"], F_max=100.0).astype(jnp.float64)
        eff = jnp.asarray(d["eff"])

        # The command is sampled at each step's start and at its midpoint, as RK4 needs a
        # continuous input: integrate the lag's input through the stage times exactly.
        def f(s, t):
            return plant.vector_field(s, jnp.asarray(F_cmd_j(t)), p, eff, d["Omega"])

        def F_cmd_j(t):
            base = d["m"] * d["g"] / 4
            return base * jnp.array([
                1.0 + 0.05 * jnp.sin(2.0 * t), 1.0 - 0.05 * jnp.sin(2.0 * t),
                1.0 + 0.04 * jnp.cos(1.5 * t),
                1.0 - 0.03 * jnp.cos(1.5 * t) + 0.02 * jnp.sin(3.0 * t),
            ])

        @jax.jit
        def integrate(s):
            def step(s, k):
                t = k * dt
                k1 = f(s, t)
                k2 = f(s + 0.5 * dt * k1, t + 0.5 * dt)
                k3 = f(s + 0.5 * dt * k2, t + 0.5 * dt)
                k4 = f(s + dt * k3, t + dt)
                s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                return s, s

            _, traj = jax.lax.scan(step, s, jnp.arange(int(T / dt), dtype=jnp.float64))
            return jnp.concatenate([s[None], traj])

        traj = np.asarray(integrate(jnp.asarray(s0)))
    err = np.abs(traj[:, :12] - ref.y.T[:, :12]).max()
    assert err < 1e-7, err
    # The motion is not trivial: the vehicle tilts and moves by centimetres or more.
    assert np.abs(ref.y[:12, -1] - s0[:12]).max() > 0.05
