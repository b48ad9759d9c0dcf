"""The thesis' square trajectory (Chapter 4-5 flights), smooth to the 4th derivative.

Take-off to altitude z* by 5 s, hover at the origin until 15 s, a 1.5 m x 1.5 m square of
four 15 s constant-speed legs (15-30 s: y 0 -> 1.5; 30-45 s: x 0 -> -1.5; 45-60 s:
y 1.5 -> 0; 60-75 s: x -1.5 -> 0), then a landing. psi_d = 0 throughout.

Corners. Each axis is piecewise linear in time, i.e. a sum of ramps ``a_k * relu(t - t_k)``.
Every ramp is replaced by ``S(t - t_k)``, where S' is the C^3 smoothstep
``35 x^4 - 84 x^5 + 70 x^6 - 20 x^7`` of ``x = (s + h) / (2 h)`` over ``[-h, h]``. S equals
the ramp exactly outside the corner window ``|t - t_k| <= h`` (the smoothstep is symmetric,
so it integrates to h), and position is C^4: velocity, acceleration, jerk and snap are exact
closed forms, as the feedback linearization needs.

The other trajectories (circle, figure-eight, waypoints, CSV paths; `TRAJECTORIES`) are in
`qbjax.core.trajectories`; they share the square's smoothed ramps (`smooth_ramp`,
`ramp_sum`, `waypoint_ramps`), its take-off and landing, and `reference` evaluates any of
them.

The thesis' table windows (`WINDOWS`) belong to the square: on every other trajectory only
the whole-flight ("overall") window is filled, the others are NaN.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

WINDOWS: tuple[tuple[float, float], ...] = (
    (5.0, 15.0),
    (15.0, 30.0),
    (30.0, 45.0),
    (45.0, 60.0),
    (60.0, 75.0),
)
"""The thesis' table windows [s] (Tables 4-1..4-3, 5-1..5-3); "overall" is added as 0..T."""

WINDOW_NAMES: tuple[str, ...] = ("5-15", "15-30", "30-45", "45-60", "60-75", "overall")


class Ref(NamedTuple):
    """Reference at one instant; each position entry is (3,) for x, y, z.

    Attributes:
        pos: position [m].
        vel: velocity [m/s].
        acc: acceleration [m/s^2].
        jerk: jerk [m/s^3].
        snap: snap [m/s^4].
        psi: yaw [rad] (its derivatives are zero on the square).
    """

    pos: jnp.ndarray
    vel: jnp.ndarray
    acc: jnp.ndarray
    jerk: jnp.ndarray
    snap: jnp.ndarray
    psi: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class Square:
    """The thesis square; static (hashable), so the breakpoints are compile-time constants.

    Attributes:
        altitude: flight altitude z* [m] (0.4 in Chapter 4, 0.5 in Chapter 5).
        side: side of the square [m] (thesis: 1.5).
        takeoff: (start, end) of the climb ramp [s]; with `smooth` = 0.5 the climb is over
            by 5 s, where the thesis' first window starts.
        legs: start times of the four 15 s legs [s].
        leg_time: duration of a leg [s].
        landing: (start, end) of the descent ramp [s]. The thesis' overall means imply a
            record of about 82-84 s; with `duration` 84 s the vehicle is down at 83.5 s.
        smooth: half-width h of each smoothed corner [s].
        duration: flight duration, the end of the "overall" window [s].
    """

    altitude: float = 0.4
    side: float = 1.5
    takeoff: tuple[float, float] = (0.5, 4.5)
    legs: tuple[float, float, float, float] = (15.0, 30.0, 45.0, 60.0)
    leg_time: float = 15.0
    landing: tuple[float, float] = (76.0, 83.0)
    smooth: float = 0.5
    duration: float = 84.0

    kind = "square"
    windows = WINDOWS

    def waypoints(self) -> tuple[list[tuple[float, float]], ...]:
        """Piecewise-linear waypoints ``(t, value)`` of x, y and z before smoothing."""
        s, L, z = self.side, self.leg_time, self.altitude
        t1, t2, t3, t4 = self.legs
        x = [(t2, 0.0), (t2 + L, -s), (t4, -s), (t4 + L, 0.0)]
        y = [(t1, 0.0), (t1 + L, s), (t3, s), (t3 + L, 0.0)]
        zz = [(self.takeoff[0], 0.0), (self.takeoff[1], z), (self.landing[0], z),
              (self.landing[1], 0.0)]
        return x, y, zz

    def ramps(self) -> tuple[np.ndarray, np.ndarray]:
        """Corner times (3, K) and slope changes (3, K) of the three axes (zero padded)."""
        return waypoint_ramps(self.waypoints())


def waypoint_ramps(waypoints) -> tuple[np.ndarray, np.ndarray]:
    """Corner times (3, K) and slope changes (3, K) of per-axis piecewise-linear waypoints.

    Each axis is ``(t, value)`` pairs starting from the value 0, constant before the first
    and after the last time (zero padded to a common K).
    """
    rows_t, rows_a = [], []
    for wp in waypoints:
        ts = [t for t, _ in wp]
        slopes = [0.0] + [(wp[i + 1][1] - wp[i][1]) / (ts[i + 1] - ts[i])
                          for i in range(len(wp) - 1)] + [0.0]
        rows_t.append(ts)
        rows_a.append([slopes[i + 1] - slopes[i] for i in range(len(ts))])
    K = max(1, max(len(r) for r in rows_t))
    T = np.zeros((len(rows_t), K))
    A = np.zeros((len(rows_t), K))
    for i, (ts, a) in enumerate(zip(rows_t, rows_a, strict=True)):
        T[i, : len(ts)] = ts
        A[i, : len(a)] = a
    return T, A


def smooth_ramp(s: jnp.ndarray, h: float) -> tuple[jnp.ndarray, ...]:
    """S(s) and its first four derivatives (see the module docstring)."""
    w = 2.0 * h
    x = jnp.clip((s + h) / w, 0.0, 1.0)
    x2 = x * x
    om = 1.0 - x
    P = x2 * x2 * x * (7.0 - 14.0 * x + 10.0 * x2 - 2.5 * x2 * x)  # int_0^x smoothstep
    S0 = w * P + jnp.maximum(s - h, 0.0)
    S1 = x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x2 * x)
    S2 = 140.0 * x2 * x * om**3 / w
    S3 = 420.0 * x2 * om * om * (1.0 - 2.0 * x) / w**2
    S4 = 840.0 * x * om * ((1.0 - 2.0 * x) ** 2 - x * om) / w**3
    return S0, S1, S2, S3, S4


def ramp_sum(t: jnp.ndarray, T: np.ndarray, A: np.ndarray, h: float) -> tuple:
    """Position and its four derivatives (..., 3) of per-axis sums of smoothed ramps."""
    dtype = jnp.result_type(t, jnp.float32)
    T = jnp.asarray(T, dtype)
    A = jnp.asarray(A, dtype)
    t = jnp.asarray(t, dtype)
    derivs = smooth_ramp(t[..., None, None] - T, h)
    return tuple(jnp.sum(A * d, axis=-1) for d in derivs)


def reference(t: jnp.ndarray, sq) -> Ref:
    """The reference trajectory `sq` and its derivatives at time t [s].

    `sq` is static (a hashable dataclass): the choice of trajectory is made in Python when
    the rollout is traced, never on traced values.
    """
    if not isinstance(sq, Square):
        return sq.evaluate(t)
    T, A = sq.ramps()
    pos, vel, acc, jerk, snap = ramp_sum(t, T, A, sq.smooth)
    return Ref(pos, vel, acc, jerk, snap, jnp.zeros(jnp.shape(t), pos.dtype))


def window_masks(t: jnp.ndarray, duration) -> jnp.ndarray:
    """(6,) membership of t in the thesis windows and in the overall window [0, T].

    Args:
        t: time [s].
        duration: the flight's duration T [s], or the trajectory itself: a trajectory
            other than the square has no thesis windows (their membership is all False, so
            their statistics come out NaN) and only the overall one.
    """
    windows = WINDOWS
    if not isinstance(duration, int | float):
        windows = getattr(duration, "windows", ())
        duration = duration.duration
    nan = math.nan  # an empty window: no t lies in [nan, nan]
    lo = [w[0] for w in windows] + [nan] * (len(WINDOWS) - len(windows))
    hi = [w[1] for w in windows] + [nan] * (len(WINDOWS) - len(windows))
    lo = jnp.array(lo + [0.0], dtype=jnp.result_type(t, jnp.float32))
    hi = jnp.array(hi + [duration], dtype=lo.dtype)
    return (t >= lo) & (t <= hi)


_jit_reference = jax.jit(lambda t, sq: reference(t, sq), static_argnums=1)


@functools.lru_cache(maxsize=32)
def reference_window_stats(sq, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (6, 3) of the reference over each window, sampled every dt.

    The rollout samples positions on the same grid, so these are the "Ref" rows of the
    thesis tables for this simulation.
    """
    n = int(round(sq.duration / dt))
    t = np.arange(n) * dt  # the control instants k * dt, k = 0 .. n - 1
    with jax.ensure_compile_time_eval():  # host constants, also when called while tracing
        # One compiled call: evaluated op by op, the nested derivatives of the other
        # trajectories took seconds.
        pos = np.asarray(_jit_reference(jnp.asarray(t), sq).pos, dtype=np.float64)
        mask = np.asarray(window_masks(jnp.asarray(t)[:, None], sq))
    nan = np.full(3, np.nan)
    sel = [pos[mask[:, k]] for k in range(mask.shape[1])]
    means = np.stack([s.mean(axis=0) if len(s) else nan for s in sel])  # NaN: window not flown
    vars_ = np.stack([s.var(axis=0) if len(s) else nan for s in sel])
    return means, vars_
