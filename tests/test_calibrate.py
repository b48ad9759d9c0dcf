"""`qbjax calibrate`: the loss's gradient, identifiability, resume, configs refused."""

from __future__ import annotations

import copy
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from qbjax import calibrate as cal
from qbjax.calibrate import config as cio
from qbjax.calibrate.flight_tests import load_flight_tests
from qbjax.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent

# A small world: SMC on the Chapter 4 square at 25 Hz control / 50 Hz RK4 (it still flies
# the square), 20 s: fitted on the hover and the start of the first leg.
STUDY = {
    "name": "calib_test", "seed": 3, "controllers": ["smc"],
    "sim": {"duration": 84.0, "altitude": 0.4, "drag": True, "physics_rate": 50.0,
            "control_rate": 25.0},
    "noise": {"preset": "default"},
    "record": {"every": 0.2},
}
CALIB = {
    "controller": "smc", "duration": 20.0, "steps": 4, "batch": 2, "seed": 11,
    "lr": 0.2, "warmup": 0, "checkpoint_every": 1, "average": 0.5,
    "weights": {"variance": 1.0, "offset": 0.25, "prior": 0.0},
    "params": {
        "sensor_xy": {"keys": ["noise.x.sigma", "noise.y.sigma"], "kind": "value",
                      "init": 0.002, "lo": 1.0e-4, "hi": 0.05, "unit": "m"},
        "sensor_z": {"keys": ["noise.z.sigma"], "kind": "value", "init": 0.002,
                     "lo": 1.0e-4, "hi": 0.05, "unit": "m"},
    },
}


def _config(tmp_path, **changes) -> dict:
    c = copy.deepcopy(CALIB)
    c.update(changes)
    c.setdefault("output", str(tmp_path / "out"))
    c.setdefault("preset", str(tmp_path / "preset.yaml"))
    return {"study": copy.deepcopy(STUDY), "calibrate": c}


@pytest.fixture(scope="module")
def ft():
    return load_flight_tests()


@pytest.fixture(scope="module")
def problem(ft, tmp_path_factory):
    cc = cio.parse_calib_config(_config(tmp_path_factory.mktemp("c")), file="c.yaml")
    pb = cio.build_problem(cc, ft)  # windows starting before 20 s: x, y 5-15; x, z 15-30
    assert len(pb.targets.log_var) == 4
    return cc, pb


def test_targets_are_the_usable_constant_windows(ft):
    t = cal.flight_targets(ft, ["smc"], ["4-1", "4-2", "4-3"])
    wins = [(int(w), int(a)) for w, a in t.var_idx]
    # x: 5-15, 15-30; y: 5-15; z: 15-30 .. 60-75 (window index, axis index)
    assert wins == [(0, 0), (1, 0), (0, 1), (1, 2), (2, 2), (3, 2), (4, 2)]
    assert np.allclose(np.exp(t.log_var), [0.000131, 0.000630, 0.000193, 0.0000245,
                                           0.0000416, 0.0000266, 0.0000414])
    # offsets: x (19.6 mm, -0.783 mm), y (-2.0 mm), z (1.5, -3.1, 0.1, -5.5 mm)
    assert t.off_sq[0] == pytest.approx((0.0196**2 + 0.000783**2) / 2)
    assert t.off_sq[1] == pytest.approx(0.0020**2)
    assert t.off_sq[2] == pytest.approx(np.mean(np.square([0.0015, -0.0031, 0.0001,
                                                           -0.0055])), rel=1e-6)
    # FLC's hover x variance is flagged (negative): left out.
    flc = cal.flight_targets(ft, ["flc"])
    assert (0, 0) not in [(int(w), int(a)) for w, a in flc.var_idx]


def test_bounds_keep_parameters_inside():
    p = cal.CalibParam("tau", ("disturbance.wind_x",), "value", 1.0, 0.01, 10.0)
    sp = cal.Space((p,))
    for u in (-1e3, -3.0, 0.0, 3.0, 1e3):
        v = sp.values(jnp.asarray([u], jnp.float32))[0]
        assert np.float32(0.01) <= v <= np.float32(10.0)  # the bounds as float32 holds them
    assert float(sp.values(jnp.asarray(sp.u_of([0.37])))[0]) == pytest.approx(0.37, rel=1e-5)


def test_preset_study_flies_the_calibrations_scenarios(ft, tmp_path):
    """A std-type parameter: the calibration samples N(0, 1) and scales by theta; the preset
    study draws N(0, theta^2) from the same stream, i.e. the same scenarios."""
    raw = _config(tmp_path)
    raw["calibrate"]["params"]["bias_xy"] = {
        "keys": ["noise.x.bias", "noise.y.bias"], "kind": "std", "init": 0.003,
        "lo": 1.0e-4, "hi": 0.05, "unit": "m"}
    cc = cio.parse_calib_config(raw, file="c.yaml")
    pb = cio.build_problem(cc, ft)
    vals = {"sensor_xy": 0.004, "sensor_z": 0.003, "bias_xy": 0.007}
    unit = pb.sampler(0, 3)
    got = pb.space.apply(jnp.asarray([vals[n] for n in pb.space.names]), unit)
    from qbjax.study.sampling import make_sampler

    st = cio.calibrated_study(cc, vals).replace(seed=cc.seed)
    direct = make_sampler(st)(jnp.arange(3, dtype=jnp.int32))[0]
    np.testing.assert_allclose(np.asarray(got.noise.bias), np.asarray(direct.noise.bias),
                               rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(got.noise.sigma), np.asarray(direct.noise.sigma))
    b = np.asarray(direct.noise.bias)
    assert np.all(b[:, [0, 2]] != 0.0) and np.all(b[:, 4:] == 0.0)  # x, y biased only
    sec = cio.preset_sections(cc, vals)
    assert sec["noise"]["x"] == {"sigma": 0.004,
                                 "bias": {"dist": "normal", "mean": 0.0, "std": 0.007}}
    assert sec["noise"]["z"] == {"sigma": 0.003}


SCHED = cal.Schedule(steps=24, lr=0.08, warmup=0, final_lr=0.05, average=0.25,
                     checkpoint_every=1)


@pytest.fixture(scope="module")
def step(problem):
    """The one compiled training step every test below shares (loss and gradient)."""
    _, pb = problem
    fn = cal.train_step(pb, SCHED)
    opt0 = SCHED.optimizer().init(jnp.asarray(pb.space.init()))
    sc = pb.sampler(0, pb.batch)

    def at(u, log_var, off_sq, scenarios=sc):
        out = fn(jnp.asarray(u, jnp.float32), opt0, pb.gains, pb.nominal, scenarios,
                 jnp.asarray(log_var, jnp.float32), jnp.asarray(off_sq, jnp.float32))
        return float(out[2]), np.asarray(out[3], np.float64), out[5]

    return at


def test_gradient_matches_central_differences(problem, step):
    _, pb = problem
    args = [np.asarray(a) for a in cal.target_args(pb.targets)]
    u0 = np.asarray(pb.space.init(), np.float64) + np.array([0.3, -0.2])
    L0, g, _ = step(u0, *args)
    h = 1e-2  # float32 flights: the differences need a step well above their rounding
    fd = []
    for i in range(len(u0)):
        e = np.zeros_like(u0)
        e[i] = h
        fd.append((step(u0 + e, *args)[0] - step(u0 - e, *args)[0]) / (2 * h))
    assert np.isfinite(L0) and np.all(np.isfinite(g)) and np.all(np.abs(g) > 1e-3)
    np.testing.assert_allclose(g, fd, rtol=0.03, atol=1e-3)


TRUTH = {"sensor_xy": 0.006, "sensor_z": 0.004}


@pytest.fixture(scope="module")
def identified(problem, step):
    """Tables the simulator made at TRUTH (two batches of the fit's own stream, pooled),
    fitted from 3 mm (x, y) and 2 mm (z)."""
    _, pb = problem
    u_true = pb.space.u_of([TRUTH[n] for n in pb.space.names])
    pools = [pb.sampler(0, pb.batch), pb.sampler(pb.batch, pb.batch)]
    n_t, n_o = len(pb.targets.log_var), 3
    logv, m2 = np.zeros(n_t), np.zeros(n_o)
    eps2 = cal.OFFSET_EPS**2
    for sc in pools:
        _, _, aux = step(u_true, np.zeros(n_t), np.zeros(n_o), sc)
        logv += np.asarray(aux["log_ratio"], np.float64) / len(pools)  # = log v (target 0)
        r = np.asarray(aux["off_log_ratio"], np.float64)  # = log(m2 + eps2) - log(eps2)
        m2 += (np.exp(r) * eps2 - eps2) / len(pools)
    synth = pb.targets._replace(log_var=logv, off_sq=np.where(np.isfinite(pb.targets.off_sq),
                                                              m2, np.nan))
    fit = dataclasses.replace(pb, targets=synth,
                              sampler=lambda start, n: pools[(start // n) % 2])
    s0 = cal.init_state(fit, SCHED, pb.space.u_of([0.003, 0.002]))
    return fit, s0, cal.run(fit, SCHED, s0)


def test_identifiability_recovers_known_parameters(identified):
    """Both sensor sigmas within 10 % (the fit flies the tables' own four flights, so what
    is left is the optimiser's error: 24 Adam steps, the last quarter averaged)."""
    fit, _, st = identified
    got = cal.result(fit, st)
    assert got["sensor_xy"] == pytest.approx(TRUTH["sensor_xy"], rel=0.10)
    assert got["sensor_z"] == pytest.approx(TRUTH["sensor_z"], rel=0.10)
    assert st.history[-1]["loss"] < 0.1 * st.history[0]["loss"]


def test_interrupted_calibration_resumes_identically(identified, tmp_path):
    """Interrupted after 3 steps, resumed from the checkpoint to step 6: the same steps as
    the uninterrupted run of the test above (its history holds every step's values)."""
    fit, s0, whole = identified
    ck = tmp_path / "ck.pkl"
    part = cal.run(fit, SCHED, s0, stop=3, checkpoint=ck, meta={"run_hash": "h"})
    assert part.step == 3
    state, meta = cal.load_checkpoint(ck)
    assert meta == {"run_hash": "h"} and state.step == 3
    resumed = cal.run(fit, SCHED, state, stop=6)
    strip = lambda h: [{k: v for k, v in r.items() if k != "wall"} for r in h]  # noqa: E731
    assert strip(resumed.history) == strip(whole.history[:6])
    assert all(r["finite"] for r in resumed.history)
    # And to the end: the averaged result is the uninterrupted one.
    rest = cal.run(fit, SCHED, cal.load_checkpoint(ck)[0])
    np.testing.assert_array_equal(rest.u_sum, whole.u_sum)
    assert cal.result(fit, rest) == cal.result(fit, whole)


@pytest.mark.parametrize("change, field", [
    ({"calibrate": {"colour": 1}}, "calibrate.colour"),
    ({"params": {"s": {"keys": ["noise.x.sigma"], "init": 0.01, "lo": 0.02, "hi": 0.1}}},
     "calibrate.params.s"),
    ({"params": {"s": {"keys": ["noise.x.sigma"], "init": 0.01, "lo": -1.0, "hi": 0.1}}},
     "calibrate.params.s.lo"),
    ({"params": {"s": {"keys": ["noise.x.colour"], "init": 0.01, "lo": 0.001, "hi": 0.1}}},
     "calibrate.params.s.keys[0]"),
    ({"params": {"t": {"keys": ["disturbance.turb_force_tau"], "init": 1.0, "lo": 0.001,
                       "hi": 5.0}}}, "calibrate.params.t"),
    ({"params": {"t": {"keys": ["disturbance.turb_force_tau"], "init": 1.0, "lo": 0.1,
                       "hi": 20.0}}}, "calibrate.params.t"),
    ({"params": {"s": {"keys": ["noise.x.sigma"], "kind": "sometimes", "init": 0.01,
                       "lo": 0.001, "hi": 0.1}}}, "calibrate.params.s.kind"),
    ({"params": {"s": {"keys": ["noise.x.sigma"], "init": 0.01, "hi": 0.1}}},
     "calibrate.params.s.lo"),
    ({"params": {}}, "calibrate.params"),
    ({"tables": ["4-9"]}, "calibrate.tables[0]"),
    ({"seed": 3}, "calibrate.seed"),
    ({"duration": 100.0}, "calibrate.duration"),
    ({"steps": 0}, "calibrate.steps"),
    ({"weights": {"variance": -1.0}}, "calibrate.weights.variance"),
    ({"controller": "pid"}, "calibrate.controller"),
])
def test_bad_configs_are_refused_with_the_field(tmp_path, change, field):
    raw = _config(tmp_path)
    if "calibrate" in change:
        raw["calibrate"].update(change["calibrate"])
    elif "params" in change:
        raw["calibrate"]["params"] = change["params"]
    else:
        raw["calibrate"].update(change)
    with pytest.raises(ConfigError) as e:
        cio.parse_calib_config(raw, file="bad.yaml")
    assert "bad.yaml" in str(e.value) and field in str(e.value)


@pytest.mark.parametrize("change, match", [
    ({"lr": math.inf}, "calibrate.lr: must be a finite number"),
    ({"duration": -math.inf}, "calibrate.duration: must be a finite number"),
    ({"report": {"rollouts": 1e30}}, "calibrate.report.rollouts: at most"),
    ({"stepz": 3}, "did you mean 'steps'"),
])
def test_non_finite_and_absurd_values_are_refused(tmp_path, change, match):
    with pytest.raises(ConfigError, match=match) as e:
        cio.parse_calib_config(_config(tmp_path, **change), file="bad.yaml")
    assert "bad.yaml" in str(e.value)


def test_duplicate_keys_and_non_utf8_files_are_refused(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("study: s.yaml\ncalibrate: {controller: smc, controller: flc}\n")
    with pytest.raises(ConfigError, match="calibrate.controller: duplicate key"):
        cio.load_calib_config(p)
    p.write_bytes(b"study: s.yaml\ncalibrate: {controller: \xe9}\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        cio.load_calib_config(p)


def test_cli_refuses_a_bad_config_and_writes_nothing(tmp_path):
    raw = _config(tmp_path)
    raw["calibrate"]["params"]["sensor_xy"]["hi"] = 0.001  # below init
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(raw))
    r = subprocess.run([sys.executable, "-m", "qbjax.cli.main", "calibrate", str(p)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "bad.yaml" in r.stderr and "calibrate.params.sensor_xy" in r.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "preset.yaml").exists()


def test_shipped_calibration_config_is_valid():
    path = ROOT / "configs" / "calibrate.yaml"
    if not path.is_file():
        pytest.skip("no shipped calibration config")
    cc = cio.load_calib_config(path)
    assert cc.controller == "smc" and cc.gains == "default"
    assert set(cc.tables) == {"4-1", "4-2", "4-3"}
    for p in cc.space.params:
        assert p.lo > 0 and math.isfinite(p.hi)
