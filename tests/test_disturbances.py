"""The disturbances of a real flight (`qbjax.core.scenario.Rough`): the OU processes' statistics
against theory, thrust noise and gain errors, the ground effect by hand, calm studies flown
bit for bit as before, gradients against central differences, and bounds in the config."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import QUICK_COMPILE

from qbjax.core import plant
from qbjax.core.controllers import get_controller
from qbjax.core.params import Params
from qbjax.core.reference import Square
from qbjax.core.rng import ROUGH_SLOTS, rotor_gains, rough_noise, sensor_noise
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import (
    OU,
    GroundEffect,
    Rough,
    default_noise,
    make_rough,
    make_scenario,
    ou_coefficients,
    ou_step,
    stack,
    thrust_factor,
)
from qbjax.errors import ConfigError
from qbjax.study import parse_study
from qbjax.study.sampling import rough_terms, sample_scenarios
from qbjax.sweep import sim_config

DTC = 0.005  # control period [s]: the OU processes are sampled at this rate
F32 = jnp.float32


def _keys(n: int, seed: int = 0) -> jnp.ndarray:
    """(2, n) key data, batch last (the rollout's layout)."""
    return jax.random.key_data(jax.random.split(jax.random.key(seed), n)).T


def _ou_series(tau: float, n: int, keys, slot: int = 0) -> np.ndarray:
    """(R, n) unit OU series of the rollout's own generator and step, one per key."""
    coef = ou_coefficients(jnp.asarray(tau, F32), DTC)
    x0 = rough_noise(keys, jnp.asarray(0), (slot,), F32)[0]

    def step(x, k):
        x_new = ou_step(x, rough_noise(keys, k, (slot,), F32)[0], coef)
        return x_new, x_new

    _, xs = jax.lax.scan(step, x0, jnp.arange(1, n, dtype=jnp.int32))
    return np.concatenate([np.asarray(x0)[None], np.asarray(xs)]).T.astype(np.float64)


@pytest.fixture(scope="module")
def fast_series():
    return _ou_series(0.05, 20_000, _keys(32))  # a = exp(-0.1) = 0.905


@pytest.mark.parametrize("tau, tol_var, lags", [(0.05, 0.05, (1, 5, 20, 50)),
                                                (0.5, 0.12, (1, 20, 100, 300))])
def test_ou_variance_and_autocorrelation_match_theory(tau, tol_var, lags, fast_series):
    sigma = 0.3
    x = sigma * (fast_series if tau == 0.05 else _ou_series(tau, 20_000, _keys(32, 1)))
    # Stationary from the first sample on: x_0 = sigma n_0, so no burn-in is dropped.
    assert np.var(x[:, 0]) == pytest.approx(sigma ** 2, rel=0.8)  # 32 samples: loose
    assert np.mean(x) == pytest.approx(0.0, abs=0.1 * sigma)
    assert np.mean(x * x) == pytest.approx(sigma ** 2, rel=tol_var)
    xc = x - x.mean(axis=1, keepdims=True)
    var = np.mean(xc * xc)
    for k in lags:
        rho = np.mean(xc[:, :-k] * xc[:, k:]) / var
        # Theory: corr(x_i, x_{i+k}) = a^k = exp(-k dt / tau), at every lag (exact step).
        assert rho == pytest.approx(np.exp(-k * DTC / tau), abs=0.035), k


def test_ou_coefficients_are_the_exact_step():
    a, c = ou_coefficients(jnp.asarray(2.0, jnp.float32), DTC)
    assert float(a) == pytest.approx(np.exp(-DTC / 2.0), rel=1e-7)
    assert float(c) == pytest.approx(np.sqrt(1.0 - np.exp(-2 * DTC / 2.0)), rel=1e-5)
    assert float(a) ** 2 + float(c) ** 2 == pytest.approx(1.0, abs=1e-6)  # variance kept


def test_thrust_noise_mean_and_variance(fast_series):
    s = 0.05
    f = np.asarray(thrust_factor(s, jnp.asarray(fast_series, F32)), np.float64)
    assert f.mean() == pytest.approx(1.0, abs=0.003)
    assert f.std() == pytest.approx(s, rel=0.05)
    # The four rotors' noises are independent: different slots, uncorrelated.
    other = _ou_series(0.05, 20_000, _keys(32), slot=ROUGH_SLOTS["rotor"][1])
    r = np.corrcoef(fast_series.ravel(), other.ravel())[0, 1]
    assert abs(r) < 0.03


_gains = jax.jit(lambda std, keys: rotor_gains(Rough(rotor_gain_std=std), keys, F32))
_rough_noise = jax.jit(rough_noise, static_argnums=(2, 3))


def test_rotor_gain_errors_statistics_and_reproducibility():
    R, std = 20_000, 0.04
    keys = _keys(R, 7)
    g = np.asarray(_gains(jnp.full((R,), std, F32), keys))
    assert g.shape == (4, R)
    assert g.mean() == pytest.approx(1.0, abs=4 * std / np.sqrt(4 * R))
    assert g.std(axis=1) == pytest.approx([std] * 4, rel=0.03)
    c = np.corrcoef(g)
    assert np.all(np.abs(c[np.triu_indices(4, 1)]) < 0.03)  # independent per rotor
    again = np.asarray(_gains(jnp.full((5,), std, F32), keys[:, :5]))
    np.testing.assert_array_equal(again, g[:, :5])  # depends on the key only


def test_noise_streams_separate_from_the_sensors_and_from_each_other():
    keys = _keys(2000, 3)
    k = jnp.asarray(11)
    every = _rough_noise(keys, k, tuple(range(10)), F32)
    for term, slots in ROUGH_SLOTS.items():  # a term draws the same whatever else exists
        np.testing.assert_array_equal(_rough_noise(keys, k, slots, F32),
                                      every[slots[0]: slots[-1] + 1], err_msg=term)
    sens = np.asarray(jax.jit(sensor_noise, static_argnums=(2, 3))(keys, k, "threefry", F32))
    r = np.corrcoef(np.concatenate([np.asarray(every), sens]))
    off = r[np.triu_indices(22, 1)]
    assert np.all(np.abs(off) < 0.1)  # 2,000 draws: |r| ~ 0.022 by chance


def test_ground_effect_factor_by_hand():
    R, h = 0.127, 0.15

    def hand(z_r):  # Cheeseman-Bennett, capped at z_r = R / 2
        rho = R / (4 * max(z_r, R / 2))
        return 1.0 / (1.0 - rho * rho)

    ge = lambda z, radius=R, height=h: float(plant.ground_effect(  # noqa: E731
        jnp.asarray(z, jnp.float64), radius, height))
    with jax.enable_x64(True):
        assert ge(0.4) == pytest.approx(1.0 / (1.0 - (R / 2.2) ** 2), rel=1e-12)  # hover
        assert ge(0.4) == pytest.approx(1.0033436, rel=1e-6)
        assert ge(R - h) == pytest.approx(16.0 / 15.0, rel=1e-12)  # z_r = R: rho = 1/4
        assert ge(0.0, height=R / 2) == pytest.approx(4.0 / 3.0, rel=1e-12)  # at the cap
        assert ge(0.0, height=0.0) == pytest.approx(4.0 / 3.0, rel=1e-12)  # finite, capped
        assert ge(-0.01, height=0.0) == pytest.approx(4.0 / 3.0, rel=1e-12)
        for z in (0.0, 0.05, 0.2, 1.0, 3.0):
            assert ge(z) == pytest.approx(hand(z + h), rel=1e-12)
        assert ge(0.0, radius=0.0) == 1.0  # off: exactly one


def test_plant_terms_enter_as_stated():
    p = Params()
    x = plant.hover_state(p, z=0.3)
    F = x[plant.F_SLICE]
    eff = jnp.ones(4)
    vf = jax.jit(plant.vector_field)
    base = vf(x, F, p, eff)
    R, h = 0.127, 0.15
    ge = vf(x, F, p, eff, 0.0, 0.0, None, (jnp.asarray(R), jnp.asarray(h)))
    fac = 1.0 / (1.0 - (R / (4 * (0.3 + h))) ** 2)
    assert float(ge[plant.ZD]) == pytest.approx(p.g * (fac - 1.0), rel=1e-4)
    tq = vf(x, F, p, eff, 0.0, 0.0, jnp.asarray([0.3, -0.2, 0.1]))
    d = np.asarray(tq - base)
    np.testing.assert_allclose(d[[plant.THD, plant.PHD, plant.PSD]], [0.3, -0.2, 0.1],
                               rtol=1e-6)
    assert np.all(d[[i for i in range(16) if i not in (plant.THD, plant.PHD, plant.PSD)]] == 0)


# --- Rollouts --------------------------------------------------------------------------

ZERO_KEYS = {"turb_force_sigma_x": 0.0, "turb_torque_sigma_phi": 0.0, "rotor_noise_sigma": 0.0,
             "rotor_gain_std": 0.0, "ground_effect_radius": 0.0, "turb_force_tau": 2.0}


def _study(controllers, disturbance=None):
    return parse_study({
        "controllers": controllers, "seed": 5, "sim": {"duration": 3.0, "altitude": 0.4},
        "noise": {"preset": "default"}, "uncertainty": {"m": {"dist": "uniform", "pct": 5}},
        "fault": {"rotor": 4, "magnitude": 0.15, "onset": 1.5},
        "disturbance": {"gyro_amp": 20.0, "gyro_freq": 0.5, **(disturbance or {})},
    })


def _fly(study, controller, scs):
    f = make_rollout(sim_config(study), controller)
    gains = get_controller(controller).default_gains()
    return jax.tree.map(np.asarray, f(gains, study.nominal(), scs))


def _assert_same(a, b):
    for k in a:
        if k != "ctrl":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for k in a["ctrl"]:
        np.testing.assert_array_equal(a["ctrl"][k], b["ctrl"][k], err_msg=k)


@pytest.mark.parametrize("controller", ["smc", "aftc"])
def test_zero_intensity_flies_todays_rollout_bit_for_bit(controller):
    calm, zero = _study([controller]), _study([controller], ZERO_KEYS)
    assert rough_terms(zero) == ()
    idx = jnp.arange(4)
    sc_calm, sc_zero = sample_scenarios(calm, idx)[0], sample_scenarios(zero, idx)[0]
    assert sc_zero.rough is None  # no term: the program of a study without them
    _assert_same(_fly(calm, controller, sc_calm), _fly(zero, controller, sc_zero))


def test_present_terms_at_zero_fly_the_same_and_nonzero_ones_do_not():
    study = _study(["smc"])
    scs = sample_scenarios(study, jnp.arange(4))[0]
    calm = _fly(study, "smc", scs)

    def rough(**kw):
        r = make_rough(force_sigma=0.0, torque_sigma=0.0, rotor_sigma=0.0, rotor_gain_std=0.0)
        r = r.replace(**kw)
        return scs.replace(rough=jax.tree.map(lambda v: jnp.broadcast_to(v, (4, *v.shape)), r))

    _assert_same(calm, _fly(study, "smc", rough()))  # same numbers, traced leaves
    a = lambda v: jnp.asarray(v, F32)  # noqa: E731  (strong dtypes: no recompilation)
    for kw in ({"force": OU(a([0.05, 0.0, 0.0]), a(0.5))},
               {"torque": OU(a([0.0, 0.3, 0.0]), a(0.1))},
               {"rotor": OU(a(0.03), a(0.05))},
               {"rotor_gain_std": a(0.02)}):
        out = _fly(study, "smc", rough(**kw))
        assert not np.array_equal(out["win_var"], calm["win_var"], equal_nan=True), kw


def test_sampler_builds_the_terms_of_the_study_reproducibly():
    study = _study(["smc"], {"turb_force_sigma_y": {"dist": "uniform", "low": 0.0, "high": 0.1},
                             "turb_torque_sigma_psi": 0.2, "ground_effect_radius": 0.127})
    assert rough_terms(study) == ("force", "torque", "ground")
    scs = sample_scenarios(study, jnp.arange(6))[0]
    r = scs.rough
    assert r.rotor is None and r.rotor_gain_std is None
    assert r.force.sigma.shape == (6, 3) and r.force.tau.shape == (6,)
    np.testing.assert_array_equal(r.force.sigma[:, [0, 2]], 0.0)
    s_y = np.asarray(r.force.sigma[:, 1])
    assert np.all((s_y >= 0) & (s_y <= 0.1)) and np.unique(s_y).size == 6
    np.testing.assert_allclose(r.force.tau, 0.5)  # default correlation times
    np.testing.assert_allclose(r.torque.tau, 0.1)
    np.testing.assert_allclose(r.torque.sigma, np.tile([0.0, 0.0, 0.2], (6, 1)))
    np.testing.assert_allclose(r.ground.height, 0.15)
    part = sample_scenarios(study, jnp.arange(3, 5))[0].rough  # other batch, same draws
    np.testing.assert_array_equal(part.force.sigma, r.force.sigma[3:5])


def test_gradient_of_window_variance_matches_central_differences():
    """d/dtheta of mean log win_var (x, y, z) through the rollout, every rough term and the
    sensor sigma, against central differences (float64, SMC with smoothed switching)."""
    with jax.enable_x64(True):
        f64 = jnp.float64
        cfg = SimConfig(square=Square(duration=2.0), smooth=1.0, dtype="float64")
        p = Params().astype(f64)
        gains = jax.tree.map(lambda v: jnp.asarray(v, f64), get_controller("smc").default_gains())
        B = 2
        base = stack([make_scenario(p, noise=default_noise(dtype=f64), seed=s, dtype=f64)
                      for s in range(B)])
        f = make_rollout(cfg, "smc")
        bc = lambda v, *shape: jnp.broadcast_to(v, (B, *shape))  # noqa: E731

        def loss(th):
            rough = Rough(force=OU(bc(th[0:3], 3), bc(th[3])),
                          torque=OU(bc(jnp.stack([th[4], th[4], 0.5 * th[4]]), 3), bc(th[5])),
                          rotor=OU(bc(th[6]), bc(th[7])), rotor_gain_std=bc(th[8]),
                          ground=GroundEffect(bc(th[9]), bc(jnp.asarray(0.15, f64))))
            noise = base.noise.replace(sigma=base.noise.sigma * th[10])
            out = f(gains, p, base.replace(rough=rough, noise=noise))
            return jnp.mean(jnp.log(out["win_var"][:, 5, :]))  # the overall window

        th = jnp.asarray([0.05, 0.04, 0.02, 0.5, 0.3, 0.1, 0.03, 0.05, 0.02, 0.127, 1.0], f64)
        # Compiled with QUICK_COMPILE (conftest): a fraction of the compile time.
        g = np.asarray(jax.jit(jax.grad(loss)).lower(th).compile(QUICK_COMPILE)(th))
        assert np.all(np.isfinite(g))
        fl = loss  # the rollout inside is jitted (compiled once for all evaluations)
        for i in range(th.size):
            h = 1e-5 * float(th[i])
            e = jnp.zeros_like(th).at[i].set(h)
            fd = float(fl(th + e) - fl(th - e)) / (2 * h)
            assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-6), i


@pytest.mark.parametrize("key, value, match", [
    ("turb_force_sigma_x", -0.1, "must lie in \\[0.0, 10.0\\]"),
    ("turb_torque_sigma_phi", {"dist": "normal", "mean": 0.1, "std": 0.1}, "intensity"),
    ("rotor_noise_sigma", -0.01, "rotor_noise_sigma"),
    ("rotor_gain_std", 0.6, "must lie in"),
    ("ground_effect_radius", -0.1, "ground_effect_radius"),
    ("turb_force_tau", 0.005, "correlation time"),
    ("turb_torque_tau", 11.0, "correlation time"),
    ("rotor_noise_tau", {"dist": "uniform", "low": 0.001, "high": 0.1}, "0.01, 10"),
    ("turb_force_sigma_w", 0.1, "unknown key"),
])
def test_bad_disturbance_config_is_refused(tmp_path, key, value, match):
    import yaml

    from qbjax.study import load_study

    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"controllers": ["smc"], "disturbance": {key: value}}))
    with pytest.raises(ConfigError, match=match) as e:
        load_study(path)
    assert str(path) in str(e.value) and f"disturbance.{key}" in str(e.value)
