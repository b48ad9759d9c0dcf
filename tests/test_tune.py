"""Gain tuning: gradients against finite differences, bounds, skipping, convergence, resume."""

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import QUICK_COMPILE

from qbjax import tune
from qbjax.core.controllers import REGISTRY, get_controller
from qbjax.core.params import nominal_params
from qbjax.core.reference import Square
from qbjax.core.rollout import SimConfig
from qbjax.core.scenario import default_noise, make_scenario, no_fault, rotor_fault, stack
from qbjax.errors import ConfigError

TUNED = ("smc", "flc", "flc_att", "bsc", "pftc", "aftc", "aftc_oracle")
FAULT_TOLERANT = ("pftc", "aftc", "aftc_oracle")


def _scenarios(n, *, dtype=jnp.float32, fault=None, seed=0, mass_spread=0.1):
    """n scenarios with a spread of mass and inertia, default sensor noise and `fault`."""
    nom = nominal_params()
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        u = rng.uniform(1 - mass_spread, 1 + mass_spread, 3)
        p = nom.replace(m=nom.m * u[0], Jx=nom.Jx * u[1], Jy=nom.Jy * u[2])
        out.append(make_scenario(p, noise=default_noise(dtype=dtype), seed=seed * 1000 + i,
                                 fault=fault if fault is not None else no_fault(dtype),
                                 dtype=dtype))
    return stack(out)


def _require(name):
    """Skip a controller that is not (yet) registered and importable."""
    if name not in REGISTRY:
        pytest.skip(f"{name} is not registered")
    try:
        get_controller(name)
    except ImportError:
        pytest.skip(f"{name} is registered but its module does not import")


# --- Parametrisation ---------------------------------------------------------------------


def test_space_defaults_at_zero_and_bounds_hold_for_any_z():
    space = tune.make_space("smc", ratio=5.0, fields={"delta": {"lo": 1e-3, "hi": 5.0}})
    g0 = space.gains(space.zeros())
    for name in ("lam", "kp", "ks", "delta"):
        np.testing.assert_allclose(np.asarray(getattr(g0, name)),
                                   np.asarray(getattr(space.default, name)), rtol=2e-6)
    key = jax.random.key(0)
    for scale in (1.0, 10.0, 1e3, 1e8):
        key, k = jax.random.split(key)
        leaves, tdef = jax.tree.flatten(space.zeros())
        ks = jax.random.split(k, len(leaves))
        z = tdef.unflatten([scale * jax.random.normal(kk, v.shape)
                            for kk, v in zip(ks, leaves, strict=True)])
        g = space.gains(z)
        for name in ("lam", "kp", "ks", "delta"):
            v = np.asarray(getattr(g, name), np.float64)
            lo = np.asarray(getattr(space.lo, name))
            hi = np.asarray(getattr(space.hi, name))
            assert np.all(v > 0)
            # float32 rounding of the bounds themselves is the only slack allowed.
            assert np.all(v >= np.float32(lo)) and np.all(v <= np.float32(hi)), name
    # Saturated coordinates sit exactly on the stated bounds.
    hi_z = jax.tree.map(lambda v: jnp.full(v.shape, 1e6), space.zeros())
    np.testing.assert_allclose(np.asarray(space.gains(hi_z).delta), 5.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(space.gains(hi_z).lam),
                               5.0 * np.asarray(space.default.lam), rtol=1e-6)


def test_space_roundtrip_and_fixed_entries():
    space = tune.make_space("smc", fields={"ks": {"fixed": True}})
    z = jax.tree.map(lambda v: jnp.linspace(-2.0, 2.0, v.size).reshape(v.shape),
                     space.zeros())
    g = space.gains(z)
    np.testing.assert_array_equal(np.asarray(g.ks), np.asarray(space.default.ks, np.float32))
    z_back = space.z_of(g)
    np.testing.assert_allclose(np.asarray(z_back.lam), np.asarray(z.lam), atol=1e-4)
    np.testing.assert_array_equal(np.asarray(z_back.ks), 0.0)
    assert space.n_free() == 18
    v = space.flatten(z)
    assert v.shape == (18,)
    np.testing.assert_allclose(np.asarray(space.unflatten(v).kp), np.asarray(z.kp))


def test_space_rejects_bad_bounds():
    with pytest.raises(ConfigError, match="no gain 'gamma'"):
        tune.make_space("smc", fields={"gamma": {"ratio": 2}})
    with pytest.raises(ConfigError, match="lo < default < hi"):
        tune.make_space("smc", fields={"lam": {"lo": 3.0, "hi": 10.0}})
    with pytest.raises(ConfigError, match="ratio"):
        tune.make_space("smc", ratio=0.5)


def test_nonpositive_defaults_are_held_fixed():
    ctrl_default = tune.make_space("smc").default
    delta = np.asarray(ctrl_default.delta).copy()
    delta[[2, 5]] = [-1.0, 0.0]
    d = dataclasses.replace(ctrl_default, delta=delta)
    space = tune.make_space("smc", default=d)
    np.testing.assert_array_equal(np.asarray(space.free.delta),
                                  [True, True, False, True, True, False])
    z = jax.tree.map(lambda v: jnp.full(v.shape, 3.0), space.zeros())
    np.testing.assert_allclose(np.asarray(space.gains(z).delta)[[2, 5]], [-1.0, 0.0])


# --- Objective ---------------------------------------------------------------------------


def test_cvar_is_the_mean_of_the_worst_fraction():
    costs = jnp.asarray(np.random.default_rng(3).exponential(size=37), jnp.float32)
    obj = tune.Objective(aggregate="cvar", alpha=0.2)
    worst = np.sort(np.asarray(costs))[::-1][: math.ceil(0.2 * 37)]
    assert float(tune.aggregate(costs, obj)) == pytest.approx(worst.mean(), rel=1e-6)
    assert float(tune.aggregate(costs, tune.Objective())) == pytest.approx(
        float(np.mean(np.asarray(costs))), rel=1e-6)
    with pytest.raises(ConfigError):
        tune.Objective(aggregate="max")


def test_rollout_cost_terms():
    nom = nominal_params()
    hover = 4 * (nom.m * nom.g / 4) ** 2
    out = {"rmse": jnp.array([0.01, 0.01]), "effort": jnp.array([hover, 1.1 * hover]),
           "max_err": jnp.array([0.0, 1.3]), "flight_time": jnp.array([10.0, 5.0])}
    obj = tune.Objective(effort_weight=0.5, envelope=0.3, envelope_scale=0.01,
                         envelope_weight=2.0, crash_weight=3.0)
    c = np.asarray(tune.rollout_cost(out, nom, 10.0, obj))
    # First: on the envelope's flat side (softplus(-30) * 0.01 ~ 1e-15), no effort excess.
    assert c[0] == pytest.approx(0.01, abs=1e-7)
    # Second: 0.05 effort, 2 * 1.0 beyond the envelope, half the flight lost * 3.
    assert c[1] == pytest.approx(0.01 + 0.05 + 2.0 + 1.5, rel=1e-5)
    # The attitude-rate term adds weight * rate_rms, and nothing when its weight is 0.
    out["rate_rms"] = jnp.array([0.1, 0.4])
    obj_r = dataclasses.replace(obj, rate_weight=0.25)
    c_r = np.asarray(tune.rollout_cost(out, nom, 10.0, obj_r))
    np.testing.assert_allclose(c_r - c, [0.025, 0.1], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(tune.rollout_cost(out, nom, 10.0, obj)), c)
    with pytest.raises(ConfigError, match="rate_weight"):
        tune.Objective(rate_weight=-1.0)


# --- Gradients ---------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", TUNED)
def test_gradient_matches_central_differences(name):
    """jax.grad of the tuning loss against central differences, float64, smooth = 1.

    A 6 s flight covers lift-off and the climb (the fault-tolerant ones lose 15 % of rotor
    4 at 4 s, in the air, so that the AFTC's detector flags it and reconfigures).
    Direction: half the normalised gradient plus half a random unit vector, so the
    directional derivative is far from zero. With h = 1e-5 in z the
    central difference has a truncation error of order h^2 |L'''| ~ 1e-10 of the loss; the
    bound 1e-4 (relative) leaves room for the few clip / max kinks of the laws that a step
    of h may cross. The attitude-rate term is weighted to be of the size of the RMSE, so
    that its gradient is checked too.
    """
    _require(name)
    with jax.enable_x64(True):
        f64 = jnp.float64
        fault = rotor_fault(4, 0.15, 4.0, dtype=f64) if name in FAULT_TOLERANT else None
        scs = _scenarios(2, dtype=f64, fault=fault, seed=5)
        cfg = SimConfig(square=Square(duration=6.0), dtype="float64", smooth=1.0)
        nom = nominal_params().astype(f64)
        space = tune.make_space(name)
        loss = tune.make_loss(cfg, name, space, tune.Objective(rate_weight=1.0))
        rng = np.random.default_rng(11)
        z = space.unflatten(0.3 * rng.standard_normal(space.n_free()), f64)
        f = lambda z: loss(z, nom, scs)[0]  # noqa: E731
        # The gradient's program compiled with QUICK_COMPILE (conftest). The differences
        # need only the loss: its own program compiles and flies in a fraction of the
        # gradient's time.
        vg = jax.jit(jax.value_and_grad(f)).lower(z).compile(QUICK_COMPILE)
        value = jax.jit(f).lower(z).compile()
        v, g = vg(z)
        assert float(value(z)) == pytest.approx(float(v), rel=1e-12)
        gv = space.flatten(g)
        assert np.all(np.isfinite(gv)) and np.linalg.norm(gv) > 0
        r = rng.standard_normal(gv.size)
        d = 0.5 * gv / np.linalg.norm(gv) + 0.5 * r / np.linalg.norm(r)
        h = 1e-5
        zp = space.unflatten(space.flatten(z) + h * d, f64)
        zm = space.unflatten(space.flatten(z) - h * d, f64)
        fd = (float(value(zp)) - float(value(zm))) / (2 * h)
        ad = float(gv @ d)
        print(f"{name}: central difference {fd:.10e}, grad {ad:.10e}, "
              f"relative error {abs(fd - ad) / abs(ad):.2e}")
        assert abs(fd - ad) <= 1e-4 * abs(ad), (fd, ad)
        # Per gains field, the entry of largest gradient, coordinate-wise: a field whose
        # gradient were cut (e.g. by a guard) would show as a zero against a non-zero
        # difference. Bound: 1e-3 of the entry plus 1e-6 of the gradient's norm.
        x0 = space.flatten(z)
        offsets = np.cumsum([0] + [int(np.sum(f)) for f in jax.tree.leaves(space.free)])
        for lo, hi in zip(offsets[:-1], offsets[1:], strict=True):
            if hi == lo:
                continue
            i = lo + int(np.argmax(np.abs(gv[lo:hi])))
            e = np.zeros_like(x0)
            e[i] = h
            fd_i = (float(value(space.unflatten(x0 + e, f64)))
                    - float(value(space.unflatten(x0 - e, f64)))) / (2 * h)
            assert abs(fd_i - gv[i]) <= 1e-3 * abs(fd_i) + 1e-6 * np.linalg.norm(gv), (
                i, fd_i, gv[i])


def test_gradient_finite_on_a_crashing_scenario():
    """Rotor 4 lost in flight at 3 s: that rollout crashes, the batch's gradient is finite."""
    nom = nominal_params()
    scs = stack([make_scenario(nom, fault=rotor_fault(4, 1.0, 3.0), seed=1),
                 make_scenario(nom, noise=default_noise(), seed=2)])
    cfg = SimConfig(square=Square(duration=8.0), smooth=1.0)
    space = tune.make_space("smc")
    loss = tune.make_loss(cfg, "smc", space, tune.Objective(rate_weight=1.0))
    z = space.zeros()
    vg = jax.jit(jax.value_and_grad(loss, has_aux=True)).lower(z, nom, scs).compile(
        QUICK_COMPILE)
    (v, aux), g = vg(z, nom, scs)
    assert float(aux["crash"]) == 0.5
    assert np.isfinite(float(v))
    gv = space.flatten(g)
    assert np.all(np.isfinite(gv)) and np.any(gv != 0)


# --- The tuner ---------------------------------------------------------------------------


def _stream(seed, start, n):
    """Rollouts start .. start + n - 1 of a stream: mass and inertia within +-15 %, default
    noise; rollout i draws from fold_in(key(seed), i) alone."""
    nom = nominal_params()

    def one(k):
        ku, kn = jax.random.split(k)
        u = jax.random.uniform(ku, (3,), minval=0.85, maxval=1.15)
        p = nom.replace(m=nom.m * u[0], Jx=nom.Jx * u[1], Jy=nom.Jy * u[2])
        sc = make_scenario(p, noise=default_noise())
        return sc.replace(key=jax.random.key_data(kn))

    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(
        start + jnp.arange(n))
    return jax.vmap(one)(keys)


_train_stream = jax.jit(lambda start, n: _stream(7, start, n), static_argnums=1)


@pytest.fixture(scope="module")
def small_problem():
    """SMC over a 6 s take-off: the default z loop is slow, so tuning has room to gain."""
    sim = SimConfig(square=Square(duration=6.0))
    return tune.Problem(
        controller="smc", space=tune.make_space("smc", ratio=4.0), objective=tune.Objective(),
        sim=sim, eval_sim=sim, nominal=nominal_params(), sampler=_train_stream,
        validation=_stream(123, 0, 8), batch=4,
    )


SCHED = tune.Schedule(steps=8, lr=0.2, warmup=0, smooth=((0.0, 1.0),), val_every=4,
                      checkpoint_every=2)


def test_short_tuning_run_lowers_the_held_out_loss(small_problem):
    v0, _ = tune.validate(small_problem, small_problem.space.zeros())
    st = tune.run(small_problem, SCHED)
    assert len(st.history) == SCHED.steps + 1 and st.skipped == 0
    assert st.history[0]["step"] == -1 and st.history[0]["val_loss"] == pytest.approx(v0)
    assert st.rollouts == SCHED.steps * small_problem.batch
    assert st.best_val < 0.8 * v0, (v0, st.best_val)
    v_best, _ = tune.validate(small_problem, st.best_z)
    assert v_best == pytest.approx(st.best_val, rel=1e-6)


def test_resumed_run_continues_the_same_history(small_problem, tmp_path):
    ck = tmp_path / "ck.pkl"
    full = tune.run(small_problem, SCHED)
    part = tune.run(small_problem, SCHED, stop=3, checkpoint=ck, meta={"hash": "x"})
    assert part.step == 3 and len(part.history) == 4
    state, meta = tune.load_checkpoint(ck)
    assert meta == {"hash": "x"} and state.step == 3
    resumed = tune.run(small_problem, SCHED, state=state, checkpoint=ck)
    drop = ("wall",)
    strip = [{k: v for k, v in r.items() if k not in drop} for r in resumed.history]
    ref = [{k: v for k, v in r.items() if k not in drop} for r in full.history]
    assert len(strip) == len(ref)
    for a, b in zip(strip, ref, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], float) and math.isnan(a[k]):
                assert math.isnan(b[k]), k
            else:
                assert a[k] == b[k], (k, a[k], b[k])
    np.testing.assert_array_equal(small_problem.space.flatten(resumed.z),
                                  small_problem.space.flatten(full.z))
    assert resumed.best_val == full.best_val


def test_non_finite_steps_are_skipped(small_problem):
    """A NaN initial state in one scenario gives a NaN error, effort and loss: the step is
    skipped and counted, and the gains stay where they were."""

    def bad_sampler(start, n):
        b = small_problem.sampler(start, n)
        return b.replace(init=b.init.at[0, 0].set(jnp.nan))

    prob = dataclasses.replace(small_problem, sampler=bad_sampler)
    st = tune.run(prob, SCHED, stop=2)  # the compiled step of the runs above is reused
    assert st.skipped == 2 and not any(r["finite"] for r in st.history[1:])
    np.testing.assert_array_equal(prob.space.flatten(st.z), 0.0)


def test_a_nan_sensor_is_a_crash_not_a_skipped_step(small_problem):
    """A NaN sensor gives NaN commands: that flight ends as a `nonfinite_command` crash with
    finite metrics, so the step's loss and gradient stay finite and the step is taken."""

    def bad_sampler(start, n):
        b = small_problem.sampler(start, n)
        sigma = b.noise.sigma.at[0, 0].set(jnp.nan)
        return b.replace(noise=dataclasses.replace(b.noise, sigma=sigma))

    prob = dataclasses.replace(small_problem, sampler=bad_sampler)
    st = tune.run(prob, SCHED, stop=2)
    assert st.skipped == 0 and all(r["finite"] for r in st.history[1:])
    assert np.any(prob.space.flatten(st.z) != 0.0)


def test_exploding_gradients_are_skipped(small_problem):
    """The step refuses a gradient over max_norm; the schedule's bound follows the median."""
    step = tune.train_step(small_problem, SCHED, 1.0)
    z = small_problem.space.zeros()
    opt_state = SCHED.optimizer().init(z)
    batch = small_problem.sampler(0, small_problem.batch)
    z1, os1, _, gnorm, finite, ok, _ = step(z, opt_state, small_problem.nominal, batch,
                                           jnp.asarray(0.0, jnp.float32),
                                           jnp.asarray(1.0, jnp.float32))
    assert bool(finite) and not bool(ok) and float(gnorm) > 0
    np.testing.assert_array_equal(small_problem.space.flatten(z1), 0.0)
    for a, b in zip(jax.tree.leaves(os1), jax.tree.leaves(opt_state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rows = [{"step": -1, "grad_norm": math.nan, "finite": True}]
    rows += [{"step": i, "grad_norm": g, "finite": True, "exploded": False}
             for i, g in enumerate([1.0, 3.0])]
    assert SCHED.max_norm(rows) == math.inf  # fewer than three accepted steps
    rows += [{"step": 2, "grad_norm": 2.0, "finite": True, "exploded": False},
             {"step": 3, "grad_norm": 1e9, "finite": True, "exploded": True},
             {"step": 4, "grad_norm": math.nan, "finite": False, "exploded": False}]
    # Median of the finite norms 1, 3, 2, 1e9 (a skipped one counts: a lasting change of
    # scale is accepted after half a window): 2.5.
    assert SCHED.max_norm(rows) == pytest.approx(SCHED.explode * 2.5)
    assert dataclasses.replace(SCHED, explode=0.0).max_norm(rows) == math.inf


def test_bad_validation_rolls_back_to_the_best_gains(small_problem, monkeypatch):
    """Validated losses 1.0 (start), 0.5 (step 3), 2.0 (step 7): step 7 is over 1.5 x the
    best, so the run returns to step 3's gains with half the learning rate."""
    script = iter([1.0, 0.5, 2.0])
    seen = []

    def fake_validate(problem, z):
        seen.append(small_problem.space.flatten(z))
        v = next(script)
        return v, {"rmse": v, "crash": 0.0}

    monkeypatch.setattr(tune.gradient, "validate", fake_validate)
    st = tune.run(small_problem, SCHED)
    assert st.rollbacks == 1 and st.lr_scale == 0.5 and st.best_step == 3
    rows = {r["step"]: r for r in st.history}
    assert rows[7]["rollback"] and not rows[3]["rollback"]
    np.testing.assert_array_equal(small_problem.space.flatten(st.z), seen[1])
    np.testing.assert_array_equal(small_problem.space.flatten(st.best_z), seen[1])
    assert not np.array_equal(seen[1], seen[2])


def _quadratic_problem(n_target_seed=0):
    """The SMC's gain space (24 free entries) with the rollout replaced by a known function:
    f(x) = sum_i w_i (x_i - t_i)^2, minimum 0 at t (the search works on z's free entries)."""
    space = tune.make_space("smc", ratio=4.0)
    n = space.n_free()
    t = np.linspace(-1.0, 1.0, n)
    w = np.linspace(1.0, 3.0, n)
    seen = []

    def loss(x, start, k):
        seen.append((len(x), start, k))
        return np.sum(w * (x - t) ** 2, axis=1)

    def val(z):
        v = float(np.sum(w * (space.flatten(z) - t) ** 2))
        return v, {"rmse": v, "crash": 0.0}

    prob = tune.Problem(controller="smc", space=space, objective=tune.Objective(),
                        sim=SimConfig(), eval_sim=SimConfig(), nominal=nominal_params(),
                        sampler=None, validation=None, batch=4)
    return prob, loss, val, seen, t


def test_cma_es_converges_on_a_quadratic_and_spends_the_budget_exactly():
    """pycma, imported without matplotlib (the core does not plot), with its defaults on 24
    dimensions: population 4 + floor(3 ln 24) = 13, mu = 6. A
    budget of 100 generations and 7 flights leaves a last generation of 7 >= mu candidates,
    which CMA-ES is told; the flights flown add up to the budget exactly."""
    prob, loss, val, seen, t = _quadratic_problem()
    base = tune.Baseline(method="cmaes", rollouts=13 * 100 + 7, val_every=13 * 10, seed=3)
    assert base.population(24) == 13
    z, hist = tune.run_baseline(prob, base, loss=loss, validate_fn=val)
    assert [k for k, _, _ in seen] == [13] * 100 + [7]
    # Generation g flies the training stream's rollout g (one flight per candidate).
    assert [s for _, s, _ in seen] == list(range(101)) and {b for _, _, b in seen} == {1}
    assert sum(k for k, _, _ in seen) == base.rollouts == hist[-1]["rollouts"]
    assert [r["flown"] for r in hist[1:]] == [13] * 100 + [7] and hist[-1]["told"] == 7
    # Validated after every 130 flights (generations 9, 19, ...) and after the last.
    vals = [r["step"] for r in hist if not math.isnan(r["val_loss"])]
    assert vals == [-1] + [10 * i + 9 for i in range(10)] + [100]
    v0 = val(prob.space.zeros())[0]
    assert hist[0]["val_loss"] == pytest.approx(v0) and v0 > 10.0
    # From f(0) = 16 to below 1e-3 of it, the step size adapted down by over 30x.
    assert hist[-1]["best_val"] < 1e-3 * v0
    np.testing.assert_allclose(prob.space.flatten(z), t, atol=0.05)
    assert hist[-1]["sigma"] < base.sigma0 / 30


def test_random_search_spends_the_budget_and_samples_around_the_start():
    prob, loss, val, seen, t = _quadratic_problem()
    base = tune.Baseline(method="random", popsize=5, batch=2, rollouts=34, val_every=10, seed=1)
    xs = []

    def spy(x, start, k):
        xs.append(x)
        return loss(x, start, k)

    z, hist = tune.run_baseline(prob, base, loss=spy, validate_fn=val)
    # 34 flights: 3 generations of 5 candidates x 2 flights, then 2 candidates.
    assert [(k, s, b) for k, s, b in seen] == [(5, 0, 2), (5, 2, 2), (5, 4, 2), (2, 6, 2)]
    assert hist[-1]["rollouts"] == 34 and hist[-1]["told"] == 0
    x = np.concatenate(xs)
    # N(0, 0.5^2) in every coordinate: 17 x 24 draws.
    assert abs(x.mean()) < 0.1 and x.std() == pytest.approx(0.5, rel=0.15)
    # The kept point is the sample with the lowest training loss.
    f = np.sum(np.linspace(1, 3, x.shape[1]) * (x - t) ** 2, axis=1)
    if hist[-1]["best_step"] >= 0:
        np.testing.assert_allclose(prob.space.flatten(z), x[np.argmin(f)], rtol=1e-6)
    with pytest.raises(ConfigError, match="not a multiple"):
        tune.Baseline(batch=4, rollouts=30)


def test_pycma_is_imported_without_matplotlib():
    """The core imports no matplotlib; pycma would import pyplot (for its own plots)."""
    import subprocess
    import sys

    code = ("import sys; from qbjax import tune; assert tune.Baseline().population(24) == 13; "
            "es = tune._cma(24, tune.Baseline(), 13); "
            "assert 'cma' in sys.modules and 'matplotlib' not in sys.modules, 'matplotlib'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.parametrize("method", ["cmaes", "random"])
def test_baseline_seed_reproduces_its_history_and_seeds_differ(method):
    prob, loss, val, _, _ = _quadratic_problem()
    calls = []

    def hist(seed):
        calls.append(seed)
        base = tune.Baseline(method=method, rollouts=13 * 6, val_every=13, seed=seed)
        z, h = tune.run_baseline(prob, base, loss=loss, validate_fn=val)
        np.random.seed(len(calls))  # noqa: NPY002 (pycma must not draw from this one)
        return [(r["rollouts"], r["loss"], r["best_val"]) for r in h], prob.space.flatten(z)

    a, za = hist(5)
    b, zb = hist(5)
    c, zc = hist(6)
    assert a == b and np.array_equal(za, zb)
    assert a != c and not np.array_equal(za, zc)


def test_cma_es_flies_the_training_stream_on_the_rollout(small_problem):
    """The default loss flies the candidates on the training stream with the true laws:
    a generation's losses are `validate`'s loss of each candidate on ``sampler(g, 1)``,
    and the validated start is `validate` at z = 0."""
    base = tune.Baseline(method="cmaes", popsize=3, rollouts=6, val_every=3, seed=2)
    z, hist = tune.run_baseline(small_problem, base)
    assert [r["rollouts"] for r in hist] == [0, 3, 6] and hist[-1]["told"] == 3
    v0, _ = tune.validate(small_problem, small_problem.space.zeros())
    assert hist[0]["val_loss"] == pytest.approx(v0)
    assert hist[-1]["best_val"] <= v0 and np.isfinite(hist[-1]["best_val"])
    x = np.zeros((3, small_problem.space.n_free()))
    x[1], x[2] = 0.3, -0.3
    f = tune.population_loss(small_problem, x, small_problem.sampler(1, 1))
    one = dataclasses.replace(small_problem, validation=small_problem.sampler(1, 1))
    ref = [tune.validate(one, small_problem.space.unflatten(xi))[0] for xi in x]
    np.testing.assert_allclose(f, ref, rtol=1e-5)
    assert len(set(f.tolist())) == 3


# --- Configs and the CLI -----------------------------------------------------------------


def _tiny_config(tmp_path, **tune_over):
    import yaml

    cfg = {
        "study": {"name": "tiny", "seed": 3, "rollouts": 2, "sim": {"duration": 2.0},
                  "uncertainty": {"m": {"dist": "uniform", "pct": 10}},
                  "noise": {"preset": "default"}},
        "tune": {"controller": "smc", "duration": 2.0, "steps": 2, "batch": 2,
                 "smooth": [[0.0, 1.0]], "validation": {"rollouts": 2, "every": 1},
                 "test": {"rollouts": 2}, "checkpoint_every": 1,
                 "baseline": {"batch": 1, "popsize": 4, "every": 1},
                 "output": str(tmp_path / "out"), "gains": str(tmp_path / "gains" / "smc.yaml")},
    }
    for k, v in tune_over.items():
        cfg["tune"][k] = v
    path = tmp_path / "tune_tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.parametrize("change, match", [
    ({"stepz": 3}, "tune.stepz: unknown key"),
    ({"seed": 3}, "seeds must differ"),
    ({"objective": {"aggregate": "max"}}, "tune.objective"),
    ({"bounds": {"fields": {"lam": {"lo": 100.0}}}}, "lo < default < hi"),
    ({"duration": 1.0001}, "whole number of control periods"),
    ({"controller": "pid"}, "tune.controller"),
    ({"smooth": [[0.5, 1.0]]}, "smooth"),
    ({"uncertainty": {"m": {"dist": "uniform", "pct": 150}}}, "tune.uncertainty.m.pct"),
    ({"uncertainty": {"mass": 1.0}}, "tune.uncertainty.mass: unknown key"),
    ({"baseline": {"method": "nelder"}}, "tune.baseline.method: must be cmaes or random"),
    ({"baseline": {"popsize": 2}}, "tune.baseline.popsize: 0 .* or >= 3"),
    ({"baseline": {"batch": 3}}, "tune.baseline.rollouts: the budget 4 is not a multiple"),
    ({"baseline": {"sigma0": 0}}, "tune.baseline.sigma0: must be > 0"),
    ({"baseline": {"sigma": 1}}, "tune.baseline.sigma: unknown key"),
    ({"baseline": {"every": 0}}, "tune.baseline.every: must be >= 1"),
])
def test_bad_tune_configs_are_rejected(tmp_path, change, match):
    from qbjax.tune import load_tune_config

    with pytest.raises(ConfigError, match=match):
        load_tune_config(_tiny_config(tmp_path, **change))


@pytest.mark.parametrize("change, text, match", [
    ({"lr": math.inf}, None, "tune.lr: must be a finite number"),
    ({"duration": math.inf}, None, "tune.duration: must be a finite number"),
    ({"validation": {"rollouts": 1e30}}, None, "tune.validation.rollouts: at most"),
    ({"stepz": 3}, None, "did you mean 'steps'"),
    ({}, "tune: {controller: smc, steps: 2, steps: 3}\nstudy: x.yaml\n",
     "tune.steps: duplicate key 'steps'"),
    ({}, b"tune: {controller: \xe9}\nstudy: x.yaml\n", "not UTF-8"),
    ({}, "tune: {controller: smc}\nstudy: 3\n", "study: expected a file name or a mapping"),
])
def test_bad_tuning_files_are_refused_before_anything_runs(tmp_path, change, text, match):
    """Non-finite numbers, absurd counts, misspelt and repeated keys, a file that is not
    UTF-8: each a `ConfigError` naming the file and the field."""
    from qbjax.tune import load_tune_config

    path = _tiny_config(tmp_path, **change)
    if isinstance(text, bytes):
        path.write_bytes(text)
    elif text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError, match=match) as e:
        load_tune_config(path)
    assert str(path) in str(e.value)


def test_training_uncertainty_widens_training_and_validation_only(tmp_path):
    """`tune.uncertainty` redraws the named factors for the training and validation
    streams; the other factors and the held-out test keep the study's distributions."""
    from qbjax.tune import build_problem, heldout_scenarios, load_tune_config

    nom = nominal_params()
    plain = load_tune_config(_tiny_config(tmp_path))
    wide = load_tune_config(_tiny_config(tmp_path, uncertainty={
        "m": {"dist": "uniform", "pct": 40}}))
    assert wide.study.uncertainty == plain.study.uncertainty
    lo, hi = wide.train_study.uncertainty["m"].support()
    assert (lo, hi) == pytest.approx((0.6 * nom.m, 1.4 * nom.m))
    pw, pp = build_problem(wide), build_problem(plain)
    m_train = np.concatenate([np.asarray(pw.sampler(i * 50, 50).params.m) for i in range(4)])
    m_val = np.asarray(pw.validation.params.m)
    # 200 uniform draws on +-40 %: some beyond the study's +-10 % on either side.
    assert m_train.min() >= lo - 1e-6 and m_train.max() <= hi + 1e-6
    assert m_train.min() < 0.85 * nom.m and m_train.max() > 1.15 * nom.m
    assert np.all((m_val >= lo - 1e-6) & (m_val <= hi + 1e-6))
    # Untouched factors: the same draws as without the override.
    np.testing.assert_array_equal(np.asarray(pw.sampler(0, 8).noise.sigma),
                                  np.asarray(pp.sampler(0, 8).noise.sigma))
    m_test = np.asarray(heldout_scenarios(wide, 50).params.m)
    np.testing.assert_array_equal(m_test, np.asarray(heldout_scenarios(plain, 50).params.m))
    assert np.all((m_test >= 0.9 * nom.m - 1e-6) & (m_test <= 1.1 * nom.m + 1e-6))
    # A different training set is a different run: resuming across the change is refused.
    assert wide.run_hash() != plain.run_hash()


def test_cli_tune_end_to_end(tmp_path, capsys):
    import pandas as pd

    from qbjax.cli.main import main
    from qbjax.study import load_gains

    cfg = _tiny_config(tmp_path)
    assert main(["tune", str(cfg), "--quiet", "--baseline", "--install"]) == 0
    out = tmp_path / "out"
    for f in ("history.csv", "history.parquet", "gains.yaml", "resolved.yaml",
              "checkpoints/tune.pkl", "baseline_history.csv", "heldout.parquet",
              "heldout_summary.csv"):
        assert (out / f).is_file(), f
    hist = pd.read_parquet(out / "history.parquet")
    assert list(hist["step"]) == [-1, 0, 1] and hist["val_loss"].notna().all()
    g = load_gains("smc", tmp_path / "gains" / "smc.yaml")
    space = tune.make_space("smc")
    for name in ("lam", "kp", "ks", "delta"):
        v = np.asarray(getattr(g, name))
        assert np.all(v >= np.float32(getattr(space.lo, name)))
        assert np.all(v <= np.float32(getattr(space.hi, name)))
    summary = pd.read_csv(out / "heldout_summary.csv")
    assert list(summary["b"]) == ["tuned", "baseline"] and (summary["n"] == 2).all()
    # The baseline's budget is the gradient run's 2 x 2 flights: one generation of 4.
    bh = pd.read_csv(out / "baseline_history.csv")
    assert list(bh["rollouts"]) == [0, 4] and list(bh["told"]) == [0, 4]
    # A second run into the same folder must be asked for; --resume of a finished run
    # keeps its history.
    assert main(["tune", str(cfg), "--quiet"]) == 2
    assert "--resume continues it" in capsys.readouterr().err
    assert main(["tune", str(cfg), "--quiet", "--resume", "--no-install"]) == 0
    pd.testing.assert_frame_equal(pd.read_parquet(out / "history.parquet"), hist)
    # A resume under a changed config is refused.
    assert main(["tune", str(_tiny_config(tmp_path, lr=0.5)), "--quiet", "--resume"]) == 2


@pytest.mark.parametrize("path", sorted(
    (Path(__file__).resolve().parent.parent / "configs").glob("tune_*.yaml")), ids=str)
def test_shipped_tuning_configs_load_and_their_installed_gains_respect_the_bounds(path):
    """Every shipped tuning file validates; a training uncertainty only widens the study's
    own ranges; gains installed from it lie inside its bounds (float32 rounding apart)."""
    from qbjax.study import load_gains
    from qbjax.tune import load_tune_config, start_gains

    tc = load_tune_config(path)
    for name, dist in tc.train_uncertainty.items():
        if name not in tc.study.uncertainty:
            continue  # a factor the study holds fixed: any training spread is a margin
        lo, hi = dist.support()
        slo, shi = tc.study.uncertainty[name].support()
        assert lo <= slo and hi >= shi, name
    if not Path(tc.gains).is_file():
        return
    space = tune.make_space(tc.controller, default=start_gains(tc), ratio=tc.ratio,
                            fields=tc.fields)
    g = load_gains(tc.controller, tc.gains)
    for v, lo, hi, free in zip(jax.tree.leaves(g), jax.tree.leaves(space.lo),
                               jax.tree.leaves(space.hi), jax.tree.leaves(space.free),
                               strict=True):
        v = np.asarray(v, np.float64)
        tol = 1e-6 * np.abs(v)
        assert np.all(~free | ((v >= lo - tol) & (v <= hi + tol)))
