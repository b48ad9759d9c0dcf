"""PFTC: the thesis' clip(s) law, its design numbers, and its flight with a fault."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.controllers import get_controller, pftc
from qbjax.controllers.smc import SMCGains
from qbjax.params import nominal_params
from qbjax.plant import mixer
from qbjax.reference import Ref, Square
from qbjax.rollout import SimConfig, make_rollout
from qbjax.scenario import default_noise, make_scenario, rotor_fault, stack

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


def test_same_law_as_smc_with_ks_kps_delta():
    g = pftc.default_gains()
    smc = get_controller("smc")
    sg = pftc.as_smc_gains(g)
    assert isinstance(sg, SMCGains)
    meas = jnp.asarray(np.random.default_rng(0).normal(0, 0.05, 12), jnp.float32)
    F_p, _ = PFTC.control(g, P, meas, _hover_ref(), PFTC.init_state(g, P), 0.0, 0.005)
    F_s, _ = smc.control(sg, P, meas, _hover_ref(), smc.init_state(sg, P), 0.0, 0.005)
    np.testing.assert_allclose(np.asarray(F_p), np.asarray(F_s), rtol=1e-6)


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
    """Poles of the in-layer attitude loop through the 15 rad/s lag, as the docstring states.

    theta'' = a (delivered), a' = omega (c - a), c = lam de + 2 kp e + K (de + lam e + kp I),
    e = -theta, I' = e; K = l kps.
    """
    g = pftc.default_gains()
    lam, kp = float(g.lam[3]), float(g.kp[3])
    K = float(P.l * g.kps[3])
    w = float(P.omega_act)
    A = np.zeros((4, 4))  # [I, theta, theta', a]
    A[0, 1] = -1.0
    A[1, 2] = 1.0
    A[2, 3] = 1.0
    A[3] = w * np.array([K * kp, -2 * kp - K * lam, -lam - K, -1.0])
    ev = np.sort_complex(np.linalg.eigvals(A))
    np.testing.assert_allclose(ev, np.sort_complex([-6.03, -2.49, -3.24 + 13.76j,
                                                    -3.24 - 13.76j]), atol=0.02)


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
