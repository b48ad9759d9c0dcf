"""The fault model: profiles by hand, zero faults, what the rollout delivers, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core.controllers import get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import (
    default_noise,
    effectiveness,
    fault_profile,
    make_fault,
    make_scenario,
    no_fault,
    rotor_fault,
    stack,
)

P = nominal_params()
SHORT = Square(altitude=0.5, duration=30.0)


def _batch1(sc):
    return jax.tree.map(lambda v: v[None], sc)


@pytest.mark.parametrize(
    ("fault", "times", "levels"),
    [
        # Abrupt: 0 before the onset, 1 from it on.
        (rotor_fault(4, 0.15, 20.0), [0.0, 19.995, 20.0, 50.0], [0, 0, 1, 1]),
        # Incipient over 4 s: (t - 20) / 4, then 1.
        (rotor_fault(4, 0.15, 20.0, "incipient", ramp=4.0),
         [19.0, 20.0, 21.0, 22.0, 23.0, 24.0, 30.0], [0, 0, 0.25, 0.5, 0.75, 1, 1]),
        # Intermittent, period 2 s, duty 0.25: on during [20, 20.5), [22, 22.5), ...
        (rotor_fault(4, 0.15, 20.0, "intermittent", period=2.0, duty=0.25),
         [19.9, 20.0, 20.25, 20.49, 20.51, 21.9, 22.0, 22.4, 22.6, 31.0],
         [0, 1, 1, 1, 0, 0, 1, 1, 0, 0]),
    ],
)
def test_profiles_by_hand(fault, times, levels):
    got = [float(fault_profile(fault, jnp.float32(t))) for t in times]
    np.testing.assert_allclose(got, levels, atol=1e-6)
    eff = np.stack([np.asarray(effectiveness(fault, jnp.float32(t))) for t in times])
    np.testing.assert_allclose(eff[:, :3], 1.0)
    np.testing.assert_allclose(eff[:, 3], 1.0 - 0.15 * np.asarray(levels), atol=1e-6)


def test_several_rotors_and_argument_checks():
    f = make_fault([0.1, 0.0, 0.0, 0.3], onset=5.0, shape="incipient", ramp=2.0)
    np.testing.assert_allclose(np.asarray(effectiveness(f, 6.0)), [0.95, 1, 1, 0.85], atol=1e-6)
    assert np.all(np.asarray(effectiveness(no_fault(), 1e3)) == 1.0)
    with pytest.raises(ValueError, match="shape"):
        rotor_fault(4, 0.1, 1.0, "sudden")
    with pytest.raises(ValueError, match="rotor"):
        rotor_fault(5, 0.1, 1.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        make_fault([0.0, 0.0, 0.0, 1.5], 1.0)
    with pytest.raises(ValueError, match="duty"):
        rotor_fault(1, 0.1, 1.0, "intermittent", duty=1.5)


def test_profile_vmaps_over_faults():
    faults = [rotor_fault(1, 0.2, 3.0), rotor_fault(2, 0.3, 4.0, "incipient", ramp=2.0),
              rotor_fault(3, 0.4, 1.0, "intermittent", period=1.0, duty=0.5)]
    t = jnp.float32(4.2)
    batched = jax.vmap(effectiveness, in_axes=(0, None))(stack(faults), t)
    one_by_one = jnp.stack([effectiveness(f, t) for f in faults])
    np.testing.assert_array_equal(np.asarray(batched), np.asarray(one_by_one))


PF_KEYS = {"has_fault", "pf_rmse", "pf_z_rmse", "pf_max_err", "recovery_time"}


@pytest.mark.parametrize("name", ["smc", "pftc", "aftc", "aftc_oracle"])
def test_zero_fault_changes_nothing_bit_for_bit(name):
    """A fault of magnitude 0 at 20 s flies exactly the fault-free flight (noise on).

    Only the post-fault metrics differ: they exist only when a fault has an onset.
    """
    cfg = SimConfig(square=SHORT, record_every=10)
    ctrl = get_controller(name)
    run = make_rollout(cfg, name)
    free = make_scenario(P, noise=default_noise(), seed=3)
    zero = free.replace(fault=rotor_fault(4, 0.0, 20.0))
    a = run(ctrl.default_gains(), P, _batch1(free))
    b = run(ctrl.default_gains(), P, _batch1(zero))
    flat_a = jax.tree_util.tree_flatten_with_path(a)[0]
    flat_b = dict(jax.tree_util.tree_flatten_with_path(b)[0])
    assert bool(b["has_fault"][0]) and not bool(a["has_fault"][0])
    checked = 0
    for path, va in flat_a:
        if path[0].key in PF_KEYS:
            continue
        np.testing.assert_array_equal(np.asarray(va), np.asarray(flat_b[path]), err_msg=str(path))
        checked += 1
    assert checked >= 18  # every metric, the recorded trajectory, the diagnostics


@pytest.mark.parametrize("shape", ["incipient", "intermittent"])
def test_rollout_delivers_the_profile(shape):
    """The delivered force over the rotor's lag state is the specified effectiveness.

    The lag state is rebuilt independently from the recorded (held) commands with the exact
    solution of F' = omega (F_cmd - F) over each control period.
    """
    cfg = SimConfig(square=SHORT, record_every=1, noise=False)
    f = rotor_fault(4, 0.15, 20.0, shape, ramp=4.0, period=2.0, duty=0.25)
    ctrl = get_controller("smc")
    out = make_rollout(cfg, "smc")(ctrl.default_gains(), P, _batch1(make_scenario(P, fault=f)))
    assert not bool(out["crashed"][0])  # a crashed state is frozen: its lag no longer follows
    rec = out["record"]
    t = np.asarray(rec["t"][0], np.float64)
    F_cmd = np.asarray(rec["F_cmd"][0], np.float64)
    F_del = np.asarray(rec["F"][0], np.float64)
    decay = np.exp(-float(P.omega_act) * cfg.dt_control)
    lag = np.zeros_like(F_cmd)
    for i in range(1, len(t)):
        lag[i] = F_cmd[i - 1] + (lag[i - 1] - F_cmd[i - 1]) * decay
    sel = t > 1.0  # rotors spun up
    ratio = F_del[sel] / lag[sel]
    tt = t[sel] - 20.0
    if shape == "incipient":
        level = np.clip(tt / 4.0, 0.0, 1.0)
        away = np.ones_like(tt, bool)
    else:
        phase = np.mod(np.maximum(tt, 0), 2.0)
        level = ((tt >= 0) & (phase < 0.5)).astype(float)
        # Instants on a switching edge depend on float32 rounding of t: leave them out.
        edge = (np.abs(phase - 0.5) < 1e-3) | (np.minimum(phase, 2.0 - phase) < 1e-3)
        away = (tt < -1e-3) | ~edge
    np.testing.assert_allclose(ratio[:, :3], 1.0, atol=2e-4)
    np.testing.assert_allclose(ratio[away, 3], 1.0 - 0.15 * level[away], atol=2e-4)
    assert np.sum(~away) < 30


def test_mixed_batch_equals_one_by_one():
    """Rotors, magnitudes, shapes and onsets mixed in one batch, under jit and vmap (AFTC-FDD)."""
    cfg = SimConfig(square=SHORT)
    name = "aftc"
    gains = get_controller(name).default_gains()
    faults = [rotor_fault(1, 0.2, 10.0), rotor_fault(2, 0.25, 12.0, "incipient", ramp=3.0),
              rotor_fault(3, 0.2, 15.0, "intermittent", period=2.0, duty=0.5),
              rotor_fault(4, 0.15, 20.0), no_fault()]
    scs = [make_scenario(P, noise=default_noise(), seed=10 + i, fault=f)
           for i, f in enumerate(faults)]
    run = make_rollout(cfg, name)
    batch = run(gains, P, stack(scs))
    for i, sc in enumerate(scs):
        one = run(gains, P, _batch1(sc))
        # Bit for bit: a discrete event (a detection) may not move with the batch.
        for key in ("rmse", "max_err", "effort", "flight_time", "pf_rmse"):
            np.testing.assert_array_equal(np.asarray(batch[key][i]), np.asarray(one[key][0]),
                                          err_msg=f"{key}, scenario {i}")
        for key in ("fdd_rotor", "fdd_time", "switch_time"):
            np.testing.assert_array_equal(np.asarray(batch["ctrl"][key][i]),
                                          np.asarray(one["ctrl"][key][0]))
    np.testing.assert_array_equal(np.asarray(batch["ctrl"]["fdd_rotor"]), [1, 2, 3, 4, 0])
