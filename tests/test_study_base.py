"""The validation kit of every config file: YAML loading, the strict base model, numbers."""

from typing import Literal

import pytest
from pydantic import ValidationError, model_validator

from qbjax.errors import ConfigError
from qbjax.study.base import (
    Bool,
    Invalid,
    Schema,
    apply_overrides,
    count,
    did_you_mean,
    finite,
    load_yaml,
    parse_overrides,
    parse_yaml,
    validate,
)


class Sim(Schema):
    duration: finite(gt=0) = 84.0
    rate: finite(gt=0, le=1e5) = 400.0
    drag: Bool = True
    dtype: Literal["float32", "float64"] = "float32"


class Top(Schema):
    rollouts: count(10**8, "rollouts per controller", ge=1) = 100
    sim: Sim = Sim()
    low: finite() = 0.0
    high: finite() = 1.0

    @model_validator(mode="after")
    def _ordered(self):
        if self.high < self.low:
            raise Invalid(f"must be >= low ({self.low:g})", "high")
        return self


def err(data) -> str:
    with pytest.raises(ConfigError) as exc:
        validate(Top, data, file="f.yaml")
    return str(exc.value)


@pytest.mark.parametrize("data,message", [
    ({"rollout": 3}, "f.yaml: rollout: unknown key; did you mean 'rollouts'? allowed: "
                     "rollouts, sim, low, high"),
    ({"sim": {"duraton": 3}}, "f.yaml: sim.duraton: unknown key; did you mean 'duration'?"),
    ({"zzz": 3}, "f.yaml: zzz: unknown key; allowed: rollouts"),
    ({"rollouts": 1e30}, "f.yaml: rollouts: at most 100,000,000 rollouts per controller, "
                         "got 1e+30"),
    ({"rollouts": 10**9}, "f.yaml: rollouts: at most 100,000,000 rollouts per controller"),
    ({"rollouts": 0}, "f.yaml: rollouts: must be >= 1, got 0"),
    ({"rollouts": 2.5}, "f.yaml: rollouts: expected an integer, got 2.5"),
    ({"rollouts": True}, "f.yaml: rollouts: expected an integer, got bool True"),
    ({"rollouts": "many"}, "f.yaml: rollouts: expected an integer, got str 'many'"),
    ({"sim": {"duration": float("inf")}}, "f.yaml: sim.duration: must be a finite number, "
                                          "got inf"),
    ({"sim": {"rate": float("nan")}}, "f.yaml: sim.rate: must be a number, got NaN"),
    ({"sim": {"duration": 0}}, "f.yaml: sim.duration: must be > 0, got 0"),
    ({"sim": {"rate": 1e6}}, "f.yaml: sim.rate: must be <= 100000, got 1e+06"),
    ({"sim": {"drag": "yes"}}, "f.yaml: sim.drag: expected true or false, got 'yes'"),
    ({"sim": {"dtype": "f16"}}, "f.yaml: sim.dtype: must be one of float32, float64; "
                                "got 'f16'"),
    ({"sim": [1]}, "f.yaml: sim: expected a mapping, got list [1]"),
    ([1], "f.yaml: (top level): expected a mapping"),
    ({"low": 2.0}, "f.yaml: high: must be >= low (2)"),
])
def test_errors_name_file_field_and_reason(data, message):
    assert err(data).startswith(message)


def test_the_count_of_further_errors_is_stated():
    assert err({"rollouts": 0, "sim": {"drag": 1}}).endswith("(and 1 more error)")


def test_numbers_spelled_as_strings_are_numbers_and_defaults_hold():
    t = validate(Top, {"sim": {"duration": "1e-3"}, "rollouts": "3"}, file="f.yaml")
    assert t.sim.duration == 1e-3 and t.rollouts == 3 and t.sim.rate == 400.0
    assert t.given() == {"sim": t.sim, "rollouts": 3}
    with pytest.raises(ValidationError):  # frozen
        t.rollouts = 4


def test_yaml_reads_exponents_and_refuses_duplicates_at_any_depth(tmp_path):
    assert parse_yaml("a: 1e-3\nb: -2E+2\nc: '1e-3'\n") == {"a": 1e-3, "b": -200.0, "c": "1e-3"}
    with pytest.raises(ConfigError, match=r"^f.yaml: sim.duration: duplicate key 'duration' "
                                          r"\(line 2 and line 4"):
        parse_yaml("sim:\n  duration: 1\n  rate: 2\n  duration: 3\n", "f.yaml")
    with pytest.raises(ConfigError, match=r"^f.yaml: a.1.x: duplicate key 'x' \(line 3 and "
                                          r"line 4"):
        parse_yaml("a:\n- 1\n- {x: 1,\n   x: 2}\n", "f.yaml")
    with pytest.raises(ConfigError, match=r"^f.yaml: rollouts: duplicate key"):
        parse_yaml("rollouts: 1\nrollouts: 2\n", "f.yaml")
    assert parse_yaml("a: &x {b: 1}\nc:\n  <<: *x\n  d: 2\n") == {"a": {"b": 1},
                                                                  "c": {"b": 1, "d": 2}}


def test_yaml_file_that_is_not_utf8_or_malformed(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes("name: caf\u00e9\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=rf"^{p}: not UTF-8 text: byte 0xe9 on line 1"):
        load_yaml(p)
    q = tmp_path / "bad.yaml"
    q.write_text("a: [1\n")
    with pytest.raises(ConfigError, match=rf"^{q}: malformed YAML: line \d+, column \d+"):
        load_yaml(q)
    with pytest.raises(ConfigError, match=rf"^{tmp_path / 'no.yaml'}: no such file"):
        load_yaml(tmp_path / "no.yaml")


def test_did_you_mean():
    assert did_you_mean("duraton", ["duration", "drag"]) == " did you mean 'duration'?"
    assert did_you_mean("qqq", ["duration", "drag"]) == ""


def test_overrides_are_validated_as_the_file_and_blamed():
    ov = parse_overrides(["sim.duration=.inf", "rollouts=3"])
    data = apply_overrides({"sim": {"drag": True}}, ov)
    assert data == {"sim": {"drag": True, "duration": float("inf")}, "rollouts": 3}
    with pytest.raises(ConfigError, match=r"^--set sim.duration=inf: sim.duration: must be a "
                                          "finite number"):
        validate(Top, data, file="f.yaml", overrides=ov)
    with pytest.raises(ConfigError, match="expected key.path=value"):
        parse_overrides(["seed"])


def test_json_schema_states_bounds_and_closed_sections():
    s = Top.model_json_schema()
    assert s["additionalProperties"] is False
    r = s["properties"]["rollouts"]
    assert (r["type"], r["minimum"], r["maximum"]) == ("integer", 1, 10**8)
    sim = s["$defs"]["Sim"]["properties"]
    assert sim["duration"]["exclusiveMinimum"] == 0 and sim["drag"]["type"] == "boolean"
    assert sim["dtype"]["enum"] == ["float32", "float64"]
