"""The ``reference:`` section of a study: the trajectory the rollouts fly.

A kind's name (``reference: circle``, its defaults) or ``{kind: ..., ...}``, validated as a
discriminated union on ``kind`` and built into a `qbjax.core.reference` trajectory (which
checks its timing against the flight); altitude and duration come from ``sim``. The thesis
square is the default (None).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Discriminator, Field, Tag

from qbjax.errors import ConfigError
from qbjax.study.base import Finite, Invalid, Schema, String, Where, finite, validate

_Times = tuple[finite(ge=0), finite(ge=0)]


class _Ref(Schema):
    takeoff: _Times | None = None
    landing: _Times | None = None
    smooth: finite(gt=0) | None = None


class SquareRef(Schema):
    """The thesis square (the default)."""

    kind: Literal["square"]


class _PeriodicRef(_Ref):
    period: finite(gt=0) | None = None
    laps: finite(gt=0) | None = None
    start: finite(gt=0) | None = None
    ramp: finite(gt=0) | None = None


class CircleRef(_PeriodicRef):
    """A circle of `radius` [m], `laps` laps of `period` [s] from `start` [s]."""

    kind: Literal["circle"]
    radius: finite(gt=0) | None = None


class Figure8Ref(_PeriodicRef):
    """A figure eight of `size` [m]."""

    kind: Literal["figure8"]
    size: finite(gt=0) | None = None


def _point(v: Any) -> Any:
    if not isinstance(v, list) or len(v) not in (3, 4):
        raise Invalid(f"expected [t, x, y] or [t, x, y, z], got {v!r}")
    return v


class WaypointsRef(_Ref):
    """Waypoints ``[t, x, y(, z)]`` joined by smooth steps."""

    kind: Literal["waypoints"]
    points: Annotated[list[Annotated[list[Finite], BeforeValidator(_point)]],
                      Field(min_length=1)]


class CsvRef(Schema):
    """A trajectory from a CSV file (t, x, y, z[, psi]), relative to the study file."""

    kind: Literal["csv"]
    file: String
    smoothing: finite(ge=0) | None = None
    sha256: String | None = None


def _reference_tag(v: Any) -> str | None:
    if isinstance(v, dict):
        return f"kind:{v['kind']}" if "kind" in v else "kind:missing"
    if isinstance(v, Schema):
        return f"kind:{v.kind}"
    return None  # neither a kind's name nor a mapping


def _bare_kind(v: Any) -> Any:
    return {"kind": v} if isinstance(v, str) else v


_ReferenceMapping = Annotated[
    Annotated[SquareRef, Tag("kind:square")] | Annotated[CircleRef, Tag("kind:circle")]
    | Annotated[Figure8Ref, Tag("kind:figure8")]
    | Annotated[WaypointsRef, Tag("kind:waypoints")] | Annotated[CsvRef, Tag("kind:csv")],
    Discriminator(_reference_tag),
]
ReferenceInput = Annotated[
    _ReferenceMapping,
    BeforeValidator(_bare_kind, json_schema_input_type=Literal[
        "square", "circle", "figure8", "waypoints", "csv"] | _ReferenceMapping),
]
"""A ``reference:`` section: a kind's name (its defaults) or ``{kind: ..., ...}``."""


def parse_reference(raw, where: Where, base: Path, sim):
    """The ``reference:`` section as a `qbjax.core.reference` trajectory (None: the square).

    Args:
        raw: the section as written (a kind's name, or a mapping), or validated.
        where: where it sits (``reference`` in a study, ``--reference`` on the CLI).
        base: the folder a CSV file is relative to.
        sim: the flight's altitude and duration (a `qbjax.study.Sim`).
    """
    from qbjax.core import trajectories as refmod

    if raw is None:
        return None
    if not isinstance(raw, Schema):
        raw = validate(ReferenceInput, raw, file=where.file,
                       prefix=[p for p in where.field.split(".") if p])
    kind = raw.kind
    if kind == "square":
        return None
    kw: dict[str, Any] = {k: v for k, v in raw.given().items() if k != "kind" and v is not None}
    if "points" in kw:
        kw["points"] = tuple(tuple(p) if len(p) == 4 else (*p, math.nan) for p in kw["points"])
    try:
        if kind == "csv":
            path = base / kw["file"]
            try:
                traj = refmod.CsvTrajectory.from_csv(path, kw.get("smoothing", 0.0),
                                                     duration=sim.duration,
                                                     altitude=sim.altitude)
            except ConfigError as exc:
                raise where["file"].error(str(exc)) from None
            if "sha256" in kw and kw["sha256"] != traj.sha256:
                raise where["sha256"].error(f"{path} changed since this config was resolved "
                                            f"(content hash {traj.sha256[:12]}..., expected "
                                            f"{kw['sha256'][:12]}...)")
            return traj
        return refmod.TRAJECTORIES[kind](altitude=sim.altitude, duration=sim.duration, **kw)
    except ConfigError as exc:
        msg = str(exc)
        if msg.startswith("reference") and where.field != "reference":
            msg = where.field + msg[len("reference"):]  # e.g. --reference on the CLI
        if where.file and not msg.startswith(str(where.file)):
            msg = f"{where.file}: {msg}"
        raise ConfigError(msg) from None
