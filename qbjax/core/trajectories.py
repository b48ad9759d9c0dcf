"""The reference trajectories other than the thesis square, all C^4 like it.

Chosen in a study's ``reference:`` section or by ``qbjax simulate --reference``
(`TRAJECTORIES`): a circle, a figure-eight (lemniscate of Gerono), timed waypoints and a
path read from CSV. Each takes off and lands as the square does (the same climb and descent
ramps of `qbjax.core.reference`, at the same times relative to the flight), and each is C^4,
so every controller, FLC's 4th-order feedback linearization included, gets continuous
velocity, acceleration, jerk and snap:

- `Waypoints`: piecewise-linear in time between given points, every corner smoothed by the
  square's smoothstep (exact closed-form derivatives); the square is one such path.
- `Circle`, `FigureEight`: analytic curves of a phase ``phi(t)``; the phase rate rises
  from 0 to ``2 pi / period`` and back with the same smoothed ramps, so the vehicle starts
  and stops at rest at the origin. Derivatives are exact: forward-mode differentiation
  (nested `jax.jvp`) of the closed form, not finite differences.
- `CsvTrajectory`: a quintic spline (degree 5, hence C^4) through (or, with `smoothing`,
  near) the samples of t, x, y, z, psi, fitted once on the host by FITPACK
  (`scipy.interpolate.splrep`) and evaluated as piecewise polynomials with exact
  derivatives; before the first and after the last sample the end values are held.

Each is a static (hashable) dataclass with ``evaluate(t) -> Ref``, which
`qbjax.core.reference.reference` calls. The thesis' table windows belong to the square: on
these only the whole-flight ("overall") window is filled, the others are NaN.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qbjax.core.reference import Ref, Square, ramp_sum, smooth_ramp, waypoint_ramps
from qbjax.errors import ConfigError


def _derivatives(f: Callable, t: jnp.ndarray, n: int = 4) -> list:
    """``[f(t), f'(t), .., f^(n)(t)]`` by nested forward-mode differentiation.

    `f` must act elementwise in t (each output row depends on its own t only), so that a
    tangent of ones gives the derivative of every element.
    """
    if n == 0:
        return [f(t)]
    prim, tan = jax.jvp(lambda s: _derivatives(f, s, n - 1), (t,), (jnp.ones_like(t),))
    return [*prim, tan[-1]]


@dataclasses.dataclass(frozen=True)
class _Flight:
    """Take-off and landing shared by the trajectories other than the square.

    Attributes:
        altitude: flight altitude z* [m].
        duration: flight duration [s].
        takeoff: (start, end) of the climb [s], as the square's.
        landing: (start, end) of the descent [s]; None: the square's timing relative to
            the end (``(duration - 8, duration - 1)``) when the flight leaves room for it
            after the horizontal motion, else none (the vehicle hovers to the end, as on a
            square cut short).
        smooth: half-width h of each smoothed corner [s].
    """

    altitude: float = 0.4
    duration: float = 84.0
    takeoff: tuple[float, float] = (0.5, 4.5)
    landing: tuple[float, float] | None = None
    smooth: float = 0.5

    windows = ()  # the thesis' windows belong to the square

    def landing_times(self) -> tuple[float, float] | None:
        if self.landing is not None:
            return tuple(self.landing)
        lo = self.duration - 8.0
        room = max(self.takeoff[1] + 2 * self.smooth, self._busy_end() + self.smooth)
        return (lo, self.duration - 1.0) if lo >= room else None

    def _busy_end(self) -> float:
        """When the horizontal motion is over [s]."""
        return -math.inf

    def _check_flight(self, busy: tuple[float, float] | None) -> None:
        """The horizontal motion `busy` (start, end) [s] must lie between climb and descent."""
        t0, t1 = self.takeoff
        if not 0.0 <= t0 < t1:
            raise ConfigError(f"reference.takeoff: need 0 <= start < end, got {self.takeoff}")
        if self.smooth <= 0 or 2 * self.smooth > t1 - t0:
            raise ConfigError(f"reference.smooth: must be > 0 and at most half the climb, got "
                         f"{self.smooth}")
        land = self.landing_times()
        if land is not None and not t1 + 2 * self.smooth <= land[0] < land[1]:
            raise ConfigError(f"reference.landing: must start after the climb and end after it "
                         f"starts, got {land}")
        if busy is not None:
            lo, hi = busy
            if lo < t1 + self.smooth:
                raise ConfigError(f"reference: the horizontal motion starts at {lo:g} s, before "
                             f"the climb is over ({t1 + self.smooth:g} s)")
            if hi > self.duration:
                raise ConfigError(f"reference: the horizontal motion lasts until {hi:g} s, after "
                             f"the flight ends ({self.duration:g} s); shorten it or lengthen "
                             "sim.duration")
            end = land[0] - self.smooth if land is not None else math.inf
            if hi > end:
                raise ConfigError(f"reference: the horizontal motion lasts until {hi:g} s, after "
                             f"the landing starts ({end:g} s); shorten it or lengthen "
                             "sim.duration")

    def _z_waypoints(self, z_points=()) -> list[tuple[float, float]]:
        z = [(self.takeoff[0], 0.0), (self.takeoff[1], self.altitude), *z_points]
        land = self.landing_times()
        if land is not None:
            z += [(land[0], z[-1][1]), (land[1], 0.0)]
        return z

    def _z(self, t):
        T, A = waypoint_ramps([self._z_waypoints()])
        return [d[..., 0] for d in ramp_sum(t, T, A, self.smooth)]

    def as_dict(self) -> dict[str, Any]:
        """The trajectory's settings (study keys; altitude and duration come from sim)."""
        out: dict[str, Any] = {"kind": self.kind}
        for f in dataclasses.fields(self):
            if f.name in ("altitude", "duration") or f.name.startswith("_"):
                continue
            v = getattr(self, f.name)
            if f.name == "landing" and v is None:
                continue
            out[f.name] = [list(x) if isinstance(x, tuple) else x for x in v] \
                if isinstance(v, tuple) else v
        return out


@dataclasses.dataclass(frozen=True)
class _Periodic(_Flight):
    """A closed curve flown `laps` times from the origin, speeding up and slowing down smoothly.

    Attributes:
        period: time of one lap at full speed [s].
        laps: laps flown (the phase advances by 2 pi laps).
        start: when the phase rate reaches half its full value [s] (the vehicle leaves the
            origin around it, within +-ramp).
        ramp: half-width of the phase-rate ramps [s] (the same smoothstep as the corners).
    """

    period: float = 25.0
    laps: float = 2.0
    start: float = 15.0
    ramp: float = 2.0

    def __post_init__(self):
        if not self.period > 0 or not self.laps > 0 or not self.ramp > 0:
            raise ConfigError(f"reference: period, laps and ramp must be > 0, got {self.period}, "
                         f"{self.laps}, {self.ramp}")
        self._check_flight((self.start - self.ramp, self.end + self.ramp))

    @property
    def end(self) -> float:
        return self.start + self.laps * self.period

    def _busy_end(self) -> float:
        return self.end + self.ramp

    def phase(self, t):
        w = 2.0 * math.pi / self.period
        return w * (smooth_ramp(t - self.start, self.ramp)[0]
                    - smooth_ramp(t - self.end, self.ramp)[0])

    def evaluate(self, t) -> Ref:
        dtype = jnp.result_type(t, jnp.float32)
        t = jnp.asarray(t, dtype)
        xy = _derivatives(lambda s: self.curve(self.phase(s)), t)
        z = self._z(t)
        parts = [jnp.stack([a[0], a[1], b], axis=-1) for a, b in zip(xy, z, strict=True)]
        return Ref(*parts, jnp.zeros(t.shape, dtype))


@dataclasses.dataclass(frozen=True)
class Circle(_Periodic):
    """A circle of `radius` through the origin, centred at (0, radius), counter-clockwise.

    ``x = r sin(phi)``, ``y = r (1 - cos(phi))`` (see `_Periodic` for the phase).
    """

    radius: float = 0.75
    kind = "circle"

    def __post_init__(self):
        if not self.radius > 0:
            raise ConfigError(f"reference.radius: must be > 0, got {self.radius}")
        super().__post_init__()

    def curve(self, phi):
        return self.radius * jnp.sin(phi), self.radius * (1.0 - jnp.cos(phi))


@dataclasses.dataclass(frozen=True)
class FigureEight(_Periodic):
    """The lemniscate of Gerono through the origin: ``x = a sin(phi)``,
    ``y = (a / 2) sin(2 phi)``: two lobes of half-width `size` along x, crossing at the origin.
    """

    size: float = 0.75
    kind = "figure8"

    def __post_init__(self):
        if not self.size > 0:
            raise ConfigError(f"reference.size: must be > 0, got {self.size}")
        super().__post_init__()

    def curve(self, phi):
        return self.size * jnp.sin(phi), 0.5 * self.size * jnp.sin(2.0 * phi)


@dataclasses.dataclass(frozen=True)
class Waypoints(_Flight):
    """Timed waypoints: straight legs at constant speed, corners smoothed as the square's.

    After the climb the vehicle hovers at the origin, then reaches ``(x_i, y_i, z_i)`` at
    ``t_i`` along piecewise-linear legs, holds the last point and lands below it. Every
    corner is smoothed over +-`smooth` s with exact derivatives (module docstring): outside
    those windows the path is exactly the straight legs (consecutive times must be at least
    2 `smooth` apart), and at a waypoint's time it passes inside the corner, by
    ``2 smooth * 35/512`` times the change of velocity there (the smoothstep's integral at
    its midpoint), as the square's corners do.

    Attributes:
        points: ``(t, x, y, z)`` per waypoint [s, m]; z NaN: the flight altitude.
    """

    points: tuple[tuple[float, float, float, float], ...] = ()
    kind = "waypoints"

    def __post_init__(self):
        if not self.points:
            raise ConfigError("reference.points: at least one (t, x, y[, z]) waypoint")
        ts = [p[0] for p in self.points]
        prev = self.takeoff[1]
        for i, t in enumerate(ts):
            if t < prev + 2 * self.smooth:
                what = "the end of the climb" if i == 0 else f"point {i - 1} ({prev:g} s)"
                raise ConfigError(f"reference.points[{i}]: t = {t:g} s must be at least "
                             f"2 smooth = {2 * self.smooth:g} s after {what}")
            prev = t
        for i, p in enumerate(self.points):
            if len(p) != 4 or not all(math.isfinite(v) for v in p[:3]):
                raise ConfigError(f"reference.points[{i}]: expected finite (t, x, y[, z]), got {p}")
            if not math.isnan(p[3]) and not p[3] > 0:
                raise ConfigError(f"reference.points[{i}]: z must be > 0, got {p[3]}")
        self._check_flight((ts[0], ts[-1] + self.smooth))

    def _busy_end(self) -> float:
        return max(p[0] for p in self.points) + self.smooth if self.points else -math.inf

    def axes(self):
        t1 = self.takeoff[1]
        x = [(t1, 0.0)] + [(p[0], p[1]) for p in self.points]
        y = [(t1, 0.0)] + [(p[0], p[2]) for p in self.points]
        zp = [(p[0], self.altitude if math.isnan(p[3]) else p[3]) for p in self.points]
        return x, y, self._z_waypoints(zp)

    def evaluate(self, t) -> Ref:
        T, A = waypoint_ramps(self.axes())
        derivs = ramp_sum(t, T, A, self.smooth)
        return Ref(*derivs, jnp.zeros(jnp.shape(t), derivs[0].dtype))

    def as_dict(self) -> dict[str, Any]:
        out = super().as_dict()
        out["points"] = [list(p[:3]) if math.isnan(p[3]) else list(p) for p in self.points]
        return out


CSV_COLUMNS = ("t", "x", "y", "z", "psi")
SPLINE_DEGREE = 5  # quintic: C^4, the derivative order FLC needs


@dataclasses.dataclass(frozen=True)
class CsvTrajectory:
    """A path sampled in a CSV file (columns t, x, y, z and optionally psi; header row).

    A quintic spline per column through the samples (``smoothing`` 0) or near them
    (FITPACK's smoothing condition ``sum (y_i - s(t_i))^2 <= smoothing``), C^4 with exact
    derivatives; before the first and after the last sample the end values are held with
    zero derivatives, so the file should start and end at rest (e.g. on the ground, the
    take-off and landing included in it). Built by `from_csv`.

    Attributes:
        file: the CSV file.
        smoothing: FITPACK's smoothing factor s (0: interpolate) [m^2].
        duration: flight duration [s].
        altitude: unused (the file gives z); kept so every trajectory has one.
        breaks: spline breakpoints [s].
        coefs: per column (x, y, z, psi) and derivative order 0..4, the piecewise
            polynomial coefficients (highest power first, one row per power).
        sha256: content hash of the file (what results depend on).
    """

    file: str
    smoothing: float = 0.0
    duration: float = 84.0
    altitude: float = 0.4
    breaks: tuple[float, ...] = ()
    coefs: tuple = ()
    sha256: str = ""
    kind = "csv"
    windows = ()

    @classmethod
    def from_csv(cls, file, smoothing: float = 0.0, duration: float = 84.0,
                 altitude: float = 0.4) -> CsvTrajectory:
        """Read and fit `file`; a bad file is a `ConfigError` naming it, the line and why."""
        import hashlib
        from pathlib import Path

        path = Path(file)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read: {exc}") from None
        data = _read_csv_columns(text, str(path))
        if smoothing < 0:
            raise ConfigError(f"reference.smoothing: must be >= 0, got {smoothing}")
        from scipy.interpolate import PPoly, splrep

        t = data[:, 0]
        coefs = []
        breaks = None
        for j in range(1, data.shape[1]):
            tck = splrep(t, data[:, j], k=SPLINE_DEGREE, s=smoothing)
            pp = PPoly.from_spline(tck)
            # Keep only the pieces inside the samples' span (FITPACK pads the knot vector).
            keep = (pp.x[:-1] >= t[0]) & (pp.x[1:] <= t[-1]) & (np.diff(pp.x) > 0)
            x = np.concatenate([pp.x[:-1][keep], [t[-1]]])
            per = []
            for m in range(5):
                c = pp.derivative(m).c[:, keep] if m else pp.c[:, keep]
                per.append(tuple(tuple(float(v) for v in row) for row in c))
            coefs.append(tuple(per))
            breaks = tuple(float(v) for v in x)
        if data.shape[1] == 4:  # no psi column: zero yaw
            zero = tuple((tuple(0.0 for _ in breaks[:-1]),) for _ in range(5))
            coefs.append(zero)
        return cls(file=str(path), smoothing=float(smoothing), duration=float(duration),
                   altitude=float(altitude), breaks=breaks, coefs=tuple(coefs),
                   sha256=hashlib.sha256(text.encode()).hexdigest())

    def evaluate(self, t) -> Ref:
        dtype = jnp.result_type(t, jnp.float32)
        t = jnp.asarray(t, dtype)
        x = np.asarray(self.breaks)
        tc = jnp.clip(t, x[0], x[-1])
        inside = ((t >= x[0]) & (t <= x[-1])).astype(dtype)
        i = jnp.clip(jnp.searchsorted(jnp.asarray(x[:-1], dtype), tc, side="right") - 1, 0,
                     len(x) - 2)
        s = tc - jnp.asarray(x[:-1], dtype)[i]
        out = []
        for m in range(5):
            cols = []
            for col in self.coefs:
                c = jnp.asarray(np.asarray(col[m]), dtype)  # (powers, pieces)
                v = jnp.zeros_like(s)
                for row in c:  # Horner, highest power first
                    v = v * s + row[i]
                cols.append(v if m == 0 else v * inside)
            out.append(cols)
        pos = [jnp.stack(cols[:3], axis=-1) for cols in out]
        return Ref(*pos, out[0][3])

    def as_dict(self) -> dict[str, Any]:
        return {"kind": "csv", "file": self.file, "smoothing": self.smoothing,
                "sha256": self.sha256}


def _read_csv_columns(text: str, where: str) -> np.ndarray:
    """(n, 4 or 5) float array of t, x, y, z[, psi] from CSV text; errors name the line."""
    import csv
    import io

    rows = [r for r in csv.reader(io.StringIO(text))]
    lines = [(i + 1, r) for i, r in enumerate(rows) if r and any(c.strip() for c in r)
             and not r[0].lstrip().startswith("#")]
    if not lines:
        raise ConfigError(f"{where}: empty; expected a header row t,x,y,z[,psi] and samples")
    head_line, head = lines[0]
    head = [h.strip().lower() for h in head]
    need = [c for c in CSV_COLUMNS[:4] if c not in head]
    if need:
        raise ConfigError(f"{where}: line {head_line}: header lacks column(s) {', '.join(need)} "
                     f"(expected t, x, y, z and optionally psi; got {', '.join(head)})")
    cols = [c for c in CSV_COLUMNS if c in head]
    idx = [head.index(c) for c in cols]
    data = []
    for ln, r in lines[1:]:
        if len(r) < len(head):
            raise ConfigError(f"{where}: line {ln}: {len(r)} fields, the header has {len(head)}")
        vals = []
        for c, k in zip(cols, idx, strict=True):
            try:
                v = float(r[k])
            except ValueError:
                raise ConfigError(f"{where}: line {ln}: column {c}: not a number: "
                                  f"{r[k]!r}") from None
            if not math.isfinite(v):
                raise ConfigError(f"{where}: line {ln}: column {c}: must be finite, got "
                                  f"{r[k]!r}")
            vals.append(v)
        data.append(vals)
    if len(data) < SPLINE_DEGREE + 1:
        raise ConfigError(f"{where}: {len(data)} samples; a quintic spline needs at least "
                     f"{SPLINE_DEGREE + 1}")
    arr = np.asarray(data, np.float64)
    dt = np.diff(arr[:, 0])
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        raise ConfigError(f"{where}: line {lines[k + 2][0]}: t = {arr[k + 1, 0]:g} does not "
                     f"increase (previous {arr[k, 0]:g})")
    return arr


TRAJECTORIES: dict[str, type] = {
    "square": Square, "circle": Circle, "figure8": FigureEight, "waypoints": Waypoints,
    "csv": CsvTrajectory,
}
"""Reference kinds by the name a study's ``reference.kind`` uses."""
