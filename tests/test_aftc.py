"""AFTC: allocation through the losses within thrust limits, the switch, the flights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core.controllers import aftc, get_controller
from qbjax.core.params import nominal_params
from qbjax.core.plant import mixer, mixer_inv
from qbjax.core.reference import Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import default_noise, make_scenario, no_fault, rotor_fault, stack

P = nominal_params()
HOVER_U = jnp.array([P.g, 0.0, 0.0, 0.0])


def _delivered_U(F, k):
    return np.asarray(mixer(P, (1.0 - jnp.asarray(k)) * F), np.float64)


def test_allocation_without_saturation_is_the_compensating_inverse():
    """F = (I - K)^-1 Gamma^-1 U exactly, so the delivered forces give back U (eq. 5-19)."""
    U = jnp.array([10.2, 3.0, -2.0, 1.5])
    k = jnp.array([0.0, 0.1, 0.0, 0.15])
    F = aftc.allocate(P, U, k, 0.9)
    np.testing.assert_allclose(np.asarray(F), np.asarray(mixer_inv(P, U)) / (1 - np.asarray(k)),
                               rtol=1e-6)
    np.testing.assert_allclose(_delivered_U(F, k), np.asarray(U), rtol=1e-5, atol=1e-5)
    # No loss: plain Gamma^-1 U.
    np.testing.assert_allclose(np.asarray(aftc.allocate(P, U, jnp.zeros(4), 0.9)),
                               np.asarray(mixer_inv(P, U)), rtol=1e-6)


def test_allocation_gives_up_yaw_first_when_the_faulty_rotor_cannot_deliver():
    """60 % loss of rotor 4: it delivers at most 3.2 N < m g / 4. Hover with level attitude
    needs F3 = F4 (roll) and F1 = F2 (pitch); the total then fits only with a yaw torque."""
    k = jnp.array([0.0, 0.0, 0.0, 0.6])
    F = aftc.allocate(P, HOVER_U, k, 0.9)
    assert np.all((np.asarray(F) >= 0) & (np.asarray(F) <= P.F_max + 1e-6))
    U = _delivered_U(F, k)
    assert U[0] == pytest.approx(P.g, rel=1e-5)  # collective kept
    assert abs(U[1]) < 1e-4 and abs(U[2]) < 1e-4  # pitch and roll kept
    assert U[3] > 0.1  # yaw given up
    assert float(F[3] * 0.4) == pytest.approx(P.F_max * 0.4, rel=1e-5)  # rotor 4 at its limit


def test_allocation_scales_collective_then_attitude():
    k = jnp.array([0.0, 0.0, 0.0, 0.3])
    # A collective far beyond what four rotors give: clipped, attitude kept.
    U = jnp.array([40.0, 5.0, -3.0, 0.0])
    F = aftc.allocate(P, U, k, 0.9)
    Ud = _delivered_U(F, k)
    assert Ud[0] < 40.0
    np.testing.assert_allclose(Ud[1:3], [5.0, -3.0], rtol=1e-4)
    assert np.all(np.asarray(F) <= P.F_max + 1e-6) and np.all(np.asarray(F) >= 0)
    # An attitude demand no forces can meet: scaled down, its direction kept.
    U = jnp.array([P.g, 900.0, 300.0, 0.0])
    Ud = _delivered_U(aftc.allocate(P, U, k, 0.9), k)
    assert 0 < Ud[1] < 900.0
    assert Ud[2] / Ud[1] == pytest.approx(1 / 3, rel=1e-4)


def test_allocation_traces_under_jit_and_vmap():
    ks = jnp.array([[0.0, 0, 0, 0.15], [0.2, 0, 0, 0], [0, 0, 0.95, 0]])
    F = jax.jit(jax.vmap(lambda k: aftc.allocate(P, HOVER_U, k, 0.9)))(ks)
    assert np.all(np.isfinite(np.asarray(F)))
    # k above k_max is compensated as k_max.
    np.testing.assert_allclose(np.asarray(F[2]),
                               np.asarray(aftc.allocate(P, HOVER_U, ks[2].at[2].set(0.9), 0.9)))


CFG = SimConfig(square=Square(altitude=0.5, duration=30.0))


def test_before_a_fault_aftc_flies_as_smc():
    smc = get_controller("smc")
    scs = stack([make_scenario(P, noise=default_noise(), seed=s) for s in (1, 2)])
    a = make_rollout(CFG, "aftc")(aftc.default_gains(), P, scs)
    s = make_rollout(CFG, "smc")(smc.default_gains(), P, scs)
    for key in ("rmse", "max_err", "effort"):
        np.testing.assert_allclose(np.asarray(a[key]), np.asarray(s[key]), rtol=1e-4)
    assert np.all(np.isinf(np.asarray(a["ctrl"]["switch_time"])))


def test_oracle_switches_at_the_onset_of_a_nonzero_fault_only():
    faults = [rotor_fault(4, 0.15, 20.0), rotor_fault(4, 0.0, 20.0), no_fault()]
    scs = stack([make_scenario(P, seed=s, fault=f) for s, f in enumerate(faults)])
    out = make_rollout(CFG.replace(noise=False), "aftc_oracle")(aftc.default_gains(), P, scs)
    sw = np.asarray(out["ctrl"]["switch_time"])
    assert sw[0] == pytest.approx(20.0) and np.isinf(sw[1:]).all()


def test_fdd_aftc_survives_an_intermittent_fault():
    """Flags follow an intermittent 25 % loss of rotor 2; the flight stays on the square."""
    f = rotor_fault(2, 0.25, 11.0, "intermittent", period=4.0, duty=0.5)
    sc = stack([make_scenario(P, noise=default_noise(), seed=9, fault=f)])
    out = make_rollout(CFG, "aftc")(aftc.default_gains(), P, sc)
    c = out["ctrl"]
    assert int(c["fdd_rotor"][0]) == 2 and 11.0 <= float(c["fdd_time"][0]) < 11.3
    # Present during [11, 13), [15, 17), ..., [27, 29): by 30 s the flag has cleared again.
    assert int(c["fdd_n_flagged"][0]) == 0
    assert not bool(out["crashed"][0]) and float(out["max_err"][0]) < 0.1
