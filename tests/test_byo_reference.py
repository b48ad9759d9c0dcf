"""Trajectories beyond the square: exact derivatives, C^4 joints, CSV paths, windows."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qbjax.core.reference import (
    WINDOWS,
    Square,
    reference,
    reference_window_stats,
    window_masks,
)
from qbjax.core.trajectories import Circle, CsvTrajectory, FigureEight, Waypoints
from qbjax.errors import ConfigError
from qbjax.study import parse_study

NAN = math.nan


_reference = jax.jit(reference, static_argnums=1)


def _derivs(traj, t):
    with jax.enable_x64(True):
        r = _reference(jnp.asarray(t, jnp.float64), traj)
        return [np.asarray(v, np.float64) for v in (r.pos, r.vel, r.acc, r.jerk, r.snap)]


def _circle():
    return Circle(duration=84.0)


def _eight():
    return FigureEight(duration=84.0, size=0.6, period=20.0)


def _waypoints():
    return Waypoints(duration=84.0, points=((20.0, 1.0, 0.0, NAN), (30.0, 1.0, 1.0, 0.6),
                                            (40.0, 0.0, 0.0, NAN)))


def test_circle_and_figure_eight_match_their_closed_forms_at_full_speed():
    """Between the speed ramps the phase is w (t - start): position and all four
    derivatives are the textbook ones (x = r sin(wt) has x'''' = r w^4 sin(wt))."""
    c = _circle()
    w = 2 * math.pi / c.period
    t = np.linspace(c.start + c.ramp + 0.01, c.end - c.ramp - 0.01, 301)
    a = w * (t - c.start)
    d = _derivs(c, t)
    r = c.radius
    for k in range(5):
        x = r * w**k * np.sin(a + k * math.pi / 2)
        y = (r if k == 0 else 0.0) - r * w**k * np.cos(a + k * math.pi / 2)
        np.testing.assert_allclose(d[k][:, 0], x, atol=1e-9)
        np.testing.assert_allclose(d[k][:, 1], y, atol=1e-9)
        np.testing.assert_allclose(d[k][:, 2], c.altitude if k == 0 else 0.0, atol=1e-12)
    e = _eight()
    w = 2 * math.pi / e.period
    t = np.linspace(e.start + e.ramp + 0.01, e.end - e.ramp - 0.01, 301)
    a = w * (t - e.start)
    d = _derivs(e, t)
    for k in range(5):
        x = e.size * w**k * np.sin(a + k * math.pi / 2)
        y = 0.5 * e.size * (2 * w) ** k * np.sin(2 * a + k * math.pi / 2)
        np.testing.assert_allclose(d[k][:, 0], x, atol=1e-9)
        np.testing.assert_allclose(d[k][:, 1], y, atol=1e-9)


@pytest.mark.parametrize("make", [_circle, _eight, _waypoints], ids=["circle", "figure8",
                                                                      "waypoints"])
def test_each_derivative_is_the_rate_of_the_one_before(make):
    """Central differences of derivative k match derivative k + 1 over the whole flight
    (float64; the step is small against the 0.5 s corners and 2 s speed ramps). Snap is
    continuous but has kinks at the window edges (C^4, not C^5), where the difference of
    jerk errs by O(h) instead of O(h^2): its bound is looser."""
    traj = make()
    h = 1e-5
    t = np.linspace(0.0, traj.duration, 2001)
    lo, hi = _derivs(traj, t - h), _derivs(traj, t + h)
    mid = _derivs(traj, t)
    for k in range(4):
        fd = (hi[k] - lo[k]) / (2 * h)
        scale = max(1.0, np.abs(mid[k + 1]).max())
        assert np.abs(fd - mid[k + 1]).max() < (2e-4 if k == 3 else 1e-6) * scale, k


@pytest.mark.parametrize("make", [_circle, _eight, _waypoints], ids=["circle", "figure8",
                                                                      "waypoints"])
def test_joints_are_continuous_up_to_the_fourth_derivative(make):
    """At every joint (ends of the corner windows and of the speed ramps, the climb and the
    descent) each derivative up to snap is continuous: its jump over +-1e-7 s is of the
    order of the next derivative times 1e-7 s (a C^3 path would jump in snap by O(1))."""
    traj = make()
    h = traj.smooth
    joints = [traj.takeoff[0] - h, traj.takeoff[0] + h, traj.takeoff[1] - h,
              traj.takeoff[1] + h]
    land = traj.landing_times()
    joints += [land[0] - h, land[0] + h, land[1] - h, land[1] + h]
    if isinstance(traj, Waypoints):
        joints += [p[0] + s for p in traj.points for s in (-h, h)]
    else:
        joints += [traj.start + s * traj.ramp for s in (-1, 1)]
        joints += [traj.end + s * traj.ramp for s in (-1, 1)]
    eps = 1e-7
    t = np.asarray(joints)
    a, b = _derivs(traj, t - eps), _derivs(traj, t + eps)
    for k in range(5):
        scale = max(1.0, np.abs(a[k]).max(), np.abs(b[k]).max())
        assert np.abs(b[k] - a[k]).max() < 1e-4 * scale, (k, np.abs(b[k] - a[k]).max())


def test_periodic_paths_start_and_stop_at_rest_at_the_origin():
    for traj in (_circle(), _eight()):
        for t in (traj.start - traj.ramp - 0.01, traj.end + traj.ramp + 0.01):
            d = _derivs(traj, np.array([t]))
            np.testing.assert_allclose(d[0][0, :2], 0.0, atol=1e-9)
            for k in range(1, 5):
                np.testing.assert_allclose(d[k][0, :2], 0.0, atol=1e-9)


def test_waypoints_fly_straight_legs_and_round_the_corners_by_the_smoothstep():
    """Outside the corner windows the path is the straight legs between the points; at a
    point's time it lies inside the corner by dv * 2h * P(1/2), P(1/2) = 35/512 the
    smoothstep's integral at its midpoint (by hand: 1/32 (7 - 7 + 2.5 - 0.3125))."""
    traj = _waypoints()
    h = traj.smooth
    d = _derivs(traj, np.array([25.0]))  # midway on the second leg, at constant speed
    np.testing.assert_allclose(d[0][0], [1.0, 0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(d[1][0], [0.0, 0.1, 0.02], atol=1e-12)
    t = np.array([30.0 - h - 1e-3, 30.0 + h + 1e-3])  # just outside the corner at (1, 1)
    pos = _derivs(traj, t)[0]
    np.testing.assert_allclose(pos[0], [1.0, 1.0 - 0.1 * (h + 1e-3), 0.6 - 0.02 * (h + 1e-3)],
                               atol=1e-12)
    np.testing.assert_allclose(pos[1], [1.0 - 0.1 * (h + 1e-3), 1.0 - 0.1 * (h + 1e-3),
                                        0.6 - 0.02 * (h + 1e-3)], atol=1e-12)
    corner = _derivs(traj, np.array([30.0]))[0][0]
    dv = np.array([-0.1 - 0.0, -0.1 - 0.1, -0.02 - 0.02])  # velocity after minus before
    np.testing.assert_allclose(corner, np.array([1.0, 1.0, 0.6]) + dv * 2 * h * 35 / 512,
                               atol=1e-12)


def test_square_windows_only_on_the_square():
    sq = Square()
    c = _circle()
    t = jnp.asarray(20.0)
    assert np.asarray(window_masks(t, sq)).tolist() == np.asarray(
        window_masks(t, sq.duration)).tolist() == [False, True, False, False, False, True]
    assert np.asarray(window_masks(t, c)).tolist() == [False] * len(WINDOWS) + [True]
    mean, var = reference_window_stats(c, 0.1)
    assert np.isnan(mean[: len(WINDOWS)]).all() and np.isfinite(mean[-1]).all()


def _write_csv(path, t, cols, header="t,x,y,z,psi"):
    rows = [header] + [",".join(f"{v:.17g}" for v in row) for row in zip(t, *cols,
                                                                           strict=True)]
    path.write_text("\n".join(rows) + "\n")


def test_csv_spline_interpolates_and_recovers_analytic_derivatives(tmp_path):
    """A quintic spline through 0.05 s samples of smooth functions: exact at the samples,
    and its four derivatives close to the functions' own (away from the ends, where the
    spline's end conditions differ from the function)."""
    t = np.arange(0.0, 20.0001, 0.05)
    w = 0.5
    x = 0.3 * np.sin(w * t)
    y = 0.2 * np.cos(w * t)
    z = 0.4 + 0.1 * np.sin(w * t)
    psi = 0.1 * np.sin(w * t)
    _write_csv(tmp_path / "p.csv", t, (x, y, z, psi))
    traj = CsvTrajectory.from_csv(tmp_path / "p.csv", duration=20.0)
    ti = np.linspace(3.0, 17.0, 97)
    with jax.enable_x64(True):  # one call (one compilation) for every instant asked
        r = _reference(jnp.asarray(np.concatenate([t, ti, [25.0]])), traj)
    d = [np.asarray(v, np.float64) for v in (r.pos, r.vel, r.acc, r.jerk, r.snap)]
    np.testing.assert_allclose(d[0][: t.size], np.stack([x, y, z], -1), atol=1e-10)
    np.testing.assert_allclose(np.asarray(r.psi)[: t.size], psi, atol=1e-10)
    end = [v[-1:] for v in d]
    d = [v[t.size:-1] for v in d]
    for k in range(1, 5):
        want = np.stack([0.3 * w**k * np.sin(w * ti + k * math.pi / 2),
                         0.2 * w**k * np.cos(w * ti + k * math.pi / 2),
                         0.1 * w**k * np.sin(w * ti + k * math.pi / 2)], -1)
        assert np.abs(d[k] - want).max() < 1e-4 * w**k, k
    # Beyond the samples the end values are held, at rest.
    np.testing.assert_allclose(end[0][0], [x[-1], y[-1], z[-1]], atol=1e-10)
    for k in range(1, 5):
        assert np.all(end[k] == 0.0)


def test_csv_smoothing_trades_fidelity_for_smoothness(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 10.0001, 0.05)
    clean = 0.3 * np.sin(0.5 * t)
    noisy = clean + rng.normal(0.0, 0.002, t.size)
    _write_csv(tmp_path / "n.csv", t, (noisy, 0 * t, 0 * t + 0.4), header="t,x,y,z")
    exact = CsvTrajectory.from_csv(tmp_path / "n.csv", duration=10.0)
    smooth = CsvTrajectory.from_csv(tmp_path / "n.csv", smoothing=t.size * 0.002**2,
                                    duration=10.0)
    ti = np.linspace(2.0, 8.0, 200)
    snap_exact = np.abs(_derivs(exact, ti)[4][:, 0]).max()
    snap_smooth = np.abs(_derivs(smooth, ti)[4][:, 0]).max()
    assert snap_smooth < snap_exact / 10
    assert np.abs(_derivs(smooth, ti)[0][:, 0] - 0.3 * np.sin(0.5 * ti)).max() < 0.003


@pytest.mark.parametrize("text, match", [
    (None, "no such file"),
    ("t,x,y\n0,0,0\n", "header lacks column"),
    ("t,x,y,z\n" + "".join(f"{i},0,0,0\n" for i in range(3)) + "3,zero,0,0\n"
     + "".join(f"{i},0,0,0\n" for i in range(4, 9)), "line 5: column x: not a number"),
    ("t,x,y,z\n" + "".join(f"{i},0,0,0\n" for i in (0, 1, 2, 2, 3, 4, 5)),
     "line 5: t = 2 does not increase"),
    ("t,x,y,z\n0,0,0,0\n1,0,0,0\n", "quintic spline needs at least 6"),
    ("t,x,y,z\n" + "".join(f"{i},0,0,0\n" for i in range(5)) + "5,nan,0,0\n",
     "must be finite"),
])
def test_csv_errors_name_the_file_and_line(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        parse_study({"controllers": ["smc"], "reference": {"kind": "csv", "file": "bad.csv"}},
                    file="study.yaml", base=tmp_path)
    assert str(err.value).startswith("study.yaml: reference.file: ") and "bad.csv" in str(
        err.value)


@pytest.mark.parametrize("ref, match", [
    ({"kind": "spiral"}, "reference.kind: must be one of"),
    ({"kind": "circle", "radius": -1}, "reference.radius: must be > 0"),
    ({"kind": "circle", "diameter": 1}, "reference.diameter: unknown key"),
    ({"kind": "circle", "laps": 5}, "after the flight ends"),
    ({"kind": "circle", "landing": [50, 57]}, "after the landing starts"),
    ({"kind": "waypoints", "points": [[4.6, 1, 0]]}, r"reference.points\[0\]"),
    ({"kind": "waypoints", "points": [[20, 1]]}, "reference.points.0: expected"),
])
def test_bad_reference_sections_are_named(ref, match):
    with pytest.raises(ConfigError, match=match) as err:
        parse_study({"controllers": ["smc"], "reference": ref}, file="s.yaml")
    assert str(err.value).startswith("s.yaml: ")


def test_a_reference_section_is_resolved_and_hashed():
    from qbjax.study import study_hashes, study_to_dict

    plain = parse_study({"controllers": ["smc"]})
    circ = parse_study({"controllers": ["smc"], "reference": {"kind": "circle", "radius": 1}})
    again = parse_study(study_to_dict(circ))
    assert again.trajectory() == circ.trajectory()
    assert isinstance(plain.trajectory(), Square) and "reference" not in study_to_dict(plain)
    g = {"smc": None}
    assert study_hashes(plain, g)["scenario"] != study_hashes(circ, g)["scenario"]
    # Altitude and duration come from sim, as for the square.
    short = parse_study({"controllers": ["smc"], "sim": {"duration": 60.0, "altitude": 0.7},
                         "reference": {"kind": "figure8", "laps": 1}})
    assert short.trajectory().duration == 60.0 and short.trajectory().altitude == 0.7


def test_smc_flies_each_reference_closely(tmp_path):
    """SMC (default gains, noise off) follows a figure-eight and a CSV path within a few
    centimetres (the circle flies in tests/test_byo.py's sweep; waypoints are built as the
    square, which the controller tests fly); 5 ms RK4 steps keep the programs small.
    Flown once by hand, timed waypoints (0.3 m legs of 3 s) gave 0.034 m at most."""
    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.rollout import SimConfig, rollout_one
    from qbjax.core.scenario import make_scenario, no_noise

    kw = {"duration": 14.0, "takeoff": (0.2, 1.2), "smooth": 0.2}
    t = np.arange(0.0, 14.0001, 0.1)
    s = np.clip(t / 2, 0, 1)
    z = 0.4 * s * s * (3 - 2 * s)  # a climb to 0.4 m by 2 s, then out and back along x
    x = 0.3 * np.sin(np.pi * np.clip((t - 3) / 8, 0, 1)) ** 2
    _write_csv(tmp_path / "path.csv", t, (x, 0 * t, z), header="t,x,y,z")
    trajs = {
        "figure8": FigureEight(size=0.3, period=10.0, laps=1, start=2.5, ramp=1.0, **kw),
        "csv": CsvTrajectory.from_csv(tmp_path / "path.csv", duration=14.0),
    }
    p = nominal_params(drag=True)
    sc = make_scenario(p, noise=no_noise())
    g = get_controller("smc").default_gains()
    for name, traj in trajs.items():
        out = rollout_one(SimConfig(square=traj, noise=False, dt=0.005, substeps=1), "smc",
                          g, p, sc)
        assert not bool(out["crashed"]), name
        assert float(out["max_err"]) < 0.06 and float(out["rmse"]) < 0.02, (
            name, float(out["max_err"]), float(out["rmse"]))
        assert np.isnan(np.asarray(out["win_mean"])[:-1]).all(), name  # no thesis windows
