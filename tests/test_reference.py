"""The smoothed square: exact away from corners, C^4, and the thesis' window means."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core.reference import WINDOWS, Square, reference, reference_window_stats


def test_matches_the_piecewise_linear_square_away_from_corners():
    sq = Square(altitude=0.5)
    checks = {  # t: (x, y, z), by hand from the thesis' legs
        2.5: (0.0, 0.0, 0.25), 10.0: (0.0, 0.0, 0.5), 22.5: (0.0, 0.75, 0.5),
        37.5: (-0.75, 1.5, 0.5), 52.5: (-1.5, 0.75, 0.5), 67.5: (-0.75, 0.0, 0.5),
        79.5: (0.0, 0.0, 0.25), 83.9: (0.0, 0.0, 0.0),
    }
    for t, expect in checks.items():
        r = reference(jnp.asarray(t), sq)
        np.testing.assert_allclose(np.asarray(r.pos), expect, atol=1e-6, err_msg=f"t={t}")
    r = reference(jnp.asarray(22.5), sq)
    np.testing.assert_allclose(np.asarray(r.vel), (0.0, 0.1, 0.0), atol=1e-7)
    np.testing.assert_allclose(np.asarray(r.acc), 0.0, atol=1e-7)


def test_derivatives_are_consistent_and_continuous():
    """Each derivative is the finite difference of the one below it, and snap is continuous."""
    sq = Square()
    with jax.enable_x64(True):
        t = jnp.linspace(0.0, sq.duration, 168001)
        r = reference(t, sq)
        dt = float(t[1] - t[0])
        chain = [r.pos, r.vel, r.acc, r.jerk, r.snap]
        for lo, hi, tol in zip(chain[:-1], chain[1:], [1e-7, 1e-6, 1e-5, 2e-2], strict=True):
            fd = np.gradient(np.asarray(lo), dt, axis=0)
            assert np.abs(fd - np.asarray(hi))[1:-1].max() < tol  # central differences only
        # No jumps in snap: neighbouring samples differ by O(dt).
        assert np.abs(np.diff(np.asarray(r.snap), axis=0)).max() < 1e-3 * 840 * 0.1 * 5
    assert float(jnp.abs(reference(jnp.asarray(0.0), sq).pos).max()) == 0.0


def test_window_means_reproduce_the_thesis_reference_rows():
    """Tables 4-1..4-3 'Ref' rows: x means 0, 0, -0.75, -1.5, -0.75 and z = z* on the windows."""
    means, var = reference_window_stats(Square(altitude=0.4), 0.005)
    np.testing.assert_allclose(means[:5, 0], [0, 0, -0.75, -1.5, -0.75], atol=2e-3)
    np.testing.assert_allclose(means[:5, 1], [0, 0.75, 1.5, 0.75, 0], atol=2e-3)
    np.testing.assert_allclose(means[:5, 2], 0.4, atol=1e-6)
    # The thesis' ramp windows have variance 0.1857 (uniform over 1.5 m: 1.5^2 / 12 = 0.1875).
    assert var[1, 1] == pytest.approx(0.1875, abs=2e-3)
    # Overall: the thesis' -0.5375 came from a record of ~83.7 s; ours lasts 84 s.
    assert means[5, 0] == pytest.approx(-0.5375 * 83.7 / 84.0, abs=3e-3)
    assert len(WINDOWS) == 5
