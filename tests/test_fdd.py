"""The effectiveness estimator: its model against the plant, isolation, delay, false alarms."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core.controllers import fdd, get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import default_noise, make_scenario, no_fault, rotor_fault, stack

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))

P = nominal_params()
AFTC = get_controller("aftc")


def _estimate_offline(meas, F_cmd, dt, prm=None):
    """Run the estimator over a recorded flight (the commands the plant was sent)."""
    prm = fdd.default_params() if prm is None else prm

    def step(st, xs):
        m, f, t = xs
        st = fdd.update(prm, P, st, m, t, dt)
        return fdd.record_command(P, st, f), st.xhat[fdd.N_V:]

    ts = jnp.arange(meas.shape[0], dtype=meas.dtype) * dt
    return jax.lax.scan(step, fdd.init(prm, P), (meas, F_cmd, ts))


def test_rotor_lag_copy_is_exact_for_a_held_command():
    """F_bar is the mean of F_cmd + (F0 - F_cmd) exp(-omega t) over the period (by quadrature)."""
    prm = fdd.default_params()
    st = fdd.init(prm, P)._replace(F_lag=jnp.array([1.0, 2.0, 3.0, 4.0]),
                                   F_prev=jnp.array([3.5, 3.5, 0.0, 8.0]))
    dt = 0.005
    st1 = fdd.update(prm, P, st, jnp.zeros(12), 0.0, dt)
    w = float(P.omega_act)
    tau = np.linspace(0.0, dt, 20001)
    F0, Fc = np.asarray(st.F_lag, float), np.asarray(st.F_prev, float)
    traj = Fc[:, None] + (F0 - Fc)[:, None] * np.exp(-w * tau)[None, :]
    np.testing.assert_allclose(np.asarray(st1.F_lag), traj[:, -1], rtol=1e-6)
    # Mean over the period (the estimator's F_bar), recomputed from the state it returns.
    F_bar = Fc + (F0 - Fc) * (1 - np.exp(-w * dt)) / (w * dt)
    np.testing.assert_allclose(np.trapezoid(traj, tau, axis=1) / dt, F_bar, rtol=1e-8)


def test_update_is_the_textbook_kalman_step():
    """The entry-by-entry filter equals A P A' + Q, K = P C' S^-1 written with NumPy matrices."""
    rng = np.random.default_rng(3)
    prm = fdd.default_params()
    Lc = rng.normal(size=(8, 8)) * 0.02
    P0 = Lc @ Lc.T + np.diag(np.full(8, 1e-4))
    meas_prev = rng.normal(size=12) * 0.05
    meas = meas_prev + rng.normal(size=12) * 0.01
    meas_prev[4], meas[4] = 1.0, 1.01  # airborne: the filter runs
    dt = 0.005
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), P)
        prm64 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64)
                             if jnp.issubdtype(v.dtype, jnp.floating) else v, prm)
        st = fdd.init(prm64, p64, jnp.float64)._replace(
            xhat=jnp.asarray(np.r_[rng.normal(size=4) * 0.1, 1.0 - 0.1 * rng.random(4)]),
            P=jnp.asarray(P0), F_lag=jnp.asarray(3.0 + rng.random(4)),
            F_prev=jnp.asarray(3.0 + rng.random(4)), meas_prev=jnp.asarray(meas_prev),
            started=jnp.asarray(True))
        out = fdd.update(prm64, p64, st, jnp.asarray(meas), 0.3, dt)
        x_got, P_got = np.asarray(out.xhat), np.asarray(out.P)
        mid = 0.5 * (meas_prev + meas)
        M = np.asarray(fdd.input_matrix(p64, jnp.asarray(mid)))
        b = np.asarray(fdd.known_accel(p64, jnp.asarray(mid)))
    w = float(P.omega_act) * dt
    Fl, Fp = np.asarray(st.F_lag), np.asarray(st.F_prev)
    F_bar = Fp + (Fl - Fp) * (1.0 - np.exp(-w)) / w
    H = M * F_bar[None, :]
    x = np.asarray(st.xhat)
    A = np.block([[np.eye(4), dt * H], [np.zeros((4, 4)), np.eye(4)]])
    Q = np.diag(np.r_[(np.asarray(prm.q_acc, np.float64) * dt) ** 2,
                      np.full(4, float(prm.q_eta) ** 2 * dt)])
    x_pred = np.r_[x[:4] + dt * (b + H @ x[4:]), x[4:]]
    P_pred = A @ P0 @ A.T + Q
    C = np.hstack([np.eye(4), np.zeros((4, 4))])
    S = C @ P_pred @ C.T + np.diag(np.asarray(prm.sigma_v, np.float64) ** 2)
    K = P_pred @ C.T @ np.linalg.inv(S)
    y = meas[list(fdd.VEL_IDX)]
    np.testing.assert_allclose(x_got, x_pred + K @ (y - C @ x_pred), rtol=0, atol=1e-12)
    np.testing.assert_allclose(P_got, (np.eye(8) - K @ C) @ P_pred, rtol=0, atol=1e-12)


def test_covariance_as_entries_runs_the_same_filter_as_the_matrix():
    """`FDDState.P` as its 36 upper entries (what `init` gives the rollout) or as the (8, 8)
    matrix: the same update, number for number, in the form it was given; and the
    gradient through the entries is the matrix form's (summed over the mirrored pair)."""
    rng = np.random.default_rng(5)
    prm = fdd.default_params()
    Lc = rng.normal(size=(8, 8)) * 0.02
    P0 = jnp.asarray(Lc @ Lc.T + np.diag(np.full(8, 1e-4)), jnp.float32)
    meas_prev = rng.normal(size=12) * 0.05
    meas = meas_prev + rng.normal(size=12) * 0.01
    meas_prev[4], meas[4] = 1.0, 1.01
    base = fdd.init(prm, P)._replace(
        xhat=jnp.asarray(np.r_[rng.normal(size=4) * 0.1, 1.0 - 0.1 * rng.random(4)],
                         jnp.float32),
        F_lag=jnp.asarray(3.0 + rng.random(4), jnp.float32),
        F_prev=jnp.asarray(3.0 + rng.random(4), jnp.float32),
        meas_prev=jnp.asarray(meas_prev, jnp.float32), started=jnp.asarray(True))
    assert isinstance(base.P, tuple) and len(base.P) == len(fdd.UPPER) == 36
    entries = tuple(P0[i, j] for i, j in fdd.UPPER)
    m = jnp.asarray(meas, jnp.float32)
    as_matrix = fdd.update(prm, P, base._replace(P=P0), m, 0.3, 0.005)
    as_entries = fdd.update(prm, P, base._replace(P=entries), m, 0.3, 0.005)
    assert isinstance(as_entries.P, tuple) and as_matrix.P.shape == (8, 8)
    np.testing.assert_array_equal(np.asarray(fdd.covariance(as_entries)),
                                  np.asarray(as_matrix.P))
    np.testing.assert_array_equal(np.asarray(as_entries.xhat), np.asarray(as_matrix.xhat))
    assert float(as_matrix.P[5, 1]) != float(P0[5, 1])  # the filter ran

    def loss(P_in):
        st = fdd.update(prm, P, base._replace(P=P_in), m, 0.3, 0.005)
        return jnp.sum(fdd.covariance(st) ** 2) + jnp.sum(st.xhat ** 2)

    g_mat = np.asarray(jax.grad(loss)(P0))
    g_ent = jax.grad(loss)(entries)
    for (i, j), g in zip(fdd.UPPER, g_ent, strict=True):
        want = g_mat[i, j] + (g_mat[j, i] if i != j else 0.0)
        np.testing.assert_allclose(float(g), want, rtol=1e-5, atol=1e-9)


def test_input_matrix_is_gamma_up_to_row_scales():
    M = np.asarray(fdd.input_matrix(P, jnp.zeros(12)))
    expect = np.array([
        np.ones(4) / P.m,
        np.array([1, -1, 0, 0]) * P.l / P.Jx,
        np.array([0, 0, 1, -1]) * P.l / P.Jy,
        np.array([1, 1, -1, -1]) * P.c / P.Jz,
    ])
    np.testing.assert_allclose(M, expect, rtol=1e-6)
    assert abs(np.linalg.det(M)) > 1e-3  # four channels separate four rotors


def test_noise_free_estimate_converges_to_the_true_effectiveness():
    """Offline on a recorded noise-free flight: healthy rotors stay at 1, rotor 3 goes to 0.8."""
    cfg = SimConfig(square=Square(altitude=0.5, duration=20.0), noise=False, record_every=1)
    sc = make_scenario(P, fault=rotor_fault(3, 0.2, 10.0))
    out = make_rollout(cfg, "smc")(get_controller("smc").default_gains(), P,
                                   jax.tree.map(lambda v: v[None], sc))
    rec = out["record"]
    st, eta = _estimate_offline(rec["meas"][0], rec["F_cmd"][0], cfg.dt_control)
    eta = np.asarray(eta)
    t = np.arange(len(eta)) * cfg.dt_control
    before = (t > 6.0) & (t < 10.0)
    after = t > 12.0
    np.testing.assert_allclose(eta[before], 1.0, atol=2e-3)
    np.testing.assert_allclose(eta[after], np.broadcast_to([1.0, 1.0, 0.8, 1.0], eta[after].shape),
                               atol=2e-3)
    assert int(st.det_rotor) == 3 and 10.0 <= float(st.det_time) < 10.3


PER_ROTOR = 4


def test_isolates_abrupt_faults_as_the_readme_states():
    """15 % abrupt loss of each rotor, 4 seeds each, onset 20 s (+ 13 ms steps, so that the
    onset falls at every phase of the control period), default noise, the 30 s flight of
    the AFTC closed-loop tests (`studies/aftc_compensation.py`, same compiled rollout).

    README: isolated in 85 ms median, 95 ms worst (results/chapter5). Held here: the right
    rotor every time, median delay <= 0.12 s for each rotor, no flight over 0.2 s, and the
    estimate 10 s after the onset within 0.01 of the true 15 % in the median flight and
    0.025 in every flight. (The flight ends inside the 30 s corner, where the estimate
    scatters most: 0.022 off in one of these 16; results/fdd/ has 0.014 at most mid-leg.)
    """
    import aftc_compensation

    cfg = aftc_compensation.sim_config()
    rotors = [r for r in (1, 2, 3, 4) for _ in range(PER_ROTOR)]
    onsets = 20.0 + 0.013 * np.arange(len(rotors))
    batch = stack([make_scenario(P, noise=default_noise(), seed=100 + i,
                                 fault=rotor_fault(r, 0.15, float(onsets[i])))
                   for i, r in enumerate(rotors)])
    out = jax.tree.map(np.asarray, make_rollout(cfg, "aftc")(AFTC.default_gains(), P, batch))
    c = out["ctrl"]
    np.testing.assert_array_equal(c["fdd_rotor"], rotors)
    # Delay by hand from the detector's own record and the onset the test set.
    delay = c["fdd_time"] - onsets.astype(np.float32)
    assert np.all(delay >= 0.0)
    np.testing.assert_allclose(c["fdd_delay"], delay, atol=1e-5)
    assert not np.any(c["fdd_false_alarm"]) and np.all(c["fdd_correct"])
    for r in (1, 2, 3, 4):
        assert np.median(delay[np.asarray(rotors) == r]) <= 0.12, r
    assert np.max(delay) < 0.2
    k_err = np.abs(c["fdd_k"] - 0.15)
    assert np.median(k_err) <= 0.01 and np.max(k_err) <= 0.025, k_err
    assert not np.any(out["crashed"])


N_HEALTHY = 300


def test_no_false_alarm_in_300_uncertain_windy_healthy_flights():
    """300 fault-free flights drawn from configs/fault15.yaml's full uncertainty (mass,
    inertias, arm, rotor bandwidth, yaw gain, rotor inertia, drag), its gyroscopic term and
    sensor noise, with wind and gusts added (`studies/fdd_study.py`'s WIND): no detection.
    With none in n = 300, the 95 % upper bound on the per-flight false-alarm rate is
    1 - 0.05^(1/300) = 1.0 %.

    Why 30 s flights suffice for this statistic: the estimator runs only above 0.15 m, and
    what drives its estimate off 1 is the model error times the excitation, largest at
    take-off and at the corners of the square; wind, gusts and noise are stationary. 30 s
    cover the take-off, the hover, the 15 s corner (y starts: roll) and the first half of
    the leg; the other corners are the same manoeuvre about the other axis or reversed.
    The full 84 s squares (both axes, the landing) are counted in results/fdd/
    (studies/fdd_study.py: 300 flights).
    """
    import fdd_study

    study = fdd_study.study_with_wind()
    batch = fdd_study.healthy_scenarios(study, np.arange(5000, 5000 + N_HEALTHY))
    assert float(np.max(np.abs(np.asarray(batch.disturbance.wind_mean[:, :2])))) > 0.15
    assert float(np.max(np.abs(np.asarray(batch.disturbance.gust_amp[:, :2])))) > 0.25
    assert float(np.std(np.asarray(batch.params.m))) > 0.05  # the uncertainty is there
    import aftc_compensation

    run = make_rollout(aftc_compensation.sim_config(), "aftc")
    out = run(AFTC.default_gains(), study.nominal(), batch)
    c = jax.tree.map(np.asarray, out["ctrl"])
    assert not np.any(np.asarray(out["crashed"]))
    assert not np.any(c["fdd_detected"]), np.nonzero(c["fdd_detected"])
    assert np.all(np.isinf(c["switch_time"]))
    assert 1 - 0.05 ** (1 / N_HEALTHY) == pytest.approx(0.00994, abs=1e-5)


def test_detection_report_by_hand():
    diag = {"fdd_time": jnp.array([19.0, 20.1, jnp.inf, 5.0]),
            "fdd_rotor": jnp.array([4, 4, 0, 2], jnp.int32)}
    faults = stack([rotor_fault(4, 0.15, 20.0), rotor_fault(4, 0.15, 20.0),
                    rotor_fault(4, 0.15, 20.0), no_fault()])
    rep = fdd.detection_report(diag, faults)
    np.testing.assert_array_equal(np.asarray(rep["false_alarm"]), [True, False, False, True])
    np.testing.assert_array_equal(np.asarray(rep["correct"]), [False, True, False, False])
    d = np.asarray(rep["delay"])
    assert d[1] == pytest.approx(0.1, abs=1e-5) and np.isnan(d[[0, 2, 3]]).all()
    one = fdd.detection_report(jax.tree.map(lambda v: v[1], diag), rotor_fault(4, 0.15, 20.0))
    assert bool(one["correct"]) and float(one["delay"]) == pytest.approx(0.1, abs=1e-5)
