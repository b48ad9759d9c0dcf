"""The calibration file's schema (pydantic, on `qbjax.study.base`): types, bounds and defaults.

The optimiser's and the loss weights' defaults are the runtime classes' own (`Schedule`,
`Weights`), read here. Rules that need the study (its duration and seed) or the registry of
calibratable keys are checked when the config is resolved
(`qbjax.calibrate.config.parse_calib_config`), with the same ``<file>: <field>: <reason>``
messages.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from qbjax.calibrate.fit import Problem, Schedule
from qbjax.calibrate.loss import Weights
from qbjax.study.base import Invalid, Schema, String, StudyRef, finite, integer
from qbjax.tune.schema import Flights, Seed, Steps, registered_controller

SCHEDULE = Schedule()
WEIGHTS = Weights()
DEFAULT_BATCH = Problem.batch
"""Rollouts per step."""
DEFAULT_TABLES = ("4-1", "4-2", "4-3")
TAU_KEYS = ("disturbance.turb_force_tau", "disturbance.turb_torque_tau",
            "disturbance.rotor_noise_tau")
TAU_BOUNDS = (0.01, 10.0)
"""s: a correlation time's bounds must lie within these."""

Positive = finite(gt=0)
NonNegative = finite(ge=0)


class PriorSection(Schema):
    """A weak log-normal prior: its median and its standard deviation in log."""

    median: Positive
    log_sd: Positive = 1.0


class ParamSection(Schema):
    """``calibrate.params.<name>``: the study keys it sets, how, its bounds and prior."""

    keys: list[String] = Field(min_length=1)
    kind: Literal["value", "std"] = "value"
    init: Positive
    lo: Positive
    hi: Positive
    prior: PriorSection | None = None
    unit: String = ""

    @field_validator("keys", mode="before")
    @classmethod
    def _one_key(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [v]
        if not isinstance(v, list) or not v:
            raise Invalid("expected a study key or a non-empty list of them")
        return v

    @model_validator(mode="after")
    def _bounds(self):
        if not self.lo < self.init < self.hi:
            raise Invalid(f"need lo < init < hi, got lo={self.lo}, init={self.init}, "
                          f"hi={self.hi}")
        if any(k in TAU_KEYS for k in self.keys):
            if self.kind != "value":
                raise Invalid("a correlation time is a value, not a std", "kind")
            if self.lo < TAU_BOUNDS[0] or self.hi > TAU_BOUNDS[1]:
                raise Invalid(f"a correlation time's bounds must lie within "
                              f"{TAU_BOUNDS[0]}..{TAU_BOUNDS[1]} s, got {self.lo}..{self.hi}")
        return self


class WeightsSection(Schema):
    """``calibrate.weights``: the loss terms' weights (`qbjax.calibrate.Weights`)."""

    variance: NonNegative = WEIGHTS.variance
    offset: NonNegative = WEIGHTS.offset
    prior: NonNegative = WEIGHTS.prior


class StudyGenSection(Schema):
    """``calibrate.studies[i]``: a study generated from a base study and the preset."""

    base: String
    name: String
    file: String
    controllers: list[String] | None = Field(default=None, min_length=1)


class ReportSection(Schema):
    """``calibrate.report``: flights per controller and world in the report."""

    rollouts: Flights = 200


class CalibrateSection(Schema):
    """``calibrate``: the fit (the module docstring of `qbjax.calibrate.config`)."""

    controller: String
    gains: String = "default"
    tables: list[String] = Field(default_factory=lambda: list(DEFAULT_TABLES), min_length=1)
    duration: Positive | None = None  # default: 75 s, or the study's if shorter
    steps: Steps = SCHEDULE.steps
    batch: Flights = DEFAULT_BATCH
    seed: Seed | None = None  # default: the study's seed + 101
    lr: Positive = SCHEDULE.lr
    warmup: integer(ge=0) = SCHEDULE.warmup
    final_lr: finite(gt=0, le=1) = SCHEDULE.final_lr
    clip: Positive = SCHEDULE.clip
    average: finite(gt=0, le=1) = SCHEDULE.average
    weights: WeightsSection = Field(default_factory=WeightsSection)
    params: dict[String, ParamSection] = Field(min_length=1)
    checkpoint_every: integer(ge=0) = SCHEDULE.checkpoint_every
    output: String = "results/calibration"
    preset: String = "presets/flight.yaml"
    studies: list[StudyGenSection] = Field(default_factory=list)
    report: ReportSection = Field(default_factory=ReportSection)

    @field_validator("controller")
    @classmethod
    def _controller(cls, v: str) -> str:
        return registered_controller(v)

    @field_validator("params", mode="before")
    @classmethod
    def _some_params(cls, v: Any) -> Any:
        if not isinstance(v, dict) or not v:
            raise Invalid("required: a mapping of the fitted parameters")
        return v


class CalibFile(Schema):
    """A calibration file: a study (a file name or inline) and the ``calibrate`` section."""

    study: StudyRef
    calibrate: CalibrateSection
