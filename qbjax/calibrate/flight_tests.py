"""The thesis' flight tests as data: Tables 4-1..4-3 and 5-1..5-3, and which windows count.

The tables (thesis §4.5 and §5.3) give, for the real Qball-X4, the mean and the variance of
x, y and z over the windows 5-15, 15-30, 30-45, 45-60, 60-75 s and the whole record, per
controller: FLC, SMC and BSC on the Chapter 4 square (z* = 0.4 m), PFTC and AFTC on the
Chapter 5 square with a 15 % loss of rotor 4 at 20 s (z* = 0.5 m), each beside the
reference's means ("Ref" rows, controller ``ref`` here). They are measured flights, not
simulations, and the only data the thesis gives on how rough its real world was.

`qbjax/data/flight_tests.csv` holds them in long form, one entry a row::

    table,altitude,controller,axis,window,stat,value,usable,reason
    4-1,0.4,smc,x,5-15,variance,0.000131,true,""

``value`` is the number as printed (as text, so nothing is lost in a round trip). Entries
that cannot be what was measured carry ``usable = false`` and the reason, and are left out
of every fit and score:

- Table 4-1, FLC, x, 5-15 s: a negative variance (-0.000295 m^2).
- Table 4-2 and 5-2, every controller, y, 60-75 s: the mean repeats the 45-60 s mean
  (e.g. SMC 0.7566 in both), while the reference is 0 in 60-75 s and the window's variance
  (0.0009 m^2 for SMC) is that of a vehicle near y = 0: the cell was copied from its
  neighbour. The variances of that window are kept.

The Ref rows agree with the reconstructed square (`qbjax.core.reference.reference_window_stats`)
to the printed digits in every window; the "overall" means (-0.5375 in Chapter 4, -0.5484 in
Chapter 5) depend on the record length, which the thesis does not state.

Constant-reference windows (`window_class`). The flight's scatter in a window is the sum of
what the disturbances do and of the deterministic tracking transient the (unknown) flight
gains produce where the reference moves. Only the first is a property of the world, so the
calibration and its scores use a window of an axis only where that axis' reference is held:

- ``ramp``: the axis moves along a leg in the window (x 30-45, 60-75; y 15-30, 45-60).
- ``after_corner``: the axis' reference is constant in the window but the window starts
  within `SETTLE` of the end of that axis' own movement (a leg's stop corner: x 45-60,
  y 30-45, y 60-75), so it holds the controller's settling after the stop. In the flights
  these windows' variances are 1.4-4.6 times the hover's (SMC y 60-75: 0.000897 against
  0.000193), the signature of a transient, not of a rougher world.
- ``takeoff``: z in 5-15 s, right after the climb (which the reconstructed reference ends
  at 4.5 s, smoothed until 5 s). Every flight's own z row shows the climb still in progress
  there: means 4-10 cm below z* and variances of 0.016-0.042 m^2 (13-21 cm), against
  0.00002-0.0004 m^2 in the later z windows.
- ``constant``: the reference of the axis is constant over the window apart from the
  +-0.5 s smoothing of a corner of *another* axis at its ends, or of its own corner at the
  window's end (where the reference has moved by under 7 mm at the boundary): x 5-15,
  15-30; y 5-15; z 15-30, 30-45, 45-60, 60-75. Only these count as constant-reference.
- ``fault``: in the Chapter 5 tables, the window that holds the rotor fault's onset
  (15-30 s; the 15 % loss of rotor 4 at 20 s): it holds the recovery transient (the
  flights' z scatter there is 13-14 mm against 7-10 mm in the later windows).
- ``overall``: the whole record (take-off and landing included).
"""

from __future__ import annotations

import csv
import dataclasses
from importlib import resources
from pathlib import Path

import numpy as np

from qbjax.core.reference import WINDOW_NAMES, WINDOWS, Square

AXES = ("x", "y", "z")
TABLES = {"4-1": "x", "4-2": "y", "4-3": "z", "5-1": "x", "5-2": "y", "5-3": "z"}
CHAPTER4 = ("flc", "smc", "bsc")
CHAPTER5 = ("pftc", "aftc")
COLUMNS = ("table", "altitude", "controller", "axis", "window", "stat", "value", "usable",
           "reason")
FAULT_ONSET: dict[str, float] = {"5-1": 20.0, "5-2": 20.0, "5-3": 20.0}
"""Onset of the rotor fault in the flights of each table [s] (thesis §5.2: 15 % loss of
rotor 4 at 20 s)."""
SETTLE = 1.0
"""s: a window starting within this long after the end of its axis' movement is
``after_corner`` (the corner's smoothing is +-0.5 s; the rest is the controller's
settling)."""


@dataclasses.dataclass(frozen=True)
class FlightTests:
    """The tables in long form: one entry per index (NumPy arrays, all of one length).

    Attributes:
        table: "4-1" .. "5-3".
        altitude: z* of the flight [m] (0.4 in Chapter 4, 0.5 in Chapter 5).
        controller: "ref", "flc", "smc", "bsc", "pftc" or "aftc".
        axis: "x", "y" or "z".
        window: one of `qbjax.core.reference.WINDOW_NAMES`.
        stat: "mean" [m] or "variance" [m^2].
        value: the tabulated number.
        usable: False for entries that cannot be what was measured (see `reason`).
        reason: why an entry is not usable ("" if it is).
    """

    table: np.ndarray
    altitude: np.ndarray
    controller: np.ndarray
    axis: np.ndarray
    window: np.ndarray
    stat: np.ndarray
    value: np.ndarray
    usable: np.ndarray
    reason: np.ndarray

    def __len__(self) -> int:
        return len(self.value)

    def mask(self, **eq) -> np.ndarray:
        """Boolean mask of the entries whose fields equal the given values (or lie in a
        given tuple/list of values)."""
        m = np.ones(len(self), bool)
        for k, v in eq.items():
            col = getattr(self, k)
            m &= np.isin(col, list(v)) if isinstance(v, tuple | list) else (col == v)
        return m

    def get(self, controller: str, axis: str, window: str, stat: str,
            usable_only: bool = True, table: str | None = None) -> float:
        """One entry; NaN if it is flagged (and `usable_only`).

        The reference rows (``controller="ref"``) exist in both chapters: name the `table`.
        """
        eq = {"controller": controller, "axis": axis, "window": window, "stat": stat}
        if table is not None:
            eq["table"] = table
        m = self.mask(**eq)
        if m.sum() != 1:
            raise KeyError(f"no single entry for {controller} {axis} {window} {stat}")
        i = int(np.flatnonzero(m)[0])
        if usable_only and not self.usable[i]:
            return float("nan")
        return float(self.value[i])

    def scatter(self, controller: str, axis: str, window: str) -> float:
        """sqrt of the tabulated variance [m] (NaN if flagged)."""
        v = self.get(controller, axis, window, "variance")
        return float(np.sqrt(v)) if np.isfinite(v) else float("nan")

    def offset(self, controller: str, axis: str, window: str) -> float:
        """The flight's mean minus the reference's mean [m] (NaN if either is flagged)."""
        m = self.mask(controller=controller, axis=axis, window=window, stat="mean")
        table = self.table[m][0] if m.any() else None
        return (self.get(controller, axis, window, "mean")
                - self.get("ref", axis, window, "mean", table=table))

    def to_frame(self):
        """The entries as a pandas DataFrame (host side)."""
        import pandas as pd

        return pd.DataFrame({c: getattr(self, c) for c in COLUMNS})


def data_path() -> Path:
    """The shipped CSV file."""
    return Path(str(resources.files("qbjax") / "data" / "flight_tests.csv"))


def _bool(text: str, where: str) -> bool:
    t = text.strip().lower()
    if t not in ("true", "false"):
        raise ValueError(f"{where}: usable must be true or false, got {text!r}")
    return t == "true"


def load_flight_tests(path: str | Path | None = None) -> FlightTests:
    """Read the flight-test tables (the shipped file unless `path` is given).

    Raises:
        ValueError: a malformed file (missing column, unknown window/axis/stat, a
            flagged entry without a reason, a negative variance left usable, a repeated
            entry), naming the line.
    """
    path = Path(path) if path is not None else data_path()
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != COLUMNS:
            raise ValueError(f"{path}: columns must be {','.join(COLUMNS)}, "
                             f"got {reader.fieldnames}")
        rows = list(reader)
    cols: dict[str, list] = {c: [] for c in COLUMNS}
    seen = set()
    for ln, r in enumerate(rows, start=2):
        where = f"{path}:{ln}"
        if r["table"] not in TABLES or r["axis"] != TABLES[r["table"]]:
            raise ValueError(f"{where}: table {r['table']!r} with axis {r['axis']!r}")
        if r["window"] not in WINDOW_NAMES:
            raise ValueError(f"{where}: unknown window {r['window']!r}")
        if r["stat"] not in ("mean", "variance"):
            raise ValueError(f"{where}: stat must be mean or variance, got {r['stat']!r}")
        value = float(r["value"])
        usable = _bool(r["usable"], where)
        if not usable and not r["reason"].strip():
            raise ValueError(f"{where}: a flagged entry needs its reason")
        if usable and r["stat"] == "variance" and value < 0:
            raise ValueError(f"{where}: a negative variance cannot be usable")
        key = (r["table"], r["controller"], r["window"], r["stat"])
        if key in seen:
            raise ValueError(f"{where}: repeated entry {key}")
        seen.add(key)
        for c in COLUMNS:
            cols[c].append(r[c])
        cols["value"][-1] = value
        cols["usable"][-1] = usable
        cols["altitude"][-1] = float(r["altitude"])
    arr = {c: np.asarray(v, dtype=object if c not in ("value", "altitude", "usable") else None)
           for c, v in cols.items()}
    arr["value"] = arr["value"].astype(np.float64)
    arr["altitude"] = arr["altitude"].astype(np.float64)
    arr["usable"] = arr["usable"].astype(bool)
    return FlightTests(**arr)


# --- Which windows count ------------------------------------------------------------------


def window_class(axis: str, window: str, square: Square | None = None,
                 fault_onset: float | None = None) -> str:
    """"constant", "after_corner", "takeoff", "ramp", "fault" or "overall" (module
    docstring).

    Derived from the square's waypoints: an axis' window is a ``ramp`` if the axis' slope is
    non-zero anywhere strictly inside ``[start + h, end - h]`` (h the corner smoothing);
    otherwise ``after_corner`` (``takeoff`` for z) if that axis' last movement ended less
    than `SETTLE` before the window's start, else ``fault`` if `fault_onset` [s] lies in the
    window, else ``constant``.
    """
    square = Square() if square is None else square
    if window == "overall":
        return "overall"
    a, b = WINDOWS[WINDOW_NAMES.index(window)]
    wp = square.waypoints()[AXES.index(axis)]
    h = square.smooth
    moving = []  # (start, end) of each segment with a non-zero slope
    for (t0, v0), (t1, v1) in zip(wp[:-1], wp[1:], strict=True):
        if v1 != v0:
            moving.append((t0, t1))
    if any(t0 < b - h and t1 > a + h for t0, t1 in moving):
        return "ramp"
    ended = [t1 for _, t1 in moving if t1 <= a + h]
    if ended and a - max(ended) < SETTLE:
        return "takeoff" if axis == "z" and max(ended) == wp[1][0] else "after_corner"
    if fault_onset is not None and a <= fault_onset < b:
        return "fault"
    return "constant"


def constant_windows(axis: str, square: Square | None = None,
                     fault_onset: float | None = None) -> tuple[str, ...]:
    """The constant-reference windows of `axis` (those `window_class` calls "constant")."""
    return tuple(w for w in WINDOW_NAMES
                 if window_class(axis, w, square, fault_onset) == "constant")
