"""What the AFTC may know: the FDD variant only measurements and its own commands, the
oracle only the fault knowledge the rollout hands it each period.

Each test records one closed-loop flight (measurements and commands every control period)
and replays the controller open loop on the recorded inputs, outside the rollout: what the
replay is not given, the flight's commands cannot have depended on.
"""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core.controllers import aftc, get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square, reference
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import (
    Fault,
    default_noise,
    fault_knowledge,
    make_scenario,
    rotor_fault,
    stack,
)

P = nominal_params()
CFG = SimConfig(square=Square(altitude=0.5, duration=6.0), record_every=1)
ONSET = 4.0025  # between two control instants: the switch period is not a rounding matter
TRUE = rotor_fault(4, 0.25, ONSET)  # the fault both recorded flights fly
OTHER = rotor_fault(2, 0.30, ONSET + 0.5)  # another fault, never flown
G = aftc.default_gains()


def _flight(name):
    """(t, meas, F_sat, ctrl diagnostics) of one noisy flight with `TRUE` (batch of two)."""
    scs = stack([make_scenario(P, noise=default_noise(), seed=s, fault=TRUE) for s in (3, 4)])
    out = jax.tree.map(np.asarray, make_rollout(CFG, name)(G, P, scs))
    assert not out["crashed"].any()
    rec = out["record"]
    return rec["t"][0], rec["meas"][0], rec["F_cmd"][0], jax.tree.map(lambda v: v[0], out["ctrl"])


def _replay(ctrl, t, meas, told=None):
    """The controller's saturated commands on recorded measurements, started afresh."""
    dtc = CFG.dt_control

    def step(st, xs):
        tk, m = xs[0], xs[1]
        kw = {"fault": xs[2]} if told is not None else {}
        F, st = ctrl.control(G, P, m, reference(tk, CFG.square), st, tk, dtc, **kw)
        return st, jnp.clip(F, 0.0, P.F_max)

    xs = (jnp.asarray(t), jnp.asarray(meas)) + ((told,) if told is not None else ())
    st, F = jax.jit(lambda xs: jax.lax.scan(step, ctrl.init_state(G, P), xs))(xs)
    return np.asarray(F), jax.tree.map(np.asarray, ctrl.diagnostics(st))


def _knowledge(fault: Fault, t):
    return jax.vmap(lambda tk: fault_knowledge(fault, tk))(jnp.asarray(t))


def test_neither_aftc_is_handed_the_scenario():
    """init_state takes gains and model only; only the oracle's control takes `fault`."""
    for name in ("aftc", "aftc_oracle"):
        ctrl = get_controller(name)
        assert list(inspect.signature(ctrl.init_state).parameters) == ["gains", "nominal"]
        leaves = jax.tree.leaves(ctrl.init_state(G, P), is_leaf=lambda v: isinstance(v, Fault))
        assert not any(isinstance(v, Fault) for v in leaves)
    assert "fault" not in inspect.signature(aftc.CONTROLLER.control).parameters
    assert not aftc.CONTROLLER.oracle and aftc.ORACLE.oracle
    assert get_controller("aftc", knowledge="oracle") is aftc.ORACLE


def test_fdd_commands_are_those_of_the_measurements_alone():
    """Replayed on the recorded measurements, with no fault anywhere in its inputs, the FDD
    AFTC commands what it commanded in flight, detects at the same period on the same rotor;
    the rollout's verdict on that record is the one computed by hand from the true fault."""
    t, meas, F_flown, diag = _flight("aftc")
    F, d = _replay(aftc.CONTROLLER, t, meas)
    assert np.isfinite(diag["fdd_time"]) and diag["fdd_rotor"] == 4
    assert d["fdd_time"] == diag["fdd_time"] and d["fdd_rotor"] == diag["fdd_rotor"]
    np.testing.assert_allclose(F, F_flown, rtol=1e-4, atol=1e-4)
    assert np.max(np.abs(F[t >= diag["fdd_time"] + 0.1] - F_flown[t >= diag["fdd_time"] + 0.1])) \
        < 1e-3  # compensating: after the switch too
    assert diag["fdd_delay"] == pytest.approx(diag["fdd_time"] - ONSET, abs=1e-6)
    assert diag["fdd_correct"] and not diag["fdd_false_alarm"]


def test_oracle_knows_the_fault_only_through_its_input():
    """Replayed with the knowledge of the fault it flew, the oracle commands what it
    commanded in flight; told another fault on the same measurements, it commands the same
    until that other fault's onset and differently after it: the input is all it knows."""
    t, meas, F_flown, diag = _flight("aftc_oracle")
    F, _ = _replay(aftc.ORACLE, t, meas, _knowledge(TRUE, t))
    np.testing.assert_allclose(F, F_flown, rtol=1e-4, atol=1e-4)
    assert diag["switch_time"] == t[t >= ONSET][0]  # the first control instant it is told
    F_other, d_other = _replay(aftc.ORACLE, t, meas, _knowledge(OTHER, t))
    before = t < ONSET
    np.testing.assert_array_equal(F_other[before], F[before])
    assert np.max(np.abs(F_other[t >= ONSET + 0.6] - F_flown[t >= ONSET + 0.6])) > 0.1
    assert d_other["switch_time"] == t[t >= ONSET + 0.5][0]
