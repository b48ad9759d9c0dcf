"""Every registered controller: what all of them must do, checked once over the registry."""

import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core import controllers, plant
from qbjax.core.controllers import get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Ref
from qbjax.core.scenario import FaultKnowledge

P = nominal_params()
DTC = 0.005
NAMES = controllers.names()
# Controllers with a sliding-mode switching law, the only place `smooth` acts (tanh for
# sign / sat while tuning). The others have no discontinuity and take the argument only so
# that every controller is called alike.
SWITCHING = {"smc", "smc_ff", "pftc", "aftc", "aftc_oracle"}


def _ref(z):
    z3 = jnp.zeros(3)
    return Ref(jnp.array([0.0, 0.0, z]), z3, z3, z3, z3, jnp.zeros(()))


def _state(ctrl):
    g = ctrl.default_gains()
    return g, ctrl.init_state(g, P)


def _told(ctrl):
    """An oracle's fault input: no fault (the others take none)."""
    return {"fault": FaultKnowledge(jnp.asarray(False), jnp.zeros(4))} if ctrl.oracle else {}


def test_registry_covers_the_thesis_controllers():
    assert set(NAMES) == {"flc", "flc_att", "smc", "bsc", "pftc", "aftc", "aftc_oracle",
                          "smc_ff", "bsc_ff"}
    assert SWITCHING <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_hover_on_the_reference_commands_the_hover_share(name):
    """At rest on the reference at 1 m every law asks each rotor for m g / 4 = 3.4875 N
    (Table 3-2: m = 1.422 kg), nothing else, whatever its gains."""
    ctrl = get_controller(name)
    g, st = _state(ctrl)
    x = plant.hover_state(P, 1.0)[:12]
    F, _ = ctrl.control(g, P, x, _ref(1.0), st, 5.0, DTC, **_told(ctrl))
    np.testing.assert_allclose(np.asarray(F), 1.422 * 9.81 / 4, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_smooth_acts_only_on_switching_laws_and_vanishes_with_its_width(name):
    """Away from hover, outside every channel's boundary layer (SMC's and PFTC's: |s| above
    delta; x, y 0.1 m and 0.2 m/s off, z 0.2 m low, pitch and roll rates 3 rad/s against
    their errors, yaw rate 0.5 rad/s): the true law has sw = +-1 on every channel, so
    tanh(s / (w delta)) gives the same as w -> 0, and differs visibly at w = 10. Laws
    without a switching term must not change at all."""
    ctrl = get_controller(name)
    g, st = _state(ctrl)
    x = (plant.hover_state(P, 1.0)[:12].at[plant.X].set(-0.1).at[plant.XD].set(-0.2)
         .at[plant.Y].set(-0.1).at[plant.YD].set(-0.2).at[plant.Z].set(0.8)
         .at[plant.TH].set(0.02).at[plant.THD].set(-3.0).at[plant.PH].set(-0.02)
         .at[plant.PHD].set(3.0).at[plant.PS].set(0.02).at[plant.PSD].set(0.5))
    kw = _told(ctrl)
    exact = np.asarray(ctrl.control(g, P, x, _ref(1.0), st, 5.0, DTC, **kw)[0])
    tight = np.asarray(ctrl.control(g, P, x, _ref(1.0), st, 5.0, DTC, smooth=1e-3, **kw)[0])
    wide = np.asarray(ctrl.control(g, P, x, _ref(1.0), st, 5.0, DTC, smooth=10.0, **kw)[0])
    if name in SWITCHING:
        np.testing.assert_allclose(tight, exact, rtol=1e-5, atol=1e-5)
        assert np.max(np.abs(wide - exact)) > 0.01
    else:
        np.testing.assert_array_equal(tight, exact)
        np.testing.assert_array_equal(wide, exact)


def test_registry_maps_names_to_factories_with_options():
    """A variant is its family's factory with options: the same object under either name,
    no module of its own, and `resolve` names what a study's options fly as."""
    import importlib.util

    from qbjax.errors import ConfigError

    for name in NAMES:
        assert get_controller(name).name == name
    assert get_controller("aftc", knowledge="oracle") is get_controller("aftc_oracle")
    assert get_controller("smc", att_ff=True) is get_controller("smc_ff")
    assert controllers.resolve("aftc", knowledge="oracle") == "aftc_oracle"
    assert controllers.resolve("aftc_oracle", knowledge="fdd") == "aftc"
    assert controllers.resolve("bsc", att_ff=True) == "bsc_ff"
    assert controllers.resolve("mylab.lqr:CONTROLLER") == "mylab.lqr:CONTROLLER"
    assert controllers.options("aftc_oracle") == {"knowledge": ("fdd", "oracle")}
    assert controllers.options("flc") == {}
    with pytest.raises(ConfigError, match="only the aftc has the option 'knowledge', not smc"):
        controllers.resolve("smc", knowledge="oracle")
    with pytest.raises(ConfigError, match="knowledge: must be one of fdd, oracle, got 'x'"):
        controllers.resolve("aftc", knowledge="x")
    with pytest.raises(ConfigError, match="controller: only the aftc"):
        get_controller("pftc", knowledge="fdd")
    for shim in ("aftc_oracle", "smc_ff", "bsc_ff"):
        assert importlib.util.find_spec(f"qbjax.core.controllers.{shim}") is None
