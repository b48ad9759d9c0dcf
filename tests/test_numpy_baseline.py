"""The NumPy baseline of the benchmark flies what the JAX rollout flies (a fair comparison)."""

import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core.controllers import get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import Disturbance, Noise, make_scenario, rotor_fault, stack

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))
import numpy_baseline as nb  # noqa: E402

SMC = get_controller("smc")
CFG = SimConfig(square=Square(duration=4.0), noise=False)
KEYS = ("rmse", "rmse_xyz", "max_err", "max_tilt", "rate_rms", "effort", "sat_time",
        "flight_time", "win_mean", "win_var", "pf_rmse", "pf_z_rmse", "pf_max_err",
        "recovery_time")


def _healthy_batch():
    """Flights that stay up: nominal, other mass and inertia, a mild incipient fault from an
    offset start, gyroscopic and wind disturbances."""
    p = nominal_params()
    z = jnp.zeros(())
    dist = Disturbance(z + 50.0, z + 20.0, z + 0.5, z, jnp.array([0.05, -0.03, 0.0]),
                       jnp.array([0.02, 0.02, 0.01]), z + 0.3, z + 1.0)
    return stack([
        make_scenario(p),
        make_scenario(p.replace(m=1.6, Jx=0.035, Jz=0.045)),
        make_scenario(p.replace(c=0.03), fault=rotor_fault(2, 0.2, 2.0, "incipient", 1.0),
                      init=jnp.zeros(12).at[0].set(0.05).at[2].set(-0.03)),
        make_scenario(p, disturbance=dist),
    ])


@pytest.fixture(scope="module")
def healthy():
    scs = _healthy_batch()
    p = nominal_params()
    return (make_rollout(CFG, "smc")(SMC.default_gains(), p, scs),
            nb.simulate(CFG, SMC.default_gains(), p, scs))


def test_numpy_baseline_agrees_with_the_jax_rollout(healthy):
    """Same plant, controller and metrics: float32 rounding apart, the same numbers.

    The two differ only in how sin/cos/arcsin are evaluated and in the order of a few
    float32 operations; over a 4 s flight that moves the metrics by ~1e-6 relative.
    """
    jx, npy = healthy
    assert not np.any(np.asarray(jx["crashed"])) and not np.any(npy["crashed"])
    for k in KEYS:
        a, b = np.asarray(jx[k], np.float64), np.asarray(npy[k], np.float64)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=k)
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-7, equal_nan=True, err_msg=k)
    np.testing.assert_array_equal(npy["has_fault"], np.asarray(jx["has_fault"]))
    # The scenarios differ, so agreement is not trivial.
    assert len({round(float(r), 6) for r in npy["rmse"]}) == 4


def test_numpy_baseline_crashes_where_the_jax_rollout_does():
    """A lost rotor: same crash cause; the crash instant within a few control periods (the
    run-up to a crash amplifies rounding differences)."""
    p = nominal_params()
    scs = stack([make_scenario(p, fault=rotor_fault(4, 1.0, 2.0))])
    jx = make_rollout(CFG, "smc")(SMC.default_gains(), p, scs)
    npy = nb.simulate(CFG, SMC.default_gains(), p, scs)
    assert bool(jx["crashed"][0]) and bool(npy["crashed"][0])
    assert int(jx["crash_cause"][0]) == int(npy["crash_cause"][0])
    assert abs(float(jx["crash_time"][0]) - float(npy["crash_time"][0])) <= 3 * CFG.dt_control


def test_per_rollout_loop_equals_the_vectorised_baseline():
    scs = _healthy_batch()
    p = nominal_params()
    cfg = SimConfig(square=Square(duration=1.0), noise=False)
    a = nb.simulate(cfg, SMC.default_gains(), p, scs)
    b = nb.simulate_per_rollout(cfg, SMC.default_gains(), p, scs)
    for k in KEYS:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-8, equal_nan=True, err_msg=k)


def test_numpy_baseline_runs_in_float32():
    scs = _healthy_batch()
    out = nb.simulate(SimConfig(square=Square(duration=0.5)), SMC.default_gains(),
                      nominal_params(), scs)
    for k in ("rmse", "effort", "win_mean"):
        assert out[k].dtype == np.float32, k


def test_sensor_noise_has_the_same_effect_in_both():
    """With noise on the sample values differ, the statistics must not: mean RMSE over 16
    rollouts within 15 %."""
    p = nominal_params()
    sigma = jnp.array([2e-3, 1e-2, 2e-3, 1e-2, 2e-3, 1e-2, 5e-3, 2e-2, 5e-3, 2e-2, 5e-3, 2e-2])
    scs = stack([make_scenario(p, noise=Noise(4 * sigma, jnp.zeros(12), jnp.asarray(0)),
                               seed=s) for s in range(16)])
    cfg = CFG.replace(noise=True)
    a = float(np.mean(np.asarray(make_rollout(cfg, "smc")(SMC.default_gains(), p, scs)["rmse"])))
    b = float(np.mean(nb.simulate(cfg, SMC.default_gains(), p, scs)["rmse"]))
    noiseless = float(np.asarray(make_rollout(CFG, "smc")(SMC.default_gains(), p, scs)["rmse"])[0])
    assert a > 1.2 * noiseless  # the noise matters at this level
    assert b == pytest.approx(a, rel=0.15)
