"""Scenario sampling: reproducible, chunk-independent, one stream per factor, right laws."""

import numpy as np
import pytest
from scipy import stats as sps

from qbjax.core.params import Params
from qbjax.study import parse_study
from qbjax.study.sampling import factor_table, sample_scenarios

N = 4000
STUDY = {
    "controllers": ["smc"],
    "seed": 3,
    "sim": {"duration": 84.0},
    "uncertainty": {
        "m": {"dist": "uniform", "pct": 10},
        "Jx": {"dist": "normal", "pct": 5},
        "Jz": {"dist": "truncnormal", "mean": 0.04, "std": 0.004, "low": 0.037, "high": 0.05},
        "c": {"dist": "identified"},
        "Jr": {"dist": "lognormal", "median": 3e-5, "sigma": 0.5},
    },
    "noise": {"preset": "default", "z": {"bias": {"dist": "normal", "mean": 0.01, "std": 0.002}},
              "delay": {"dist": "choice", "values": [0.0, 0.01, 0.02], "weights": [2, 1, 1]}},
    "disturbance": {"gyro_mean": {"dist": "randint", "low": -2, "high": 3}},
    "initial": {"psi": {"dist": "uniform", "low": -0.1, "high": 0.1}},
    "fault": {"rotor": [2, 4], "magnitude": {"dist": "uniform", "low": 0.1, "high": 0.6},
              "onset": {"dist": "uniform", "low": 10, "high": 70},
              "shape": ["abrupt", "intermittent"], "probability": 0.75},
}


@pytest.fixture(scope="module")
def drawn():
    study = parse_study(STUDY)
    sc, extra = sample_scenarios(study, np.arange(N))
    return study, sc, factor_table(sc, extra, study.sim.dt_control)


def ks(x, cdf):
    return sps.kstest(x, cdf).pvalue


def test_distributions_follow_their_laws(drawn):
    _, _, t = drawn
    p = Params()
    # Kolmogorov-Smirnov against SciPy's distributions (fixed seed: deterministic; a wrong
    # law gives p-values of ~1e-10 and below at n = 4000). Over seeds the p-values of these
    # streams are uniform, as they should be; a seed is 1-in-1000 unlucky per check.
    assert ks(t["p_m"], sps.uniform(0.9 * p.m, 0.2 * p.m).cdf) > 1e-3
    assert ks(t["p_Jx"], sps.norm(p.Jx, 0.05 * p.Jx).cdf) > 1e-3
    a, b = (0.037 - 0.04) / 0.004, (0.05 - 0.04) / 0.004
    assert ks(t["p_Jz"], sps.truncnorm(a, b, loc=0.04, scale=0.004).cdf) > 1e-3
    assert t["p_Jz"].min() >= 0.037 and t["p_Jz"].max() <= 0.05
    assert ks(t["p_Jr"], sps.lognorm(0.5, scale=3e-5).cdf) > 1e-3
    assert ks(t["noise_bias_z"], sps.norm(0.01, 0.002).cdf) > 1e-3
    assert ks(t["init_psi"], sps.uniform(-0.1, 0.2).cdf) > 1e-3
    # Identified: log-normal, truncated at +-2 sigma of log.
    lc = np.log(t["p_c"] / p.c)
    s = parse_study(STUDY).uncertainty["c"].sigma
    assert np.abs(lc).max() <= 2 * s + 1e-6
    assert ks(lc / s, sps.truncnorm(-2, 2).cdf) > 1e-3
    # Discrete laws: frequencies within 4 standard errors.
    delay = t["noise_delay"]
    for v, prob in ((0.0, 0.5), (0.01, 0.25), (0.02, 0.25)):
        f = np.isclose(delay, v).mean()
        assert abs(f - prob) < 4 * np.sqrt(prob * (1 - prob) / N), (v, f)
    g = t["dist_gyro_mean"]
    assert set(np.unique(g)) == {-2.0, -1.0, 0.0, 1.0, 2.0, 3.0}
    assert np.all(np.abs(np.bincount((g + 2).astype(int)) / N - 1 / 6) < 4 * np.sqrt(5 / 36 / N))


def test_fault_factors(drawn):
    _, sc, t = drawn
    has = t["fault_rotor"] > 0
    assert abs(has.mean() - 0.75) < 4 * np.sqrt(0.75 * 0.25 / N)
    assert set(np.unique(t["fault_rotor"][has])) == {2, 4}
    assert abs((t["fault_rotor"][has] == 2).mean() - 0.5) < 0.05
    assert np.all(np.isinf(t["fault_onset"][~has])) and np.all(t["fault_k"][~has] == 0)
    assert np.all(t["fault_shape"][~has] == "none")
    assert set(np.unique(t["fault_shape"][has])) == {"abrupt", "intermittent"}
    assert ks(t["fault_k"][has], sps.uniform(0.1, 0.5).cdf) > 1e-3
    assert ks(t["fault_onset"][has], sps.uniform(10, 60).cdf) > 1e-3
    # The loss sits on the drawn rotor only.
    k = np.asarray(sc.fault.k)
    rotor = t["fault_rotor"]
    for j in range(4):
        np.testing.assert_array_equal(k[:, j], np.where(rotor == j + 1, t["fault_k"], 0.0))
    # The sensor delay is whole control periods.
    np.testing.assert_array_equal(np.asarray(sc.noise.delay), np.round(t["noise_delay"] / 0.005))


def test_draws_depend_only_on_seed_and_index(drawn):
    study, sc, t = drawn
    idx = np.array([3999, 17, 5, 6, 7, 2500])
    sc2, extra2 = sample_scenarios(study, idx)
    t2 = factor_table(sc2, extra2, study.sim.dt_control)
    for k in t:
        np.testing.assert_array_equal(t2[k], t[k][idx], err_msg=k)
    np.testing.assert_array_equal(np.asarray(sc2.key), np.asarray(sc.key)[idx])
    # Another seed: other draws.
    other = parse_study({**STUDY, "seed": 4})
    sc3, extra3 = sample_scenarios(other, np.arange(5))
    assert not np.array_equal(np.asarray(sc3.params.m), t["p_m"][:5])
    assert not np.array_equal(np.asarray(sc3.key), np.asarray(sc.key)[:5])


def test_each_factor_has_its_own_stream(drawn):
    """Adding or removing a factor leaves the draws of every other factor unchanged."""
    _, _, t = drawn
    fewer = {**STUDY, "uncertainty": {"m": STUDY["uncertainty"]["m"]}, "initial": {}}
    s = parse_study(fewer)
    sc, extra = sample_scenarios(s, np.arange(50))
    t2 = factor_table(sc, extra, s.sim.dt_control)
    for k in ("p_m", "noise_bias_z", "fault_k", "fault_onset", "fault_rotor", "dist_gyro_mean"):
        np.testing.assert_array_equal(t2[k], t[k][:50], err_msg=k)
    assert np.all(t2["p_Jx"] == np.float32(Params().Jx))
    assert np.all(t2["init_psi"] == 0.0)


def test_fixed_study_is_the_nominal_scenario():
    s = parse_study({"controllers": ["smc"], "sim": {"drag": False}, "params": {"m": 1.5}})
    sc, extra = sample_scenarios(s, np.arange(3))
    t = factor_table(sc, extra, s.sim.dt_control)
    assert np.all(t["p_m"] == 1.5) and np.all(t["p_dx"] == 0.0)
    assert np.all(t["fault_rotor"] == 0) and np.all(np.isinf(t["fault_onset"]))
    assert np.all(np.asarray(sc.noise.sigma) == 0.0) and np.all(np.asarray(sc.init) == 0.0)
    # Distinct sensor streams per rollout even without noise (a later noisy run reuses them).
    keys = np.asarray(sc.key)
    assert len({tuple(k) for k in keys}) == 3
