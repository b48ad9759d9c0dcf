"""The schema of a study file: one pydantic model per section, defaults stated once.

`StudyFile` is the file as written (every section optional except ``controllers``);
`qbjax.study.resolve` turns it into the resolved `qbjax.study.Study`. The sections that
mean the same before and after resolution (`Sim`, `Success`, `Stats`, `Record`,
`Execution`) are frozen dataclasses validated by pydantic (`qbjax.study.base.Section`), and
are the resolved study's parts as they are. Rules across fields are model validators; rules
across sections (the fault's onset within the flight, the recording step a whole number of
control periods, an uncertain parameter that must stay positive) are `StudyFile`'s.

The JSON Schema of `StudyFile` (``qbjax schema``) lets an editor complete and check a study.

One module over 500 lines because it is one thing: the study file's sections, each beside
its rules, in the order a study file lists them (the ``reference`` section is
`qbjax.study.reference`).
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

from pydantic import (
    BeforeValidator,
    Discriminator,
    Field,
    Tag,
    WithJsonSchema,
    create_model,
    model_validator,
)

from qbjax.core.controllers import STUDY_OPTIONS, options
from qbjax.core.params import PARAM_NAMES, Params
from qbjax.core.scenario import CHANNEL_GROUPS, CHANNELS, DISTURBANCE_FIELDS, FAULT_SHAPE_NAMES
from qbjax.study.base import (
    Bool,
    Invalid,
    Schema,
    Section,
    String,
    _to_int,
    count,
    finite,
    integer,
    section,
)
from qbjax.study.distribution import Distribution, DistributionInput, resolve
from qbjax.study.reference import ReferenceInput

MAX_ROLLOUTS = 100_000_000
"""Most rollouts per controller one study may ask for (10^8 flights: hours on a GPU);
``rollouts: 1e30`` is a typo, not a study."""

DRAG_FIELDS: tuple[str, ...] = ("dx", "dy", "dz", "dtheta", "dphi", "dpsi")

POSITIVE_PARAMS: tuple[str, ...] = ("m", "Jx", "Jy", "Jz", "l", "omega_act", "F_max", "Ka", "g")
"""Params fields that must stay > 0 (the others >= 0)."""

NOT_IN_MODEL: dict[str, str] = {
    "Ka": "the plant takes rotor forces, not PWM (F = Ka * PWM is never formed), so an "
          "uncertain Ka would change nothing; sample F_max (thrust limit) or omega_act "
          "(rotor bandwidth) instead",
}
"""Params fields the plant never reads: the controllers command rotor forces F directly, so
sampling one would silently change nothing."""

ROUGH_FIELDS: dict[str, tuple[float, float, float]] = {
    # field: (default, low, high) of every draw; units in qbjax.study's docstring.
    "turb_force_sigma_x": (0.0, 0.0, 10.0),
    "turb_force_sigma_y": (0.0, 0.0, 10.0),
    "turb_force_sigma_z": (0.0, 0.0, 10.0),
    "turb_force_tau": (0.5, 0.01, 10.0),
    "turb_torque_sigma_theta": (0.0, 0.0, 100.0),
    "turb_torque_sigma_phi": (0.0, 0.0, 100.0),
    "turb_torque_sigma_psi": (0.0, 0.0, 100.0),
    "turb_torque_tau": (0.1, 0.01, 10.0),
    "rotor_noise_sigma": (0.0, 0.0, 1.0),
    "rotor_noise_tau": (0.05, 0.01, 10.0),
    "rotor_gain_std": (0.0, 0.0, 0.5),
    "ground_effect_radius": (0.0, 0.0, 1.0),
    "ground_effect_height": (0.15, 0.0, 2.0),
}
"""Disturbance factors of a real indoor flight (`qbjax.core.scenario.Rough`): default when not
given, and the interval every draw must lie in (intensities >= 0, correlation times in
0.01..10 s). The defaults of the correlation times and the rotor height are those of
`qbjax.core.scenario.ROUGH_DEFAULTS`."""

assert tuple(ROUGH_FIELDS) == DISTURBANCE_FIELDS[-len(ROUGH_FIELDS):]

DISCRETE_COLUMNS: tuple[str, ...] = ("fault_rotor", "fault_shape", "noise_delay")
"""Rollouts columns a group may split by value (others need bin edges)."""

SUCCESS_METRICS: tuple[str, ...] = ("max_err", "rmse", "pf_rmse", "pf_max_err", "recovery_time")

FACTOR_COLUMNS: tuple[str, ...] = (
    *(f"p_{n}" for n in PARAM_NAMES),
    *(f"noise_sigma_{c}" for c in CHANNELS), *(f"noise_bias_{c}" for c in CHANNELS),
    "noise_delay",
    *(f"dist_{f}" for f in DISTURBANCE_FIELDS),
    *(f"init_{c}" for c in CHANNELS),
    "fault_rotor", "fault_k", "fault_onset", "fault_shape", "fault_ramp", "fault_period",
    "fault_duty",
)
"""The rollouts columns that describe a sampled scenario (what ``groups`` may use)."""

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def _dist(d: Any, *loc) -> Distribution:
    """`d` resolved outside ``uncertainty`` (no nominal value), errors named at `loc`."""
    try:
        return resolve(d)
    except Invalid as exc:
        raise Invalid(exc.reason, *loc, *exc.loc) from None


def _checked(d: Any, lo: float, hi: float, what: str, *loc) -> Distribution:
    """`d` resolved, every draw in [lo, hi] (else `Invalid` at `loc`)."""
    dist = _dist(d, *loc)
    try:
        dist.within(lo, hi, what)
    except Invalid as exc:
        raise Invalid(exc.reason, *loc) from None
    return dist


class _Factors(Schema):
    """A section of random factors, one optional distribution per field."""

    @model_validator(mode="after")
    def _resolvable(self):
        for k in type(self).model_fields:
            v = getattr(self, k)
            if v is not None:
                _dist(v, k)
        return self


# --- sim -------------------------------------------------------------------------------


@section
class Sim(Section):
    """Rollout settings (`qbjax.core.rollout.SimConfig` is built from them, with the
    reference: `qbjax.study.Study.sim_config`)."""

    duration: finite(gt=0) = 84.0
    """Flight [s]."""
    physics_rate: finite(gt=0) = 400.0
    """Integrator steps per second [Hz]."""
    control_rate: finite(gt=0) = 200.0
    """Controller rate [Hz]; divides physics_rate."""
    altitude: finite(gt=0, le=10) = 0.4
    """Reference altitude z* [m]."""
    drag: Bool = True
    """Drag coefficients in the nominal model (and the truth)."""
    dtype: Literal["float32", "float64"] = "float32"
    """Floating-point precision of the rollouts."""
    integrator: Literal["rk4", "euler"] = "rk4"
    """Integrator of the plant."""
    tilt_crash: finite(gt=0, le=90) = 60.0
    """|pitch| or |roll| beyond this is a crash [deg]."""
    touchdown_crash: finite(gt=0) = 1.0
    """Touching the ground faster than this is a crash [m/s]."""
    flyaway: finite(gt=0) = 3.0
    """A position error beyond this is a crash (a lost vehicle) [m]."""
    recovery_tol: finite(gt=0) = 0.05
    """Error a faulty flight must return under to count as recovered [m]."""

    @model_validator(mode="after")
    def _whole_periods(self):
        ratio = self.physics_rate / self.control_rate
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise Invalid(f"must divide physics_rate ({self.physics_rate} Hz) a whole number "
                          "of times", "control_rate")
        nc = self.duration / self.dt_control
        if abs(nc - round(nc)) > 1e-6:
            raise Invalid(f"{self.duration} s is not a whole number of control periods "
                          f"({self.dt_control} s)", "duration")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.physics_rate

    @property
    def substeps(self) -> int:
        return int(round(self.physics_rate / self.control_rate))

    @property
    def dt_control(self) -> float:
        return self.substeps / self.physics_rate

    @property
    def n_control(self) -> int:
        return int(round(self.duration / self.dt_control))


# --- controllers -----------------------------------------------------------------------


assert STUDY_OPTIONS == ("knowledge",), "ControllerEntry lists each study option"


class ControllerEntry(Schema):
    """One controller: a registry name, ``module:attribute`` or an entry point name, with
    the options of `qbjax.core.controllers.STUDY_OPTIONS` (the registry checks which name
    takes which)."""

    name: String
    """Built-in (smc, aftc, ...), module:attribute, or a qbjax.controllers entry point."""
    label: String | None = None
    """Its name in the results (default: the registered name it flies as)."""
    knowledge: Literal[options("aftc")["knowledge"]] | None = None
    """The aftc's fault knowledge: its own FDD, or the truth (oracle)."""
    gains: String | None = None
    """Gains file, relative to the study file (default: gains_dir, else the defaults)."""

    @model_validator(mode="after")
    def _check(self):
        if self.label is not None and not _NAME_RE.match(self.label):
            raise Invalid("letters, digits, '_', '-' and '.' only", "label")
        return self


def _controller_tag(v: Any) -> str:
    return "controller:name" if isinstance(v, str) else "controller:entry"


ControllerInput = Annotated[
    Annotated[String, Tag("controller:name")] | Annotated[ControllerEntry, Tag("controller:entry")],
    Discriminator(_controller_tag),
]


def _listed(v: Any) -> Any:
    return [v] if isinstance(v, str) else v


Controllers = Annotated[list[ControllerInput], Field(min_length=1),
                        BeforeValidator(_listed, json_schema_input_type=String
                                        | Annotated[list[ControllerInput], Field(min_length=1)])]


# --- model parameters and their uncertainty --------------------------------------------


def _params_fields() -> dict[str, Any]:
    return {n: (finite(gt=0) if n in POSITIVE_PARAMS else finite(ge=0)) | None
            for n in PARAM_NAMES}


ParamsSection = create_model(
    "ParamsSection", __base__=Schema, __doc__="Nominal values that differ from "
    "`qbjax.core.params.Params` (the controllers' model).",
    **{n: (t, None) for n, t in _params_fields().items()},
)


class _Uncertainty(Schema):
    @model_validator(mode="after")
    def _check(self):
        for k, why in NOT_IN_MODEL.items():
            if getattr(self, k) is not None:
                raise Invalid(f"not an uncertain parameter: {why}", k)
        if self.drag is not None:
            for f in DRAG_FIELDS:
                if getattr(self, f) is not None:
                    raise Invalid("given both on its own and through `drag`", f)
        return self

    def items(self) -> list[tuple[str, Any]]:
        """(Params field, distribution as written), ``drag`` spread over its six fields."""
        out = []
        for k in type(self).model_fields:
            v = getattr(self, k)
            if v is None:
                continue
            out += [(f, v) for f in DRAG_FIELDS] if k == "drag" else [(k, v)]
        return out


Uncertainty = create_model(
    "Uncertainty", __base__=_Uncertainty, __doc__="The true plant's parameters: per "
    "`Params` field (or `drag`: all six drag coefficients) a distribution; pct is "
    "relative to the nominal value.",
    **{n: (DistributionInput | None, None) for n in (*PARAM_NAMES, "drag")},
)


def resolve_uncertainty(section: Any, nominal: Params) -> dict[str, Distribution]:
    """The uncertainty as absolute distributions (raises `Invalid` naming the key).

    Args:
        section: a validated `Uncertainty`.
        nominal: the nominal parameters pct is relative to.
    """
    out: dict[str, Distribution] = {}
    for f, v in section.items():
        key = "drag" if f in DRAG_FIELDS and section.drag is not None else f
        try:
            dist = resolve(v, float(getattr(nominal, f)), f)
        except Invalid as exc:
            raise Invalid(exc.reason, key, *exc.loc) from None
        lo, _ = dist.support()
        if f in POSITIVE_PARAMS and lo <= 0 and dist.kind != "normal":
            raise Invalid(f"{f} must stay > 0; this distribution reaches {lo:g}", key)
        if f not in POSITIVE_PARAMS and lo < 0 and dist.kind != "normal":
            raise Invalid(f"{f} must stay >= 0; this distribution reaches {lo:g}", key)
        out[f] = dist
    return out


# --- noise -----------------------------------------------------------------------------


class ChannelNoiseInput(Schema):
    """One channel's (or group's) noise: sigma [unit of the channel] and bias."""

    sigma: DistributionInput | None = None
    bias: DistributionInput | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.sigma is not None:
            _checked(self.sigma, 0.0, math.inf, "sigma (a standard deviation)", "sigma")
        if self.bias is not None:
            _dist(self.bias, "bias")
        return self


class _Noise(Schema):
    preset: Literal["default", "none"] = "none"
    scale: finite(ge=0) | None = None
    delay: DistributionInput = 0.0

    @model_validator(mode="after")
    def _check(self):
        if self.scale is not None and self.preset == "none":
            raise Invalid("scale multiplies a preset; set preset: default", "scale")
        lo, hi = _dist(self.delay, "delay").support()
        if lo < 0 or not math.isfinite(hi):
            raise Invalid(f"delay must lie in [0, inf) and be bounded; this distribution "
                          f"reaches [{lo:g}, {hi:g}]", "delay")
        if hi > 1.0:
            raise Invalid(f"at most 1 s of sensor delay, got up to {hi:g} s", "delay")
        return self


NoiseSection = create_model(
    "NoiseSection", __base__=_Noise, __doc__="Sensors: measured = true(t - delay) + bias + "
    "sigma N(0, 1), per channel or group; a channel overrides its group.",
    **{n: (ChannelNoiseInput | None, None) for n in (*CHANNEL_GROUPS, *CHANNELS)},
)


# --- disturbance, initial state --------------------------------------------------------


class _Disturbance(_Factors):
    @model_validator(mode="after")
    def _check(self):
        for k in type(self).model_fields:
            v = getattr(self, k)
            if v is None:
                continue
            if k in ("gyro_amp", "gyro_freq", "gust_freq"):
                _checked(v, 0.0, math.inf, k, k)
            if k in ROUGH_FIELDS:
                _, lo, hi = ROUGH_FIELDS[k]
                what = ("the correlation time [s]" if k.endswith("_tau") else
                        "the rotor height [m]" if k == "ground_effect_height" else
                        f"{k} (an intensity, >= 0)")
                _checked(v, lo, hi, what, k)
        return self


DisturbanceSection = create_model(
    "DisturbanceSection", __base__=_Disturbance, __doc__="Disturbance factors "
    "(`qbjax.core.scenario.DISTURBANCE_FIELDS`), each a distribution.",
    **{n: (DistributionInput | None, None) for n in DISTURBANCE_FIELDS},
)

InitialSection = create_model(
    "InitialSection", __base__=_Factors, __doc__="Initial state per channel (at rest on the "
    "ground otherwise).",
    **{n: (DistributionInput | None, None) for n in CHANNELS},
)


def given_dists(section: Any) -> dict[str, Distribution]:
    """The distributions a section of factors gives, resolved, in file order."""
    return {k: resolve(getattr(section, k)) for k in type(section).model_fields
            if getattr(section, k) is not None}


# --- fault -----------------------------------------------------------------------------


def _rotors(v: Any) -> Any:
    if v == "random":
        return (1, 2, 3, 4)
    if isinstance(v, list):
        if not v:
            raise Invalid("expected 1..4, `random`, or a non-empty list")
        return tuple(_rotor(r, i) for i, r in enumerate(v))
    if isinstance(v, str) and not re.match(r"^\s*[+-]?\d+(\.0*)?\s*$", v):
        raise Invalid(f"expected 1..4, `random`, or a list; got {v!r}")
    return (_rotor(v),)


def _rotor(v: Any, *loc) -> int:
    try:
        r = _to_int(v)
    except Invalid as exc:
        raise Invalid(exc.reason, *loc) from None
    if not 1 <= r <= 4:
        raise Invalid(f"must be {'>= 1' if r < 1 else '<= 4'}, got {r}", *loc)
    return r


_ROTOR_SCHEMA = {"anyOf": [{"type": "integer", "minimum": 1, "maximum": 4},
                           {"const": "random"},
                           {"type": "array", "minItems": 1,
                            "items": {"type": "integer", "minimum": 1, "maximum": 4}}]}
_SHAPES = Literal["abrupt", "incipient", "intermittent"]
assert _SHAPES.__args__ == FAULT_SHAPE_NAMES


class FaultSection(Schema):
    """Loss of effectiveness of one rotor (`qbjax.core.scenario.Fault`).

    Attributes:
        rotor: 1..4, ``random`` (uniform), or a list to draw from.
        magnitude: k in [0, 1]; a number or a distribution.
        onset: [s], within the flight.
        shape: abrupt | incipient | intermittent, or a list to draw from.
        ramp: incipient ramp [s].
        period: intermittent period [s].
        duty: intermittent duty fraction.
        probability: chance a rollout has the fault at all.
    """

    rotor: Annotated[tuple[int, ...], BeforeValidator(_rotors), WithJsonSchema(_ROTOR_SCHEMA)]
    magnitude: DistributionInput
    onset: DistributionInput
    shape: Annotated[tuple[_SHAPES, ...], Field(min_length=1),
                     BeforeValidator(_listed, json_schema_input_type=_SHAPES
                                     | Annotated[list[_SHAPES], Field(min_length=1)])
                     ] = ("abrupt",)
    ramp: DistributionInput = 1.0
    period: DistributionInput = 1.0
    duty: DistributionInput = 0.5
    probability: finite(ge=0, le=1) = 1.0

    @model_validator(mode="after")
    def _check(self):
        _checked(self.magnitude, 0.0, 1.0, "the loss of effectiveness k", "magnitude")
        for k in ("ramp", "period"):
            lo, hi = _dist(getattr(self, k), k).support()
            if lo <= 0 or not math.isfinite(hi):
                raise Invalid(f"{k} must be > 0 and bounded; reaches [{lo:g}, {hi:g}]", k)
        _checked(self.duty, 0.0, 1.0, "the duty fraction", "duty")
        return self


def _no_fault(v: Any) -> Any:
    return None if v is False else v


# --- success, groups, stats, record, execution -----------------------------------------


@section
class Success(Section):
    """Bounds a rollout must meet to count as a success (None: not checked)."""

    crash_free: Bool = True
    max_err: finite(gt=0) | None = None
    rmse: finite(gt=0) | None = None
    pf_rmse: finite(gt=0) | None = None
    pf_max_err: finite(gt=0) | None = None
    recovery_time: finite(gt=0) | None = None


_Column = Literal[FACTOR_COLUMNS]


def _columns(v: Any) -> list[str]:
    v = [v] if isinstance(v, str) else v
    if not isinstance(v, list) or not 1 <= len(v) <= 2:
        raise Invalid("expected a column name or a list of two")
    for c in v:
        if c not in FACTOR_COLUMNS:
            raise Invalid(f"must be one of {', '.join(FACTOR_COLUMNS)}; got {c!r}")
    return v


class GroupEntry(Schema):
    """Summary rows per bin (or value) of one or two rollouts columns."""

    by: Annotated[list[_Column], Field(min_length=1, max_length=2),
                  BeforeValidator(_columns, json_schema_input_type=_Column | Annotated[
                      list[_Column], Field(min_length=1, max_length=2)])]
    bins: list[Any] | None = None

    @model_validator(mode="after")
    def _check(self):
        bins = [self.bins] if len(self.by) == 1 else self.bins
        if bins is None:
            bins = [None, None]
        elif len(self.by) == 2 and len(bins) != 2:
            raise Invalid("two columns take a list of two bin-edge lists (or null)", "bins")
        for j, b in enumerate(bins):
            loc = ("bins",) if len(self.by) == 1 else ("bins", j)
            if b is None:
                if self.by[j] not in DISCRETE_COLUMNS:
                    raise Invalid(f"{self.by[j]} takes bin edges (one row per value only for "
                                  f"{', '.join(DISCRETE_COLUMNS)})", *loc)
                continue
            if not isinstance(b, list) or len(b) < 2:
                raise Invalid("expected a list of at least two bin edges", *loc)
            edges = []
            for k, v in enumerate(b):
                if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v):
                    raise Invalid(f"expected a number, got {type(v).__name__} {v!r}", *loc, k)
                edges.append(float(v))
            if any(e2 <= e1 for e1, e2 in zip(edges, edges[1:], strict=False)):
                raise Invalid("bin edges must increase", *loc)
        return self


@section
class Stats(Section):
    """Confidence level, bootstrap resamples and the baseline controller of paired tests."""

    confidence: finite(gt=0, lt=1) = 0.95
    bootstrap: count(10_000_000, "bootstrap resamples", ge=100) = 2000
    baseline: String | None = None


@section
class Record(Section):
    """Decimated trajectories of the first `rollouts` scenarios, every `every` seconds, and
    the |position error| of every rollout at the same times (`envelope`).

    The envelope is what error envelopes are drawn from: every flight of the study, recorded
    inside the same compiled program that flies it. The trajectories (state, reference,
    commands, rotor forces) are kept for the first `rollouts` scenarios, by default every
    rollout up to 1,000.
    """

    rollouts: count(1000, "recorded rollouts") = 1000
    every: finite(gt=0) = 0.1
    envelope: Bool = True


@section
class Execution(Section):
    """How the sweep runs (not hashed): rollouts per compiled call (a memory bound)."""

    chunk: count(MAX_ROLLOUTS, "rollouts per chunk", ge=1) = 1000


# --- the file --------------------------------------------------------------------------


class StudyFile(Schema):
    """A study file as written (see `qbjax.study` for the layout)."""

    name: String | None = None
    """Study name (default: the file's stem); letters, digits, '_', '-', '.'."""
    seed: integer(ge=0, le=2**31 - 1) = 0
    """One seed for every random factor."""
    rollouts: count(MAX_ROLLOUTS, "rollouts per controller", ge=1) = 100
    """Scenarios per controller (the CLI's --n overrides)."""
    controllers: Controllers
    """Names (built-in, module:attribute, entry point) or {name, label, knowledge, gains}."""
    sim: Sim = Sim()
    """Flight length, rates, altitude, precision, crash limits."""
    params: ParamsSection = ParamsSection()
    """Nominal values that differ from qbjax.core.params.Params (the controllers' model)."""
    uncertainty: Uncertainty = Uncertainty()
    """The true plant: per Params field (or drag: all six) a distribution."""
    noise: NoiseSection = NoiseSection()
    """Sensors: preset, scale, delay, per channel or group sigma and bias."""
    disturbance: DisturbanceSection = DisturbanceSection()
    """Gyroscopic, wind, gust and real-flight (turbulence, rotor noise, ground effect) factors."""
    initial: InitialSection = InitialSection()
    """Initial state per channel."""
    fault: Annotated[FaultSection | None, BeforeValidator(
        _no_fault, json_schema_input_type=FaultSection | Literal[False] | None)] = None
    """Loss of effectiveness of one rotor (none by default)."""
    success: Success = Success()
    """Bounds a rollout must meet to count as a success."""
    groups: list[GroupEntry] | None = None
    """Summary rows per bin (or value) of rollouts columns."""
    stats: Stats = Stats()
    """Confidence level, bootstrap resamples, baseline of the paired comparisons."""
    record: Record = Record()
    """Decimated trajectories of the first rollouts."""
    execution: Execution = Execution()
    """Rollouts per compiled call (a memory bound; not hashed)."""
    output: String | None = None
    """Results folder, relative to the working directory (default results/<name>)."""
    gains_dir: String | None = None
    """Folder of tuned gains <controller>.yaml, relative to the study file."""
    reference: ReferenceInput | None = None
    """The trajectory flown (default: the thesis square)."""

    @model_validator(mode="after")
    def _across_sections(self):
        if self.name is not None and not _NAME_RE.match(self.name):
            raise Invalid("letters, digits, '_', '-' and '.' only", "name")
        try:
            resolve_uncertainty(self.uncertainty, self.nominal())
        except Invalid as exc:
            raise Invalid(exc.reason, "uncertainty", *exc.loc) from None
        sim = self.sim
        if self.fault is not None:
            _checked(self.fault.onset, 0.0, sim.duration, "the onset (within the flight)",
                     "fault", "onset")
        k = self.record.every / sim.dt_control
        if abs(k - round(k)) > 1e-6:
            raise Invalid(f"must be a whole number of control periods ({sim.dt_control:g} s), "
                          f"got {self.record.every}", "record", "every")
        if sim.n_control % int(round(k)):
            raise Invalid(f"{self.record.every} s does not divide the {sim.duration} s flight",
                          "record", "every")
        return self

    def nominal(self) -> Params:
        """The controllers' model: `Params` with the file's overrides (drag per sim.drag)."""
        p = Params().replace(**{k: v for k, v in self.params.given().items() if v is not None})
        return p if self.sim.drag else p.without_drag()
