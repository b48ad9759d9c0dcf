"""Distributions of a study's random factors: the file's forms and the resolved one.

In a study file a random factor is a bare number (fixed) or a mapping ``{dist: kind, ...}``,
validated as a discriminated union on ``dist`` (`DistributionInput`). Resolution
(`DistributionSpec.resolve`) turns it into a `Distribution` in absolute units: ``pct``
relative to the nominal value, ``identified`` into the log-normal with the identified
spread. The kinds::

    fixed        value
    uniform      low, high | pct                      U(low, high); pct: nominal * U(1 -+ pct %)
    normal       mean, std | pct                      N(mean, std^2)
    truncnormal  mean, std, low, high | pct, clip     N(mean, std^2) cut to [low, high]
    lognormal    median, sigma[, clip]                median * exp(sigma z), |z| <= clip
    identified   scale, clip (default 1, 2)           see below
    choice       values[, weights]                    one of values (relative weights)
    randint      low, high                            an integer of [low, high], inclusive

``pct`` is relative to the nominal value and only for ``uncertainty``; ``clip`` is in standard
deviations (of log for lognormal).

``identified`` uses the identified attitude parameters of Tables 3-3..3-11
(`qbjax.core.params.IDENTIFIED`): the pooled coefficient of variation cv = std / |mean| of
the twelve runs of the gain that contains the field sets a log-normal factor with the same
cv, ``nominal * exp(s z)``, ``s = scale * sqrt(log(1 + cv^2))``, z standard normal truncated
at ``clip``. Mapping (`IDENTIFIED_MAP`): Jx and l <- p2 (pitch gain ~ l / Jx), Jy <- p6
(roll gain ~ l / Jy), Jz and c <- p10 (yaw gain ~ c / Jz). The factor is symmetric in log,
so it serves a numerator (l, c) and a denominator (J) alike.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any, Literal

from pydantic import Discriminator, Field, Tag, model_validator

from qbjax.core.params import identified_spread
from qbjax.study.base import Finite, Integer, Invalid, Schema, finite

DIST_KINDS: tuple[str, ...] = (
    "fixed", "uniform", "normal", "truncnormal", "lognormal", "identified", "choice", "randint",
)

IDENTIFIED_MAP: dict[str, str] = {"Jx": "p2", "l": "p2", "Jy": "p6", "Jz": "p10", "c": "p10"}
"""Params field -> identified parameter whose spread ``identified`` uses (module docstring)."""


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A scalar distribution of one random factor (absolute units, resolved).

    Attributes:
        kind: one of `DIST_KINDS` except ``identified`` (resolved to ``lognormal``).
        value: fixed value.
        low, high: bounds (uniform, truncnormal, randint inclusive).
        mean, std: normal and truncnormal location and scale.
        median, sigma, clip: lognormal ``median * exp(sigma z)``, z clipped at +-clip
            (truncated normal; None: unbounded).
        values, weights: choice among values, with optional relative weights.
    """

    kind: str
    value: float | None = None
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    median: float | None = None
    sigma: float | None = None
    clip: float | None = None
    values: tuple[float, ...] | None = None
    weights: tuple[float, ...] | None = None

    @staticmethod
    def fixed(value: float) -> Distribution:
        return Distribution("fixed", value=float(value))

    def support(self) -> tuple[float, float]:
        """Smallest interval holding every possible draw."""
        k = self.kind
        if k == "fixed":
            return self.value, self.value
        if k in ("uniform", "truncnormal", "randint"):
            return self.low, self.high
        if k == "normal":
            return (-math.inf, math.inf) if self.std > 0 else (self.mean, self.mean)
        if k == "lognormal":
            if self.clip is None:
                return (0.0, math.inf) if self.sigma > 0 else (self.median, self.median)
            return (self.median * math.exp(-self.sigma * self.clip),
                    self.median * math.exp(self.sigma * self.clip))
        if k == "choice":
            return min(self.values), max(self.values)
        raise AssertionError(k)

    def is_fixed_zero(self) -> bool:
        return self.support() == (0.0, 0.0)

    def within(self, lo: float, hi: float, what: str) -> None:
        """Raise `Invalid` unless every draw lies in [lo, hi] (`what` names the quantity)."""
        s_lo, s_hi = self.support()
        if s_lo < lo or s_hi > hi:
            raise Invalid(f"{what} must lie in [{lo}, {hi}]; this distribution reaches "
                          f"[{s_lo:g}, {s_hi:g}]")

    def to_yaml(self) -> float | dict:
        """The resolved form as plain data (a number when fixed)."""
        if self.kind == "fixed":
            return self.value
        out: dict[str, Any] = {"dist": self.kind}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "kind" and v is not None:
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


# --- The file's forms ------------------------------------------------------------------

Clip = finite(gt=0)


def _relative(pct: float, nominal: float | None) -> float:
    if nominal is None:
        raise Invalid("pct (relative to the nominal value) is only for uncertainty", "pct")
    return abs(nominal) * pct / 100.0


class _Spec(Schema):
    """A distribution as written (one class per kind)."""

    def resolve(self, nominal: float | None = None, param: str | None = None) -> Distribution:
        """The `Distribution` in absolute units.

        Args:
            nominal: the nominal value ``pct`` is relative to (None: ``pct`` not allowed).
            param: the Params field it draws (``identified`` needs one of `IDENTIFIED_MAP`).

        Raises:
            Invalid: naming the key at fault.
        """
        raise NotImplementedError


class Fixed(_Spec):
    dist: Literal["fixed"]
    value: Finite

    def resolve(self, nominal=None, param=None) -> Distribution:
        return Distribution.fixed(self.value)


class Uniform(_Spec):
    """U(low, high), or nominal * U(1 - pct/100, 1 + pct/100)."""

    dist: Literal["uniform"]
    low: Finite | None = None
    high: Finite | None = None
    pct: finite(ge=0) | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.pct is not None:
            if self.low is not None or self.high is not None:
                raise Invalid("give either pct or low/high, not both")
            if self.pct >= 100:
                raise Invalid(f"must be < 100 (the value would reach 0), got {self.pct}", "pct")
        else:
            _need(self, "low", "high")
            if self.high < self.low:
                raise Invalid(f"must be >= low ({self.low}), got {self.high}", "high")
        return self

    def resolve(self, nominal=None, param=None) -> Distribution:
        if self.pct is not None:
            h = _relative(self.pct, nominal)
            return Distribution("uniform", low=nominal - h, high=nominal + h)
        return Distribution("uniform", low=self.low, high=self.high)


class Normal(_Spec):
    """N(mean, std^2), or N(nominal, (pct % of nominal)^2)."""

    dist: Literal["normal"]
    mean: Finite | None = None
    std: finite(ge=0) | None = None
    pct: finite(ge=0) | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.pct is not None:
            if self.mean is not None or self.std is not None:
                raise Invalid("give either pct or mean/std, not both")
        else:
            _need(self, "mean", "std")
        return self

    def resolve(self, nominal=None, param=None) -> Distribution:
        if self.pct is not None:
            return Distribution("normal", mean=nominal, std=_relative(self.pct, nominal))
        return Distribution("normal", mean=self.mean, std=self.std)


class TruncNormal(_Spec):
    """N(mean, std^2) cut to [low, high]; with pct: mean nominal, cut at +-clip std."""

    dist: Literal["truncnormal"]
    mean: Finite | None = None
    std: finite(gt=0) | None = None
    low: Finite | None = None
    high: Finite | None = None
    pct: finite(ge=0) | None = None
    clip: Clip | None = None

    @model_validator(mode="after")
    def _check(self):
        absolute = [k for k in ("mean", "std", "low", "high") if getattr(self, k) is not None]
        if self.pct is not None:
            if absolute:
                raise Invalid("give either pct (and clip) or mean/std/low/high, not both")
        else:
            if self.clip is not None:
                raise Invalid("clip goes with pct; give low/high in absolute units", "clip")
            _need(self, "mean", "std", "low", "high")
            if not self.low <= self.mean <= self.high or self.low == self.high:
                raise Invalid("needs low <= mean <= high with low < high")
        return self

    def resolve(self, nominal=None, param=None) -> Distribution:
        if self.pct is not None:
            clip = 2.0 if self.clip is None else self.clip
            std = _relative(self.pct, nominal)
            return Distribution("truncnormal", mean=nominal, std=std, low=nominal - clip * std,
                                high=nominal + clip * std)
        return Distribution("truncnormal", mean=self.mean, std=self.std, low=self.low,
                            high=self.high)


class LogNormal(_Spec):
    """median * exp(sigma z), z standard normal, cut at +-clip when clip is given."""

    dist: Literal["lognormal"]
    median: finite(gt=0)
    sigma: finite(ge=0)
    clip: Clip | None = None

    def resolve(self, nominal=None, param=None) -> Distribution:
        return Distribution("lognormal", median=self.median, sigma=self.sigma, clip=self.clip)


class Identified(_Spec):
    """The identified spread of the gain that contains the field (module docstring)."""

    dist: Literal["identified"]
    scale: finite(ge=0) = 1.0
    clip: Clip = 2.0

    def resolve(self, nominal=None, param=None) -> Distribution:
        if param not in IDENTIFIED_MAP:
            raise Invalid("identified spreads exist for " + ", ".join(IDENTIFIED_MAP) + " only",
                          "dist")
        mean, std = identified_spread(IDENTIFIED_MAP[param])
        cv = std / abs(mean)
        return Distribution("lognormal", median=nominal,
                            sigma=self.scale * math.sqrt(math.log1p(cv * cv)), clip=self.clip)


class Choice(_Spec):
    """One of `values`, with probabilities proportional to `weights` (equal if none)."""

    dist: Literal["choice"]
    values: Annotated[list[Finite], Field(min_length=1)]
    weights: list[finite(ge=0)] | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise Invalid(f"expected a list of {len(self.values)} numbers", "weights")
            if sum(self.weights) <= 0:
                raise Invalid("must not all be zero", "weights")
        return self

    def resolve(self, nominal=None, param=None) -> Distribution:
        w = None if self.weights is None else tuple(self.weights)
        return Distribution("choice", values=tuple(self.values), weights=w)


class RandInt(_Spec):
    """An integer of [low, high], inclusive, uniform."""

    dist: Literal["randint"]
    low: Integer
    high: Integer

    @model_validator(mode="after")
    def _check(self):
        if self.high < self.low:
            raise Invalid(f"must be >= low ({self.low}), got {self.high}", "high")
        return self

    def resolve(self, nominal=None, param=None) -> Distribution:
        return Distribution("randint", low=self.low, high=self.high)


def _need(spec: _Spec, *keys: str) -> None:
    missing = [k for k in keys if getattr(spec, k) is None]
    if missing:
        raise Invalid(f"{spec.dist} needs {', '.join(keys)}; missing {', '.join(missing)}")


def _tag(v: Any) -> str:
    """The union branch of a value: a number, or the mapping's ``dist`` (missing: none)."""
    if isinstance(v, dict):
        return f"dist:{v['dist']}" if "dist" in v else "dist:missing"
    if isinstance(v, _Spec):
        return f"dist:{v.dist}"
    return "dist:number"


DistributionInput = Annotated[
    Annotated[Finite, Tag("dist:number")]
    | Annotated[Fixed, Tag("dist:fixed")]
    | Annotated[Uniform, Tag("dist:uniform")]
    | Annotated[Normal, Tag("dist:normal")]
    | Annotated[TruncNormal, Tag("dist:truncnormal")]
    | Annotated[LogNormal, Tag("dist:lognormal")]
    | Annotated[Identified, Tag("dist:identified")]
    | Annotated[Choice, Tag("dist:choice")]
    | Annotated[RandInt, Tag("dist:randint")],
    Discriminator(_tag),
]
"""A random factor as written: a number (fixed) or ``{dist: kind, ...}`` (module docstring)."""


def resolve(value: float | _Spec, nominal: float | None = None,
            param: str | None = None) -> Distribution:
    """The `Distribution` of a validated `DistributionInput` (`_Spec.resolve`)."""
    if isinstance(value, _Spec):
        return value.resolve(nominal, param)
    return Distribution.fixed(value)

