"""Rollout gradients (blow-ups, remat), the blocked time loop and the sensor-noise hash."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import QUICK_COMPILE

from qbjax.core.controllers import get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square
from qbjax.core.rng import sensor_noise
from qbjax.core.rollout import SimConfig, _inline_block, make_rollout
from qbjax.core.scenario import Noise, make_scenario, stack

SMC = get_controller("smc")
SIGMA = jnp.array([2e-3, 1e-2, 2e-3, 1e-2, 2e-3, 1e-2, 5e-3, 2e-2, 5e-3, 2e-2, 5e-3, 2e-2])
METRICS = ("rmse", "rmse_xyz", "max_err", "effort", "sat_time", "win_mean", "win_var",
           "crash_time", "crash_cause", "flight_time")


def _noisy(p, seed, dtype="float32"):
    noise = Noise(SIGMA.astype(dtype), jnp.zeros(12, dtype), jnp.asarray(0, jnp.int32))
    return make_scenario(p, noise=noise, seed=seed, dtype=jnp.dtype(dtype))


def _per_rollout_loss(out):
    """A scalar per rollout built from metrics that stay finite for a frozen vehicle."""
    return out["rmse"] + 1e-3 * out["effort"] + out["max_err"]


def test_gradient_is_finite_when_a_vehicle_blows_up():
    """A vehicle with zero true mass turns its state non-finite in the first control period.

    It is frozen there (crash cause 4) with finite metrics; the gradient w.r.t. the shared
    gains stays finite, and the healthy rollout's part of it is exactly what it is without
    the blow-up beside it (so nothing leaked from the frozen vehicle).
    """
    p = nominal_params()
    cfg = SimConfig(square=Square(duration=2.0), noise=False, smooth=1.0)
    f = make_rollout(cfg, "smc")

    def loss(g, scs, w):
        return jnp.sum(w * _per_rollout_loss(f(g, p, scs)))

    healthy, blown = make_scenario(p), make_scenario(p.replace(m=0.0))
    out = f(SMC.default_gains(), p, stack([healthy, blown]))
    assert bool(out["crashed"][1]) and int(out["crash_cause"][1]) == 4
    assert float(out["crash_time"][1]) == pytest.approx(cfg.dt_control)
    assert np.all(np.isfinite(np.asarray(_per_rollout_loss(out))))

    g = SMC.default_gains()
    # One program for the three calls, compiled with QUICK_COMPILE (conftest).
    grad = jax.jit(jax.grad(loss)).lower(g, stack([healthy, blown]), jnp.ones(2)).compile(
        QUICK_COMPILE)
    both = grad(g, stack([healthy, blown]), jnp.array([1.0, 1.0]))
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(both))
    alone = grad(g, stack([healthy, healthy]), jnp.array([1.0, 0.0]))
    beside = grad(g, stack([healthy, blown]), jnp.array([1.0, 0.0]))
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(beside), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(np.any(np.asarray(v) != 0) for v in jax.tree.leaves(alone))


@pytest.mark.slow
def test_remat_gives_the_same_values_and_gradients():
    """Checkpointing per block recomputes the same arithmetic: equal metrics and gradients.

    The forward pass is bit-identical; the backward pass accumulates the cotangents of a
    block in another order, so gradients agree to float32 rounding of their largest entry.
    """
    p = nominal_params()
    scs = stack([_noisy(p, 1), _noisy(p.replace(m=1.5), 2)])
    res = {}
    for remat in (False, True):
        cfg = SimConfig(square=Square(duration=1.5), smooth=1.0, remat=remat)
        f = make_rollout(cfg, "smc")
        # Both gradients compiled with QUICK_COMPILE (conftest): a fraction of the compile time.
        g0 = SMC.default_gains()
        res[remat] = jax.jit(jax.value_and_grad(
            lambda g, f=f: jnp.sum(_per_rollout_loss(f(g, p, scs))))).lower(g0).compile(
                QUICK_COMPILE)(g0)
        res[remat, "out"] = f(SMC.default_gains(), p, scs)
    assert SimConfig(square=Square(duration=1.5), remat=True).block_length == 15  # ~sqrt(300)
    for k in METRICS:
        np.testing.assert_array_equal(np.asarray(res[False, "out"][k]),
                                      np.asarray(res[True, "out"][k]), err_msg=k)
    assert float(res[True][0]) == pytest.approx(float(res[False][0]), rel=1e-6)
    for a, b in zip(jax.tree.leaves(res[False][1]), jax.tree.leaves(res[True][1]), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * np.abs(a).max())


def test_results_do_not_depend_on_the_block_length():
    """Noise is a function of (key, k) only: blocks of 1 or 40 periods fly the same."""
    p = nominal_params()
    scs = stack([_noisy(p, 3), _noisy(p, 4)])
    outs = [make_rollout(SimConfig(square=Square(duration=2.0), block=b), "smc")(
        SMC.default_gains(), p, scs) for b in (1, 40)]
    for o in outs[1:]:
        for k in METRICS:
            np.testing.assert_array_equal(np.asarray(o[k]), np.asarray(outs[0][k]), err_msg=k)


def test_small_batches_fly_in_blocks_that_xla_runs_inline():
    """XLA's CPU runtime runs a loop body's kernels inline only when none of its buffers
    exceeds 512 bytes. A batch of two reads 12 x 2 x 4 = 96 bytes of float32 sensor noise
    per period, so its blocks are cut from 8 periods (768 bytes) to the longest that fits
    and divides the flight; a carry or a period's input over 512 bytes keeps the block."""
    S, f32 = jax.ShapeDtypeStruct, jnp.float32
    carry = (S((16, 2), f32), S((6, 3, 2), f32), S((2,), jnp.int32))
    per_period = (S((1, 12, 2), f32), S((1, 4, 2), f32), S((1, 2), f32))
    assert _inline_block(300, 8, carry, per_period) == 5  # 480 bytes
    assert _inline_block(302, 8, carry, per_period) == 2  # 302 = 2 x 151
    assert _inline_block(300, 4, carry, per_period) == 4  # fits already
    assert _inline_block(300, 8, carry + (S((6, 3, 8), f32),), per_period) == 8  # 576 B
    assert _inline_block(300, 8, carry, (S((1, 12, 11), f32),)) == 8  # 528 B a period


def _time_loop_lengths(jaxpr) -> list[int]:
    """The lengths of every scan in a jaxpr, nested ones included (outermost first)."""
    out = []
    for e in jaxpr.eqns:
        if e.primitive.name == "scan":
            out.append(e.params["length"])
        for v in e.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                inner = getattr(sub, "jaxpr", None)
                if inner is not None and hasattr(inner, "eqns"):
                    out += _time_loop_lengths(inner)
                elif hasattr(sub, "eqns"):
                    out += _time_loop_lengths(sub)
    return out


@pytest.mark.parametrize("dtype, blocks", [("float32", 80), ("float64", 50)])
def test_only_float32_small_batches_fly_short_blocks(dtype, blocks):
    """A float32 batch of two flies 2 s (400 periods) in 80 blocks of 5; float64 keeps the
    usual 50 blocks of 8: its reverse pass with short blocks crashed inside XLA:CPU."""
    with jax.enable_x64(dtype == "float64"):
        p = nominal_params().astype(jnp.dtype(dtype))
        scs = stack([_noisy(p, s, dtype) for s in (1, 2)])
        gains = jax.tree.map(lambda v: jnp.asarray(v, dtype), SMC.default_gains())
        f = make_rollout(SimConfig(square=Square(duration=2.0), dtype=dtype), "smc")
        lengths = _time_loop_lengths(jax.make_jaxpr(f)(gains, p, scs).jaxpr)
    assert lengths[:2] == [blocks, 400 // blocks]


def test_threefry_noise_is_jax_random_normal():
    keys = jax.random.key_data(jax.random.split(jax.random.key(42), 5))  # (5, 2)
    for k in (0, 1, 7, 16799):
        ours = sensor_noise(keys.T, jnp.asarray(k, jnp.int32), "threefry", jnp.float32)
        theirs = jax.vmap(lambda kd, k=k: jax.random.normal(
            jax.random.fold_in(jax.random.wrap_key_data(kd), k), (12,)))(keys)
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs).T)
