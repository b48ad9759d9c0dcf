"""Crash semantics at the edges: a tipped landing, a non-finite command, the cause codes."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core import plant
from qbjax.core.controllers import get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square
from qbjax.core.rollout import CRASH_CAUSES, SimConfig, make_rollout
from qbjax.core.scenario import make_scenario, stack

P = nominal_params()
SMC = get_controller("smc")
CFG = SimConfig(square=Square(duration=1.0), noise=False)
METRICS = ("rmse", "rmse_xyz", "max_err", "max_tilt", "rate_rms", "effort", "sat_time",
           "flight_time", "crash_time")


def test_cause_codes_are_stable_and_the_new_ones_appended():
    """Stored sweeps hold these codes: the first five may never be renumbered."""
    assert CRASH_CAUSES[:5] == ("none", "tilt", "touchdown", "flyaway", "nonfinite")
    assert CRASH_CAUSES.index("nonfinite_command") == 5
    assert len(set(CRASH_CAUSES)) == len(CRASH_CAUSES)


def _landing(tilt0, rate0):
    """A vehicle 1.5 mm above the ground, sinking at 0.5 m/s (half the touchdown limit),
    rolled by tilt0 [rad] and rolling at rate0 [rad/s], rotors off (forces lag from 0).

    By hand, over the first control period (2 x 2.5 ms, free fall and a nearly constant roll
    rate): z = 1.5e-3 - 0.5 t - g t^2 / 2 is +0.22 mm after the first physics step and
    -1.12 mm after the second, so the ground is reached in the second step, at the roll
    angle tilt0 + 0.005 rate0.
    """
    init = (jnp.zeros(12).at[plant.Z].set(1.5e-3).at[plant.ZD].set(-0.5)
            .at[plant.PH].set(tilt0).at[plant.PHD].set(rate0))
    return make_scenario(P, init=init)


@pytest.fixture(scope="module")
def landings():
    lim = SimConfig().tilt_crash
    tipping = _landing(lim - 0.035, 10.0)  # 58 deg, reaching 60.9 deg at the contact
    upright = _landing(lim - 0.035, 0.0)  # 58 deg at the contact: under the limit
    out = make_rollout(CFG, "smc")(SMC.default_gains(), P, stack([tipping, upright]))
    return {k: np.asarray(v) for k, v in out.items() if k != "ctrl"}


def test_touching_down_tipped_over_is_a_tilt_crash(landings):
    """Before, the ground contact levelled the vehicle before the tilt was checked, so a
    roll over the 60 deg limit reached at a slow touchdown went unnoticed."""
    assert math.degrees(SimConfig().tilt_crash - 0.035 + 0.005 * 10.0) > 60.5  # the hand value
    assert bool(landings["crashed"][0])
    assert CRASH_CAUSES[int(landings["crash_cause"][0])] == "tilt"
    assert float(landings["crash_time"][0]) == pytest.approx(CFG.dt_control)
    for k in METRICS:
        assert np.all(np.isfinite(landings[k][0])), k


def test_a_slow_touchdown_under_the_tilt_limit_is_no_crash(landings):
    """Same contact with the roll rate zero: 58 deg on the ground is levelled, not a crash."""
    assert not bool(landings["crashed"][1])
    assert int(landings["crash_cause"][1]) == 0


def test_a_nonfinite_command_is_its_own_cause_with_finite_metrics():
    """A NaN gain: the state is finite, the rotor command is not. The flight ends at the
    first control period with cause ``nonfinite_command`` (not ``nonfinite``, which is the
    plant's own blow-up), and effort and saturation time leave the bad command out (before,
    the effort of such a flight was NaN)."""
    g = SMC.default_gains()
    bad = type(g)(lam=g.lam.at[0].set(jnp.nan), kp=g.kp, ks=g.ks, delta=g.delta)
    hover = make_scenario(P, init=plant.hover_state(P, 0.5)[:12])
    out = make_rollout(CFG, "smc")(bad, P, stack([hover, hover]))
    assert bool(out["crashed"][0])
    assert CRASH_CAUSES[int(out["crash_cause"][0])] == "nonfinite_command"
    assert float(out["crash_time"][0]) == pytest.approx(CFG.dt_control)
    for k in METRICS:
        assert np.all(np.isfinite(np.asarray(out[k][0]))), k
    assert float(out["effort"][0]) == 0.0 and float(out["sat_time"][0]) == 0.0
    # The state at t = 0 was flown: one sample, 0.5 m above the reference's start on the
    # ground.
    assert float(out["flight_time"][0]) == pytest.approx(CFG.dt_control)
    assert float(out["rmse"][0]) == pytest.approx(0.5, rel=1e-6)


def test_the_plant_blowing_up_under_a_finite_command_stays_cause_nonfinite():
    """Zero true mass: u1 = sum F / m is inf under finite commands (the existing code 4)."""
    out = make_rollout(CFG, "smc")(SMC.default_gains(), P,
                                   stack([make_scenario(P.replace(m=0.0))] * 2))
    assert CRASH_CAUSES[int(out["crash_cause"][0])] == "nonfinite"
    for k in METRICS:
        assert np.all(np.isfinite(np.asarray(out[k][0]))), k
