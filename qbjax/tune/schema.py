"""The tuning file's schema (pydantic, on `qbjax.study.base`): types, bounds and defaults.

Every default is stated once: those of the optimiser, the objective and the baseline are the
runtime classes' own (`Schedule`, `Objective`, `Baseline`), read here. Rules that need the
study (the duration against its control period, the seeds against its seed) or the
controller (the names of its gains) are checked when the config is resolved
(`qbjax.tune.config.parse_tune_config`), with the same ``<file>: <field>: <reason>``
messages.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator

from qbjax.core.controllers import get_controller
from qbjax.errors import ConfigError
from qbjax.study.base import Bool, Finite, Invalid, Schema, String, StudyRef, count, finite, integer
from qbjax.tune.baseline import Baseline
from qbjax.tune.gradient import Schedule
from qbjax.tune.objective import Objective
from qbjax.tune.space import DEFAULT_RATIO

SCHEDULE = Schedule()
OBJECTIVE = Objective()
BASELINE = Baseline()
DEFAULT_BATCH = 16
"""Training scenarios per step."""
DEFAULT_VAL_ROLLOUTS = 32
"""Held-out validation flights."""
MAX_FLIGHTS = 10_000_000
"""A count of flights beyond this is a typing error, not a plan (``1e30``)."""


Seed = count(2**31 - 1, "as a seed", ge=0)
Steps = count(MAX_FLIGHTS, "steps", ge=1)
Positive = finite(gt=0)
NonNegative = finite(ge=0)
Flights = count(MAX_FLIGHTS, "flights", ge=1)


def registered_controller(name: str) -> str:
    try:
        get_controller(name)
    except ConfigError as exc:
        raise Invalid(str(exc)) from None
    return name


class ObjectiveSection(Schema):
    """``tune.objective``: the weights of the cost (`qbjax.tune.Objective`)."""

    effort_weight: NonNegative = OBJECTIVE.effort_weight
    envelope: Positive = OBJECTIVE.envelope
    envelope_scale: Positive = OBJECTIVE.envelope_scale
    envelope_weight: NonNegative = OBJECTIVE.envelope_weight
    crash_weight: NonNegative = OBJECTIVE.crash_weight
    rate_weight: NonNegative = OBJECTIVE.rate_weight
    aggregate: Literal["mean", "cvar"] = OBJECTIVE.aggregate
    alpha: finite(gt=0, le=1) = OBJECTIVE.alpha


class FieldBounds(Schema):
    """``tune.bounds.fields.<gain>``: a bound ratio, absolute bounds, or held fixed."""

    ratio: finite(gt=1) | None = None
    lo: Finite | list[Finite] | None = None
    hi: Finite | list[Finite] | None = None
    fixed: Bool = False


class BoundsSection(Schema):
    """``tune.bounds``: ``[d / ratio, d * ratio]`` around every default d, per gain
    overrides (checked against the controller's gains when the config is resolved)."""

    ratio: finite(gt=1) = DEFAULT_RATIO
    fields: dict[str, FieldBounds] = Field(default_factory=dict)


class ValidationSection(Schema):
    """``tune.validation``: the held-out batch every `every` steps (true laws, full flight)."""

    rollouts: Flights = DEFAULT_VAL_ROLLOUTS
    every: integer(ge=1) = SCHEDULE.val_every
    seed: Seed | None = None  # default: the study's seed + 2


class TestSection(Schema):
    """``tune.test``: the held-out test set (default: the study's rollouts)."""

    rollouts: Flights | None = None


class BaselineSection(Schema):
    """``tune.baseline``: the gradient-free search (`qbjax.tune.Baseline`); its budget and
    validation points default to the gradient tuner's (set when the config is resolved)."""

    method: String = BASELINE.method
    batch: integer(ge=1) = BASELINE.batch
    popsize: integer(ge=0) = BASELINE.popsize
    sigma0: Positive = BASELINE.sigma0
    seed: Seed | None = None  # default: the study's seed + 3
    every: integer(ge=1) | None = None  # default: validation.every * batch
    rollouts: Flights | None = None  # default: steps * batch

    @field_validator("method")
    @classmethod
    def _method(cls, v: str) -> str:
        if v not in ("cmaes", "random"):
            raise Invalid(f"must be cmaes or random, got {v!r}")
        return v

    @field_validator("popsize")
    @classmethod
    def _popsize(cls, v: int) -> int:
        if v and v < 3:
            raise Invalid(f"0 (pycma's default) or >= 3, got {v}")
        return v


class TuneSection(Schema):
    """``tune``: what is tuned and how (the module docstring of `qbjax.tune.config`)."""

    controller: String
    duration: Positive | None = None  # default: the study's
    steps: Steps = SCHEDULE.steps
    batch: Flights = DEFAULT_BATCH
    seed: Seed | None = None  # default: the study's seed + 1
    lr: Positive = SCHEDULE.lr
    warmup: integer(ge=0) = SCHEDULE.warmup
    final_lr: finite(gt=0, le=1) = SCHEDULE.final_lr
    clip: Positive = SCHEDULE.clip
    explode: NonNegative = SCHEDULE.explode
    explode_window: integer(ge=1) = SCHEDULE.explode_window
    rollback: NonNegative = SCHEDULE.rollback
    smooth: list[tuple[finite(ge=0, le=1), NonNegative]] = Field(
        default_factory=lambda: [tuple(p) for p in SCHEDULE.smooth], min_length=1)
    start: String = "default"
    objective: ObjectiveSection = Field(default_factory=ObjectiveSection)
    bounds: BoundsSection = Field(default_factory=BoundsSection)
    validation: ValidationSection = Field(default_factory=ValidationSection)
    test: TestSection = Field(default_factory=TestSection)
    baseline: BaselineSection = Field(default_factory=BaselineSection)
    checkpoint_every: integer(ge=0) = SCHEDULE.checkpoint_every
    output: String | None = None  # default: results/tuning/<controller>
    gains: String | None = None  # default: gains/<controller>.yaml
    remat: Bool = False
    uncertainty: dict[str, Any] | None = None  # the study's format (checked with it)

    @field_validator("controller")
    @classmethod
    def _controller(cls, v: str) -> str:
        return registered_controller(v)


class TuneFile(Schema):
    """A tuning file: a study (a file name or inline) and the ``tune`` section."""

    study: StudyRef
    tune: TuneSection
