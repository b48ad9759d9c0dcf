"""Study files: the schema, its validation kit, resolution and the scenarios they draw.

`qbjax.study.base` is the validation kit every config schema uses (YAML loading, the strict
base model, number types, error messages).
"""

from qbjax.study.base import (
    Bool,
    Finite,
    Integer,
    Invalid,
    Number,
    Schema,
    String,
    Where,
    apply_overrides,
    blame_override,
    config_error,
    count,
    did_you_mean,
    finite,
    load_yaml,
    parse_overrides,
    parse_yaml,
    validate,
)

__all__ = [
    "Bool", "Finite", "Integer", "Invalid", "Number", "Schema", "String", "Where",
    "apply_overrides", "blame_override", "config_error", "count", "did_you_mean", "finite",
    "load_yaml", "parse_overrides", "parse_yaml", "validate",
]
