"""PFTC: the thesis' clip(s) law, its design numbers, and its flight with a fault."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core import plant
from qbjax.core.controllers import get_controller, pftc
from qbjax.core.params import nominal_params
from qbjax.core.plant import mixer
from qbjax.core.reference import Ref, Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import default_noise, make_scenario, rotor_fault, stack

P = nominal_params()
PFTC = get_controller("pftc")


def _hover_ref(z=0.5):
    z3 = jnp.zeros(3)
    return Ref(jnp.array([0.0, 0.0, z]), z3, z3, z3, z3, jnp.zeros(()))


def _U(gains, meas, int_e=None):
    st = PFTC.init_state(gains, P) if int_e is None else PFTC.init_state(gains, P)._replace(
        int_e=int_e)
    F, _ = PFTC.control(gains, P, meas, _hover_ref(), st, 0.0, 0.005)
    return np.asarray(mixer(P, F), np.float64)


@pytest.mark.parametrize("scale", [0.3, 5.0])  # inside and outside the boundary layer
def test_switching_term_is_kps_times_clip_of_s(scale):
    """u = u_hat + kps clip(s, -delta, delta) on the z and yaw channels (eq. 5-3).

    z and yaw do not depend on the other channels' switching, so their surfaces are written
    out by hand: s_z = de + lambda e + kp (int + e dt), s_psi likewise with e = -psi.
    """
    g = pftc.default_gains()
    g0 = pftc.PFTCGains(g.lam, g.kp, jnp.zeros(6), g.delta)  # u_hat alone
    lam, kp, kps, delta = (np.asarray(v, np.float64) for v in (g.lam, g.kp, g.kps, g.delta))
    meas = np.zeros(12)
    meas[4] = 0.5 - scale * 0.02  # z below the reference
    meas[5] = -scale * 0.03  # sinking
    meas[10] = scale * 0.01  # yaw off
    meas[11] = scale * 0.05
    dU = _U(g, jnp.asarray(meas, jnp.float32)) - _U(g0, jnp.asarray(meas, jnp.float32))
    dt = 0.005
    e_z, de_z = 0.5 - meas[4], -meas[5]
    s_z = de_z + lam[2] * e_z + kp[2] * e_z * dt
    e_y, de_y = -meas[10], -meas[11]
    s_y = de_y + lam[5] * e_y + kp[5] * e_y * dt
    # u1 is divided by the tilt (1 here); u4 directly.
    assert dU[0] == pytest.approx(kps[2] * np.clip(s_z, -delta[2], delta[2]), rel=1e-4)
    assert dU[3] == pytest.approx(kps[5] * np.clip(s_y, -delta[5], delta[5]), rel=1e-4)
    inside = abs(s_z) < delta[2]
    assert inside == (scale < 1.0)  # the two cases do test both branches


def test_attitude_commands_by_hand_with_drag_and_coupling():
    """u2, u3 of eq. 5-1..5-3 written out by hand at a hover point with the attitude off and
    all three rates non-zero (drag and inertia coupling in play). Position and velocity
    are on the reference, so the desired pitch and roll are 0 and
    u2 = (-(Jy - Jz)/Jx phid psid + dtheta thetad + lam de + 2 kp e) / l
         + kps clip(de + lam e + kp e dt, -delta, delta),  e = -theta, de = -thetad,
    u3 likewise with (Jz - Jx)/Jy thetad psid, phi, phid."""
    g = pftc.default_gains()
    lam, kp, kps, delta = (np.asarray(v, np.float64) for v in (g.lam, g.kp, g.kps, g.delta))
    th, thd, ph, phd, psd = 0.01, 0.2, -0.015, -0.3, 0.4
    meas = np.zeros(12)
    meas[4] = 0.5
    meas[[6, 7, 8, 9, 11]] = [th, thd, ph, phd, psd]
    dt = 0.005
    U = _U(g, jnp.asarray(meas, jnp.float32))
    Jx, Jy, Jz, l = 0.03, 0.03, 0.04, 0.2  # Table 3-1, 3-2
    d = 0.05  # rotational drag, nominal_params()
    for i, (e, de, coup) in enumerate(((-th, -thd, (Jy - Jz) / Jx * phd * psd),
                                       (-ph, -phd, (Jz - Jx) / Jy * thd * psd))):
        c = 3 + i
        s = de + lam[c] * e + kp[c] * e * dt
        want = (-coup + d * (-de) + lam[c] * de + 2 * kp[c] * e) / l \
            + kps[c] * np.clip(s, -delta[c], delta[c])
        assert U[1 + i] == pytest.approx(want, rel=1e-4), i
    assert abs(U[1]) > 1.0 and abs(U[2]) > 1.0  # not a trivial zero


def test_layer_authority_covers_the_design_fault():
    """b kps delta = 1.5 x the hover disturbance of a 30 % single-rotor loss (by hand)."""
    g = pftc.default_gains()
    b = np.array([P.g, P.g, 1.0, P.l, P.l, P.c])
    auth = b * np.asarray(g.kps, np.float64) * np.asarray(g.delta, np.float64)
    dF = 0.3 * P.m * P.g / 4.0
    expect = [1.0, 1.0, 1.5 * dF / P.m, 1.5 * P.l * dF / P.Jx, 1.5 * P.l * dF / P.Jy,
              1.5 * P.c * dF / P.Jz]
    np.testing.assert_allclose(auth, expect, rtol=1e-5)
    # SMC's defaults carry less roll authority than a 30 % loss needs.
    smc = get_controller("smc").default_gains()
    assert float(P.l * smc.ks[4]) < 0.3 * P.l * P.m * P.g / 4 / P.Jy


def test_linearised_attitude_loop_with_rotor_lag():
    """Poles of the in-layer pitch loop through the 15 rad/s rotor lag, as the module
    docstring states (-2.5, -6.0, -3.2 +- 13.8j), from the real law and plant: the
    continuous closed loop (PFTC's command at a vanishing control period, the plant's
    vector field) is linearised by jax.jacfwd at hover in (int e_theta, theta, thetad,
    F1, F2). The fifth pole is the collective lag, -omega_act."""
    g = pftc.default_gains()
    p = nominal_params(drag=False)  # the docstring's model: rigid body and rotor lag
    x_h = plant.hover_state(p, 0.5)
    ref = _hover_ref()

    def f(v):
        I, th, thd, F1, F2 = v
        x = (jnp.asarray(x_h, v.dtype).at[plant.TH].set(th).at[plant.THD].set(thd)
             .at[12].set(F1).at[13].set(F2))
        st = PFTC.init_state(g, p)._replace(int_e=jnp.zeros(6, v.dtype).at[3].set(I))
        F, _ = PFTC.control(g, p, x[:12], ref, st, 0.0, 1e-9)
        dx = plant.vector_field(x, F, p, jnp.ones(4))
        return jnp.stack([-th, dx[plant.TH], dx[plant.THD], dx[12], dx[13]])

    v0 = jnp.array([0.0, 0.0, 0.0, x_h[12], x_h[13]])
    with jax.enable_x64(True):
        A = np.asarray(jax.jit(jax.jacfwd(f))(jnp.asarray(v0, jnp.float64)), np.float64)
    ev = np.sort_complex(np.linalg.eigvals(A))
    want = np.sort_complex([-15.0, -6.03, -2.49, -3.24 + 13.76j, -3.24 - 13.76j])
    np.testing.assert_allclose(ev, want, atol=0.02)


def test_flies_the_square_and_rejects_a_15_percent_loss_better_than_smc():
    cfg = SimConfig(square=Square(altitude=0.5, duration=40.0))
    scs = stack([make_scenario(P, noise=default_noise(), seed=s, fault=f)
                 for s, f in ((1, None), (2, rotor_fault(4, 0.15, 20.0)))])
    out = make_rollout(cfg, "pftc")(PFTC.default_gains(), P, scs)
    smc = get_controller("smc")
    ref = make_rollout(cfg, "smc")(smc.default_gains(), P, scs)
    assert not np.any(np.asarray(out["crashed"]))
    assert float(out["rmse"][0]) < 0.01  # healthy
    assert float(out["pf_max_err"][1]) < 0.5 * float(ref["pf_max_err"][1])
    assert jnp.isfinite(out["pf_rmse"][1]) and jax.numpy.isnan(out["pf_rmse"][0])
