"""The SIMD float32 sin/cos/asin of the plant and controllers against float64 NumPy."""

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core.controllers.base import arcsin
from qbjax.core.plant import computed_once, sincos


def _ulps(got, exact):
    """Error of float32 results in units in the last place of the exact value."""
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    return np.abs(np.asarray(got, np.float64) - exact) / ulp


def test_sincos_within_1_5_ulp_on_the_angles_flown():
    a = np.linspace(-10.0, 10.0, 1_000_001, dtype=np.float32)
    s, c = sincos(jnp.asarray(a))
    a64 = a.astype(np.float64)
    assert _ulps(s, np.sin(a64)).max() < 1.5
    assert _ulps(c, np.cos(a64)).max() < 1.5


def test_arcsin_within_its_stated_ulps_and_its_gradient():
    x = np.linspace(-1.0, 1.0, 1_000_001, dtype=np.float32)
    err = _ulps(arcsin(jnp.asarray(x)), np.arcsin(x.astype(np.float64)))
    assert err.max() < 2.5
    assert err[np.abs(x) <= np.sin(0.5)].max() < 0.7
    # d asin / dx = 1 / sqrt(1 - x^2), finite at 0 (where the sqrt branch is masked).
    xs = np.linspace(-0.99, 0.99, 1001, dtype=np.float32)
    g = np.asarray(jax.vmap(jax.grad(arcsin))(jnp.asarray(xs)), np.float64)
    np.testing.assert_allclose(g, 1.0 / np.sqrt(1.0 - xs.astype(np.float64) ** 2), rtol=1e-5)
    assert float(jax.grad(arcsin)(jnp.float32(0.0))) == 1.0


def test_computed_once_changes_no_value_nor_gradient():
    a = jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3)
    b = jnp.asarray([7.0, -1.0], jnp.float32)
    a1, b1 = jax.jit(computed_once)(a, b)
    np.testing.assert_array_equal(a1, a)
    np.testing.assert_array_equal(b1, b)

    def f(a, b):
        a1, b1 = computed_once(a * a, b)
        return jnp.sum(a1 * b1[:, None])

    ga, gb = jax.grad(f, argnums=(0, 1))(a, b)
    np.testing.assert_allclose(ga, 2 * a * b[:, None])
    np.testing.assert_allclose(gb, jnp.sum(a * a, axis=1))
