"""The desired attitude's derivatives of ``smc_ff`` and ``bsc_ff`` (along the model).

The jvp's rates must be the time derivative of the desired pitch and roll along the plant
itself when the plant is the model: the commanded forces arrive without lag, the rotors
healthy, no wind. Checked against central differences of the desired angles on states
moved forward and back along the plant's own vector field (and the reference along time,
the error integral at the error)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core import plant
from qbjax.core.controllers import bsc, get_controller, smc
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square, reference

P = nominal_params()
SQ = Square(altitude=0.4)
T0 = 15.2  # on the first corner of the square: the reference accelerates
X0 = (plant.hover_state(P, 0.4).at[plant.Y].set(0.01).at[plant.YD].set(0.02)
      .at[plant.X].set(-0.01).at[plant.TH].set(0.01).at[plant.THD].set(0.05)
      .at[plant.PH].set(-0.02).at[plant.PHD].set(-0.04).at[plant.PS].set(0.03))


def _law(name):
    if name == "smc":
        g = smc.default_gains()
        int0 = jnp.array([0.001, -0.002, 0.003, 0.0, 0.0, 0.0])

        def f(x, t, ints):
            u1, att, att_dot, _, _ = smc.desired_attitude_rates(
                g, P, x[:12], reference(t, SQ), ints, 0.0)
            return u1, att, att_dot
        return f, int0
    g = bsc.default_gains()

    def f(x, t, ints):
        u1, _, att, att_dot, _ = bsc.desired_attitude_rates(g, P, x[:12], reference(t, SQ))
        return u1, att, att_dot
    return f, jnp.zeros(6)


@pytest.mark.parametrize("name", ["smc", "bsc"])
def test_desired_attitude_rate_is_its_derivative_along_the_model(name):
    f, int0 = _law(name)
    with jax.enable_x64(True):
        x0 = jnp.asarray(X0, jnp.float64)
        int0 = jnp.asarray(int0, jnp.float64)
        u1, att, att_dot = f(x0, T0, int0)
        # The plant with the thrust the law commands (u1 m / 4 per rotor, no torque): its
        # translational acceleration is the model's u1 a(q) - D v - g e_z.
        F = jnp.full(4, u1 * P.m / 4.0)
        x0 = x0.at[12:].set(F)
        p = P.replace(omega_act=0.0)
        e = reference(T0, SQ).pos - x0[jnp.array([0, 2, 4])]

        def moved(h):
            x = x0
            n = 20
            for _ in range(n):  # RK4 in n steps along the vector field
                k1 = plant.vector_field(x, F, p, jnp.ones(4))
                k2 = plant.vector_field(x + 0.5 * h / n * k1, F, p, jnp.ones(4))
                k3 = plant.vector_field(x + 0.5 * h / n * k2, F, p, jnp.ones(4))
                k4 = plant.vector_field(x + h / n * k3, F, p, jnp.ones(4))
                x = x + h / n / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            ints = int0.at[:3].add(e * h)
            return f(x, T0 + h, ints)[1]

        h = 1e-3  # the reference is float32: smaller steps difference its rounding
        fd = (moved(h) - moved(-h)) / (2 * h)
    np.testing.assert_allclose(np.asarray(att_dot), np.asarray(fd), rtol=1e-3, atol=1e-6)
    assert np.max(np.abs(np.asarray(att_dot))) > 1e-3  # not a trivial zero


@pytest.mark.parametrize("name", ["smc", "bsc"])
def test_variant_is_the_law_itself_without_the_desired_rates(name):
    """In a steady hover on the reference the desired angles do not move: the variant and
    the thesis' law command the same forces."""
    a, b = get_controller(name), get_controller(name + "_ff")
    g = a.default_gains()
    x = plant.hover_state(P, 0.4)[:12]
    ref = reference(10.0, SQ)
    Fa, _ = a.control(g, P, x, ref, a.init_state(g, P), 10.0, 0.005)
    Fb, _ = b.control(g, P, x, ref, b.init_state(g, P), 10.0, 0.005)
    np.testing.assert_allclose(np.asarray(Fb), np.asarray(Fa), rtol=1e-6, atol=1e-6)
