"""The closed-loop rollout with SMC: the square, batching, precision, metrics, crashes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core import plant
from qbjax.core.controllers import get_controller
from qbjax.core.params import hover_force, nominal_params
from qbjax.core.reference import Ref, Square
from qbjax.core.rollout import SimConfig, make_rollout, reference_rows, rollout_one
from qbjax.core.scenario import Noise, make_scenario, rotor_fault, stack
from qbjax.errors import ConfigError

SMC = get_controller("smc")
SIGMA = jnp.array([2e-3, 1e-2, 2e-3, 1e-2, 2e-3, 1e-2, 5e-3, 2e-2, 5e-3, 2e-2, 5e-3, 2e-2])


def noise(scale=1.0):
    return Noise(SIGMA * scale, jnp.zeros(12), jnp.asarray(0, jnp.int32))


def test_smc_holds_hover_with_zero_command_error():
    p = nominal_params()
    x = plant.hover_state(p, 1.0)
    z3 = jnp.zeros(3)
    ref = Ref(jnp.array([0.0, 0.0, 1.0]), z3, z3, z3, z3, jnp.zeros(()))
    F, _ = SMC.control(SMC.default_gains(), p, x[:12], ref, SMC.init_state(None, p), 0.0, 0.005)
    np.testing.assert_allclose(np.asarray(F), float(hover_force(p)), rtol=1e-6)


def test_smc_flies_the_nominal_square():
    """Nominal square (Chapter 4 conditions, no drag, no noise): no crash, small errors.

    Bound: the legs are 0.1 m/s ramps and the position loop's bandwidth is ~1 rad/s, so the
    transient error at a corner is of order v / omega = 0.1 m; an RMSE over 3 cm or a
    window mean off by more than 1 cm would mean the loop does not track.
    """
    cfg = SimConfig(noise=False)
    p = nominal_params(drag=False)
    out = rollout_one(cfg, "smc", SMC.default_gains(), p, make_scenario(p))
    assert not bool(out["crashed"])
    assert float(out["max_err"]) < 0.1
    assert float(out["rmse"]) < 0.03
    ref_mean, _ = reference_rows(cfg)
    np.testing.assert_allclose(np.asarray(out["win_mean"])[:5], ref_mean[:5], atol=1e-2)
    assert float(out["flight_time"]) == pytest.approx(cfg.square.duration)


def _mixed_batch(duration=10.0):
    p = nominal_params()
    scs = [
        make_scenario(p, noise=noise(), seed=1),
        make_scenario(p.replace(m=1.6, Jx=0.035), noise=noise(2.0), seed=2,
                      fault=rotor_fault(4, 0.3, 4.0)),
        make_scenario(p.replace(c=0.03), seed=3, fault=rotor_fault(2, 0.2, 6.0, "incipient", 2.0),
                      init=jnp.zeros(12).at[0].set(0.05)),
    ]
    return SimConfig(square=Square(duration=duration)), scs


def test_batch_equals_the_same_rollouts_one_by_one():
    """Bit for bit: one by one, in the batch, and in a larger batch in reverse order."""
    cfg, scs = _mixed_batch()
    g = SMC.default_gains()
    p = nominal_params()
    run = make_rollout(cfg, "smc")
    batch = run(g, p, stack(scs))
    bigger = run(g, p, stack(scs[::-1] + scs + scs))
    n = len(scs)
    for i, sc in enumerate(scs):
        one = rollout_one(cfg, "smc", g, p, sc)
        for k in ("rmse", "max_err", "effort", "win_mean", "win_var", "pf_rmse"):
            np.testing.assert_array_equal(np.asarray(batch[k][i]), np.asarray(one[k]),
                                          err_msg=k)
            np.testing.assert_array_equal(np.asarray(bigger[k][n - 1 - i]),
                                          np.asarray(one[k]), err_msg=k)
    # The scenarios really differ.
    assert len({round(float(r), 6) for r in batch["rmse"]}) == 3


def test_per_vehicle_sums_do_not_depend_on_the_batch_size():
    """The metrics' sums and FLC's control law give the same columns in a batch of 64 and of
    2,048, bit for bit. Above about a thousand columns XLA:CPU hands a reduction over the
    leading axis to a library kernel of other rounding, which moved a rollout's error norm,
    effort and, through FLC's input matrix, its trajectory with the size of its batch."""
    from qbjax.core import metrics

    cfg = SimConfig(square=Square(duration=2.0))
    rng = np.random.default_rng(0)
    B = 2048
    x = jnp.asarray(rng.normal(0.0, 0.3, (16, B)), jnp.float32).at[4].add(0.5)
    F = jnp.asarray(rng.uniform(0.5, 4.0, (4, B)), jnp.float32)
    acc0 = jax.tree.map(lambda v: jnp.broadcast_to(v[..., None], (*v.shape, B)),
                        metrics.init_acc(jnp.float32))
    shift = jnp.zeros((6, 3), jnp.float32)

    def acc_step(acc, x, F):
        n = x.shape[-1]
        acc, en = metrics.accumulate(acc, cfg, jnp.float32(1.0), x, jnp.array([0.1, 0.2, 0.5]),
                                     F, F, jnp.ones((n,), bool), jnp.full((n,), 0.5),
                                     jnp.full((n,), 4.0), shift)
        return acc.err_sq, acc.effort, en

    flc = get_controller("flc")
    p = nominal_params()
    ref = Ref(jnp.array([0.1, 0.2, 0.5]), jnp.zeros(3), jnp.zeros(3), jnp.zeros(3),
              jnp.zeros(3), jnp.zeros(()))
    cstate = flc.init_state(flc.default_gains(), p)

    def control(meas):
        return jax.vmap(lambda m: flc.control(flc.default_gains(), p, m, ref, cstate, 1.0,
                                              0.005)[0], in_axes=-1, out_axes=-1)(meas)

    n = 64
    cut = lambda tree: jax.tree.map(lambda v: v[..., :n], tree)  # noqa: E731
    large = jax.jit(acc_step)(acc0, x, F) + (jax.jit(control)(x[:12]),)
    small = jax.jit(acc_step)(cut(acc0), x[:, :n], F[:, :n]) + (jax.jit(control)(x[:12, :n]),)
    for name, a, b in zip(("err_sq", "effort", "|e|", "flc"), large, small, strict=True):
        np.testing.assert_array_equal(np.asarray(a)[..., :n], np.asarray(b), err_msg=name)


def test_float32_agrees_with_float64():
    """Noise-free square, first 40 s: positions within 1e-4 m, RMSE within 0.1 %."""
    outs = {}
    for name, dt in (("float32", jnp.float32), ("float64", jnp.float64)):
        with jax.enable_x64(name == "float64"):
            cfg = SimConfig(square=Square(duration=40.0), noise=False, record_every=10,
                            dtype=name)
            p = nominal_params().astype(dt)
            g = jax.tree.map(lambda v, dt=dt: v.astype(dt), SMC.default_gains())
            outs[name] = jax.tree.map(np.asarray, rollout_one(cfg, "smc", g, p,
                                                              make_scenario(p, dtype=dt)))
    a, b = outs["float32"], outs["float64"]
    assert b["record"]["state"].dtype == np.float64
    assert np.abs(a["record"]["state"][:, [0, 2, 4]] - b["record"]["state"][:, [0, 2, 4]]).max() \
        < 1e-4
    assert float(a["rmse"]) == pytest.approx(float(b["rmse"]), rel=1e-3)


def test_metrics_accumulated_in_the_scan_match_the_recorded_trajectory():
    cfg = SimConfig(square=Square(duration=20.0), record_every=1)
    p = nominal_params()
    sc = make_scenario(p, noise=noise(), seed=7, fault=rotor_fault(4, 0.15, 12.0))
    out = jax.tree.map(np.asarray, rollout_one(cfg, "smc", SMC.default_gains(), p, sc))
    rec = out["record"]
    pos = rec["state"][:, [0, 2, 4]].astype(np.float64)
    e = np.linalg.norm(rec["ref"] - pos, axis=1)
    assert float(out["rmse"]) == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-5)
    assert float(out["max_err"]) == pytest.approx(e.max(), rel=1e-6)
    after = rec["t"] >= 12.0
    assert float(out["pf_rmse"]) == pytest.approx(np.sqrt(np.mean(e[after] ** 2)), rel=1e-5)
    w = (rec["t"] >= 5.0) & (rec["t"] <= 15.0)
    np.testing.assert_allclose(out["win_mean"][0], pos[w].mean(0), atol=1e-6)
    np.testing.assert_allclose(out["win_var"][0], pos[w].var(0), rtol=1e-3, atol=1e-9)
    effort = np.mean(np.sum(rec["F_cmd"].astype(np.float64) ** 2, axis=1))
    assert float(out["effort"]) == pytest.approx(effort, rel=1e-5)
    st = rec["state"].astype(np.float64)
    tilt = np.maximum(np.abs(st[:, plant.TH]), np.abs(st[:, plant.PH]))
    assert float(out["max_tilt"]) == pytest.approx(tilt.max(), rel=1e-6)
    rate = np.sqrt(np.mean(st[:, plant.THD] ** 2 + st[:, plant.PHD] ** 2))
    assert float(out["rate_rms"]) == pytest.approx(rate, rel=1e-5)
    assert tilt.max() > 0.01 and rate > 0.01  # the square's legs tilt the vehicle
    # Recovery: the last instant after onset where the error exceeded the tolerance.
    above = np.nonzero(after & (e > cfg.recovery_tol))[0]
    expect = 0.0 if len(above) == 0 else rec["t"][above[-1]] + cfg.dt_control - 12.0
    assert float(out["recovery_time"]) == pytest.approx(expect, abs=1e-6)


def test_a_lost_rotor_is_a_crash_with_finite_metrics():
    cfg = SimConfig(square=Square(duration=20.0), noise=False)
    p = nominal_params()
    out = rollout_one(cfg, "smc", SMC.default_gains(), p,
                      make_scenario(p, fault=rotor_fault(4, 1.0, 10.0)))
    assert bool(out["crashed"])
    assert 10.0 < float(out["crash_time"]) < 20.0
    assert int(out["crash_cause"]) in (1, 2, 3)
    for k in ("rmse", "max_err", "max_tilt", "rate_rms", "effort", "pf_rmse", "flight_time"):
        assert np.all(np.isfinite(np.asarray(out[k]))), k
    # The largest tilt is that of the state before the crash, short of the crash limit.
    assert float(out["max_tilt"]) < cfg.tilt_crash
    # Windows flown before the crash have statistics; the ones never reached say so.
    for k in ("win_mean", "win_var"):
        assert np.all(np.isfinite(np.asarray(out[k])[[0, 5]])), k
        assert np.all(np.isnan(np.asarray(out[k])[2:5])), k
    assert float(out["flight_time"]) == pytest.approx(float(out["crash_time"]), abs=0.01)


def test_sensor_noise_is_reproducible_from_the_key():
    cfg = SimConfig(square=Square(duration=6.0))
    p = nominal_params()
    f = make_rollout(cfg, "smc")
    batch = stack([make_scenario(p, noise=noise(), seed=s) for s in (1, 1, 2)])
    a = f(SMC.default_gains(), p, batch)
    assert float(a["rmse"][0]) == float(a["rmse"][1])
    assert float(a["rmse"][0]) != float(a["rmse"][2])


def test_bad_sim_configs_are_rejected():
    with pytest.raises(ConfigError, match="duration"):
        SimConfig(square=Square(duration=10.001))
    with pytest.raises(ConfigError, match="integrator"):
        SimConfig(integrator="rk45")
    with pytest.raises(ConfigError, match="record_every"):
        SimConfig(square=Square(duration=10.0), record_every=3)
