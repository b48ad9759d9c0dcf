"""The validation kit every config file of qbjax uses (study, tuning, calibration).

A config file is read by `load_yaml` and validated against a pydantic model built from
`Schema`; what goes wrong is one `ConfigError` naming the file, the dotted field and the
reason (``study.yaml: fault.onset: must lie in [0, 2] ...``), before anything is written.

The API:

- `plain(x)`: data as plain YAML/JSON (what is written beside results).
- `load_yaml(path)` / `parse_yaml(text, source)`: YAML that refuses a file that is not
  UTF-8 and duplicate mapping keys at any depth (naming the key and both lines), and reads
  ``1e-3`` as the number it spells (YAML 1.2; YAML 1.1 makes it a string).
- `Schema`: the base model: unknown keys are errors with a "did you mean" suggestion
  (`difflib`), instances are frozen, a non-mapping section is named as such. `Section`
  (with the `section` decorator) is the same as a frozen pydantic dataclass, for a section
  that callers also treat as a plain dataclass (``dataclasses.replace``).
- Number types for fields: `Number` (may be infinite), `Finite`, `Integer`, and the
  factories `finite(gt=, ge=, lt=, le=)`, `integer(ge=, le=)` and `count(hi, what)`;
  every one accepts a number-like string (``"1e-3"``, what other YAML readers hand over)
  and refuses booleans, NaN and, except `Number`, infinities. `Bool` and `String` refuse
  what is not one.
- `Invalid(reason, *loc)`: raised inside a validator to point at a sub-field
  (``raise Invalid("must be >= low", "high")``).
- `validate(model, data, file=..., overrides=...)`: the model instance, or `ConfigError`;
  `config_error(exc, file)` turns a pydantic `ValidationError` into one.
- `Where(file, field)`: builds the same messages by hand (``Where(f)["sim"].error(...)``).
- `parse_overrides`, `apply_overrides`, `blame_override`: ``--set key.path=value``.

One module (a little over 500 lines) because it is one kit: the loader, the error messages
and the types that produce them belong together.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

import pydantic.dataclasses
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    model_validator,
)
from pydantic_core import ArgsKwargs

from qbjax.errors import ConfigError

__all__ = [
    "Bool", "Finite", "Integer", "Invalid", "Number", "Schema", "Section", "String", "Where",
    "apply_overrides", "blame_override", "config_error", "count", "did_you_mean", "finite",
    "integer", "load_yaml", "parse_overrides", "parse_yaml", "plain", "section", "validate",
]


# --- YAML ------------------------------------------------------------------------------

_FLOAT_RE = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, reading ``1e-3`` (no dot) as a float as YAML 1.2 does."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$"),
    list("-+0123456789."),
)


def _check_duplicates(node: yaml.Node, path: tuple[str, ...], source: str | None) -> None:
    """Refuse a mapping that gives a key twice (PyYAML silently keeps the last)."""
    if isinstance(node, yaml.MappingNode):
        seen: dict[Any, int] = {}
        for key, value in node.value:
            if isinstance(key, yaml.ScalarNode) and key.tag != "tag:yaml.org,2002:merge":
                line = key.start_mark.line + 1
                if key.value in seen:
                    where = ".".join((*path, str(key.value)))
                    raise Where(source, where).error(
                        f"duplicate key {key.value!r} (line {seen[key.value]} and line {line}; "
                        "YAML would keep only the last)")
                seen[key.value] = line
                _check_duplicates(value, (*path, str(key.value)), source)
            else:
                _check_duplicates(value, path, source)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_duplicates(item, (*path, str(i)), source)


def parse_yaml(text: str, source: str | None = None) -> Any:
    """The data of a YAML document (None for an empty one).

    Args:
        text: the document.
        source: what to call it in errors (the file name).

    Raises:
        ConfigError: malformed YAML (with line and column) or a duplicate key.
    """
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_duplicates(node, (), source)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        prefix = f"{source}: " if source else ""
        raise ConfigError(f"{prefix}malformed YAML: {where}{problem}") from None
    finally:
        loader.dispose()


def plain(x: Any) -> Any:
    """`x` as plain YAML/JSON data: mappings to dicts with string keys, tuples to lists,
    numpy scalars to Python numbers."""
    if isinstance(x, Mapping):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    if hasattr(x, "item") and hasattr(x, "dtype") and getattr(x, "shape", None) == ():
        return x.item()
    return x


def load_yaml(path: str | Path) -> Any:
    """The data of a YAML file, refusing one that is missing, not UTF-8, or malformed.

    Raises:
        ConfigError: ``<path>: no such file``, ``<path>: not UTF-8 text: ...``, malformed
            YAML or a duplicate key (`parse_yaml`).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}: not UTF-8 text: byte 0x{raw[exc.start]:02x} on line {line} "
                          "(save the file as UTF-8)") from None
    return parse_yaml(text, str(path))


# --- Errors ----------------------------------------------------------------------------


class Where:
    """Where a value sits: the file and the dotted field, for hand-made error messages."""

    def __init__(self, file: str | None, field: str = ""):
        self.file = file
        self.field = field

    def __getitem__(self, key) -> Where:
        key = str(key)
        return Where(self.file, f"{self.field}.{key}" if self.field else key)

    def error(self, reason: str) -> ConfigError:
        """``<file>: <field>: <reason>`` (``(top level)`` for the file itself)."""
        where = self.field or "(top level)"
        return ConfigError(f"{self.file}: {where}: {reason}" if self.file else f"{where}: {reason}")


class Invalid(ValueError):
    """A validator's complaint about `loc` (a path below the value it validates).

    Args:
        reason: what is wrong, in words (the message's last part).
        *loc: field names or list indices below the validated value.
    """

    def __init__(self, reason: str, *loc: str | int):
        super().__init__(reason)
        self.reason = reason
        self.loc = tuple(loc)


def did_you_mean(key: str, allowed: Sequence[str]) -> str:
    """`` did you mean 'x'?`` for the closest allowed name, or '' when none is close."""
    close = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.6)
    return f" did you mean {close[0]!r}?" if close else ""


def _show(x: Any) -> str:
    return f"{type(x).__name__} {x!r}"


def _num(x: Any) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _reason(err: Mapping[str, Any]) -> tuple[tuple, str]:
    """(extra loc, reason) of one pydantic error, in this project's words."""
    t, ctx, got = err["type"], err.get("ctx") or {}, err.get("input")
    if t in ("value_error", "assertion_error"):
        exc = ctx.get("error")
        if isinstance(exc, Invalid):
            return exc.loc, exc.reason
        return (), str(exc) if exc is not None else err["msg"]
    if t == "missing":
        return (), "required"
    if t == "extra_forbidden":
        return (), "unknown key"
    if t in ("model_type", "model_attributes_type", "dict_type", "dataclass_type"):
        return (), f"expected a mapping, got {_show(got)}"
    if t in ("list_type", "tuple_type"):
        return (), f"expected a list, got {_show(got)}"
    if t in ("int_type", "int_parsing", "int_from_float"):
        return (), f"expected an integer, got {_show(got)}"
    if t in ("float_type", "float_parsing"):
        return (), f"expected a number, got {_show(got)}"
    if t in ("bool_type", "bool_parsing"):
        return (), f"expected true or false, got {got!r}"
    if t in ("string_type",):
        return (), f"expected a string, got {_show(got)}"
    if t == "literal_error":
        choices = str(ctx.get("expected", "")).replace("'", "").replace(" or ", ", ")
        return (), f"must be one of {choices}; got {got!r}"
    if t == "union_tag_not_found":
        return (), f"expected a name or a mapping, got {_show(got)}"
    if t == "union_tag_invalid":
        # Tags are "<key>:<value>" (`qbjax.study.distribution`): the key names the field.
        key, _, tag = str(ctx.get("tag", "")).partition(":")
        tags = [x.strip().strip("'").partition(":")[2]
                for x in str(ctx.get("expected_tags", "")).split(",")]
        tags = ", ".join(x for x in tags if x not in ("number", "name", "missing"))
        if tag == "missing":
            if key == "dist":
                return (), f"a distribution needs `dist:` (one of {tags})"
            return (key,), f"required: one of {tags}"
        return (key,), f"must be one of {tags}; got {tag!r}"
    bounds = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
              "less_than_equal": "<="}
    if t in bounds:
        lim = next(iter(ctx.values()))
        return (), f"must be {bounds[t]} {_num(lim)}, got {_num(got)}"
    if t == "too_short":
        return (), f"expected at least {ctx.get('min_length')} items, got {len(got)}"
    if t == "too_long":
        return (), f"expected at most {ctx.get('max_length')} items, got {len(got)}"
    if t == "finite_number":
        return (), f"must be a finite number, got {got}"
    return (), err["msg"]


def _loc_part(p) -> str | None:
    """A pydantic location element as a field name (None: a union's tag or a wrapper)."""
    if isinstance(p, int):
        return str(p)
    return None if ":" in p or "[" in p else p


def config_error(exc: ValidationError, file: str | None, *, prefix: Sequence[str] = (),
                 overrides: Mapping[str, Any] | None = None) -> ConfigError:
    """A pydantic `ValidationError` as one `ConfigError`: ``<file>: <dotted.field>: reason``.

    The first error is named (a file is fixed one error at a time); how many more there are
    is appended.

    Args:
        exc: the error.
        file: the file that was validated (None: just the field).
        prefix: the fields above the validated value (when a section is validated alone).
        overrides: ``--set`` values applied before validation: an error in an overridden
            field then names its ``--set`` (`blame_override`).
    """
    errs = exc.errors()
    err = errs[0]
    extra, reason = _reason(err)
    loc = [str(p) for p in prefix]
    loc += [q for q in (_loc_part(p) for p in err["loc"]) if q is not None]
    loc += [str(p) for p in extra]
    if len(errs) > 1:
        reason += f" (and {len(errs) - 1} more error{'s' if len(errs) > 2 else ''})"
    out = Where(file, ".".join(loc)).error(reason)
    return blame_override(out, overrides, file) if overrides else out


def validate(model: Any, data: Any, *, file: str | None = None,
             prefix: Sequence[str] = (), overrides: Mapping[str, Any] | None = None,
             context: Mapping[str, Any] | None = None):
    """``model.model_validate(data)``, with its errors as `ConfigError` (`config_error`).

    Args:
        model: the schema: a `Schema` subclass, a `section` dataclass or any type pydantic
            validates (through a `TypeAdapter`).
        data: the plain data (from `load_yaml`).
        file, prefix, overrides: as in `config_error`.
        context: pydantic validation context (validators read it from ``info.context``).
    """
    try:
        if isinstance(model, type) and issubclass(model, BaseModel):
            return model.model_validate(data, context=dict(context or {}))
        return TypeAdapter(model).validate_python(data, context=dict(context or {}))
    except ValidationError as exc:
        raise config_error(exc, file, prefix=prefix, overrides=overrides) from None


# --- Numbers ---------------------------------------------------------------------------


def _to_number(v: Any, *, finite_only: bool) -> float:
    if isinstance(v, str) and _FLOAT_RE.match(v.strip()):
        v = float(v)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise Invalid(f"expected a number, got {_show(v)}")
    v = float(v)
    if math.isnan(v):
        raise Invalid("must be a number, got NaN")
    if finite_only and math.isinf(v):
        raise Invalid(f"must be a finite number, got {v}")
    return v


def _to_int(v: Any, *, hi: int | None = None, what: str = "") -> int:
    if isinstance(v, str) and _FLOAT_RE.match(v.strip()):
        v = float(v)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise Invalid(f"expected an integer, got {_show(v)}")
    if isinstance(v, float):
        if not math.isfinite(v) or not v.is_integer():
            raise Invalid(f"expected an integer, got {v!r}")
        if hi is not None and v > hi:  # before int(): 1e30 is no count
            raise Invalid(f"at most {hi:,} {what}, got {v:g}")
        v = int(v)
    if hi is not None and v > hi:
        raise Invalid(f"at most {hi:,} {what}, got {v:,}")
    return v


Number = Annotated[float, BeforeValidator(functools.partial(_to_number, finite_only=False))]
"""A number, possibly infinite (never NaN or a boolean)."""

Finite = Annotated[float, BeforeValidator(functools.partial(_to_number, finite_only=True))]
"""A finite number (``.inf`` and ``.nan`` refused with the field named)."""

Integer = Annotated[int, BeforeValidator(_to_int)]
"""An integer (``3.0`` and ``"3"`` accepted, ``3.5`` and booleans refused)."""


def finite(*, gt: float | None = None, ge: float | None = None, lt: float | None = None,
           le: float | None = None):
    """A `Finite` number type with bounds (``finite(gt=0)``: positive)."""
    # The bounds sit on the inner type (before the validator) so that the JSON Schema
    # states them as minimum / maximum.
    return Annotated[float, Field(gt=gt, ge=ge, lt=lt, le=le),
                     BeforeValidator(functools.partial(_to_number, finite_only=True))]


def integer(*, ge: int | None = None, le: int | None = None):
    """An `Integer` type with bounds."""
    return Annotated[int, Field(ge=ge, le=le), BeforeValidator(_to_int)]


def count(hi: int, what: str, *, ge: int = 0):
    """An integer type in ``[ge, hi]``: a count such as rollouts, whose absurd values (``1e30``)
    are refused as ``at most <hi> <what>``."""
    return Annotated[int, Field(ge=ge, le=hi),
                     BeforeValidator(functools.partial(_to_int, hi=hi, what=what))]


def _to_bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise Invalid(f"expected true or false, got {v!r}")
    return v


def _to_str(v: Any) -> str:
    if not isinstance(v, str):
        raise Invalid(f"expected a string, got {_show(v)}")
    return v


Bool = Annotated[bool, BeforeValidator(_to_bool)]
"""``true`` or ``false`` (YAML's booleans; ``"yes"``, 1 refused)."""

String = Annotated[str, BeforeValidator(_to_str)]
"""A string (a number is not silently turned into one)."""


def _to_study_ref(v: Any) -> Any:
    if not isinstance(v, str | dict):
        raise Invalid(f"expected a file name or a mapping, got {v!r}")
    return v


StudyRef = Annotated[Any, BeforeValidator(_to_study_ref,
                                          json_schema_input_type=str | dict[str, Any])]
"""The ``study:`` of a tuning or calibration file: a study file's name (relative to the file
naming it) or the study inline; checked as a study by `qbjax.study` afterwards."""


# --- The base model --------------------------------------------------------------------


def _known_keys(data: Any, allowed: Sequence[str]) -> Any:
    """`data` as a mapping whose keys are all in `allowed` (else `Invalid`, with a suggestion)."""
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise Invalid(f"expected a mapping, got {_show(data)}")
    for k in data:
        if not isinstance(k, str):
            raise Invalid(f"keys must be strings, got {k!r}")
        if k not in allowed:
            hint = did_you_mean(k, allowed)
            raise Invalid(f"unknown key;{hint or ''} allowed: {', '.join(allowed)}", k)
    return data


class Schema(BaseModel):
    """Base of every config section: frozen, unknown keys refused with a suggestion.

    A subclass lists its fields with types and defaults (stated once, here), each with a
    docstring (the JSON Schema's description, what an editor shows); a
    ``model_validator(mode="after")`` checks rules across fields and raises `Invalid` to
    name the field at fault.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True,
                              use_attribute_docstrings=True)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, BaseModel):
            return data
        allowed = [*cls.model_fields, *(f.alias for f in cls.model_fields.values() if f.alias)]
        return _known_keys(data, allowed)

    def given(self) -> dict[str, Any]:
        """The fields the file gave (not the defaults), as attributes."""
        return {k: getattr(self, k) for k in self.model_fields_set}


section = functools.partial(pydantic.dataclasses.dataclass, frozen=True,
                            config=ConfigDict(extra="forbid", use_attribute_docstrings=True))
"""Decorator of a config section that is also a plain frozen dataclass (``dataclasses.replace``
and ``asdict`` work): a pydantic dataclass validated as `Schema` is. Subclass `Section`."""


@section
class Section:
    """Base of `section` dataclasses: unknown keys refused with a suggestion."""

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        names = [f.name for f in dataclasses.fields(cls)]
        if isinstance(data, ArgsKwargs):  # built in Python: Section(duration=2.0)
            _known_keys(data.kwargs or {}, names)
            return data
        if dataclasses.is_dataclass(data) and not isinstance(data, Mapping):
            return data
        return _known_keys(data, names)


# --- --set overrides -------------------------------------------------------------------


def parse_overrides(sets) -> dict[str, Any]:
    """``--set key.path=value`` strings (or a mapping) as ``{dotted key: value}``.

    Values are parsed as YAML (``0.3`` a number, ``[1, 2]`` a list, ``{dist: uniform, ...}``
    a mapping, ``null`` None, anything else a string).
    """
    if sets is None:
        return {}
    if isinstance(sets, Mapping):
        items = list(sets.items())
    else:
        items = []
        for text in sets:
            key, eq, value = str(text).partition("=")
            if not eq or not key.strip():
                raise ConfigError(f"--set {text}: expected key.path=value, e.g. seed=7 or "
                                  "fault.magnitude=0.3")
            try:
                items.append((key.strip(), parse_yaml(value)))
            except ConfigError as exc:
                raise ConfigError(f"--set {key.strip()}: value is not YAML: {exc}") from None
    out = {}
    for key, value in items:
        if not isinstance(key, str) or not key or any(not p for p in key.split(".")):
            raise ConfigError(f"--set {key!r}: expected a dotted key such as sim.duration")
        out[key] = value
    return out


def apply_overrides(raw: Mapping[str, Any] | None, overrides: Mapping[str, Any]) -> dict:
    """A deep copy of the plain config `raw` with each dotted key set to its value.

    Missing mappings on the way are created; a list is indexed by an integer part
    (``controllers.0.gains``). Validation is left to the schema, so an override is
    checked exactly as the same value in the file.
    """
    data = copy.deepcopy(dict(raw or {}))
    for key, value in overrides.items():
        parts = key.split(".")
        node: Any = data
        for i, part in enumerate(parts[:-1]):
            where = ".".join(parts[: i + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    parent = where.rpartition(".")[0] or "the top level"
                    raise ConfigError(f"--set {key}: {parent} is a list of {len(node)}; "
                                      "index it by 0..n-1")
                nxt = node[int(part)]
                if isinstance(nxt, str) and parts[i + 1] in ("name", "label", "gains"):
                    nxt = node[int(part)] = {"name": nxt}  # `- smc` as {name: smc}
            elif isinstance(node, Mapping):
                if node.get(part) is None:
                    node[part] = {}
                nxt = node[part]
            else:
                raise ConfigError(f"--set {key}: {'.'.join(parts[:i])} is "
                                  f"{type(node).__name__} {node!r}, not a mapping")
            node = nxt
        last = parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise ConfigError(f"--set {key}: index {last!r} of a list of {len(node)}")
            node[int(last)] = value
        elif isinstance(node, Mapping):
            node[last] = value
        else:
            raise ConfigError(f"--set {key}: {'.'.join(parts[:-1])} is "
                              f"{type(node).__name__} {node!r}, not a mapping")
    return data


def blame_override(exc: ConfigError, overrides: Mapping[str, Any] | None,
                   file: str | None) -> ConfigError:
    """An error about an overridden field, reworded to name the ``--set`` that caused it."""
    msg = str(exc)
    body = msg[len(f"{file}: "):] if file and msg.startswith(f"{file}: ") else msg
    for key in sorted(overrides or {}, key=len, reverse=True):
        if body == key or body.startswith(key + ":") or body.startswith(key + "."):
            return ConfigError(f"--set {key}={overrides[key]!r}: {body}")
    return exc
