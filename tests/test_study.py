"""The study schema: bad input refused end to end (exit code 2, nothing written), the JSON
Schema checked by an independent validator, the resolved study's derived settings."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import yaml

from qbjax.cli.main import main
from qbjax.cli.schema import SCHEMAS, schema
from qbjax.errors import ConfigError
from qbjax.study import load_study, parse_study

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
OK = "controllers: [smc]\nrollouts: 4\nsim: {duration: 2.0}\n"

# (case, file bytes, field the message names, words of the reason, the same file mended)
BAD = [
    ("not UTF-8", "name: caf\u00e9\ncontrollers: [smc]\n".encode("latin-1"),
     "", "not UTF-8 text: byte 0xe9 on line 1", "name: cafe\ncontrollers: [smc]\n"),
    ("infinite duration", b"controllers: [smc]\nsim: {duration: .inf}\n",
     "sim.duration", "must be a finite number, got inf", OK),
    ("infinite rate", b"controllers: [smc]\nsim: {physics_rate: .inf}\n",
     "sim.physics_rate", "must be a finite number, got inf", OK),
    ("duplicate key", b"controllers: [smc]\nsim:\n  duration: 2.0\n  duration: 4.0\n",
     "sim.duration", "duplicate key 'duration' (line 3 and line 4", OK),
    ("absurd rollouts", b"controllers: [smc]\nrollouts: 1e30\n",
     "rollouts", "at most 100,000,000 rollouts per controller, got 1e+30", OK),
    ("unknown key", b"controllers: [smc]\nrolouts: 5\n",
     "rolouts", "unknown key; did you mean 'rollouts'?", OK),
]


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    """Every bad file through `python -m qbjax.cli.main sweep BAD --out OUT`, in parallel."""
    root = tmp_path_factory.mktemp("bad")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get(
        "PYTHONPATH", "")])}
    procs = {}
    for i, (case, data, *_rest) in enumerate(BAD):
        path, out = root / f"bad{i}.yaml", root / f"out{i}"
        path.write_bytes(data)
        procs[case] = (path, out, subprocess.Popen(
            [sys.executable, "-m", "qbjax.cli.main", "sweep", str(path), "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=root))
    runs = {case: (path, out, p.wait(timeout=300), p.stderr.read())
            for case, (path, out, p) in procs.items()}
    for _, _, p in procs.values():
        p.stdout.close()
        p.stderr.close()
    return runs


@pytest.mark.parametrize("case,data,field,reason,mended", BAD, ids=[b[0] for b in BAD])
def test_bad_input_exits_2_naming_file_and_field_and_writes_nothing(cli_runs, tmp_path, case,
                                                                    data, field, reason,
                                                                    mended):
    path, out, rc, err = cli_runs[case]
    assert rc == 2, err
    head = f"qbjax sweep: error: {path}: " + (f"{field}: " if field else "")
    assert err.startswith(head), err
    assert reason in err, err
    assert "Traceback" not in err
    assert not out.exists()
    # The same file with that one thing mended loads: the error was about that thing.
    good = tmp_path / "good.yaml"
    good.write_text(mended)
    load_study(good)


@pytest.mark.parametrize("data,message", [
    ({"controllers": ["smc"], "fault": {"rotor": 4, "magnitude": 0.1, "onset": float("nan")}},
     "s.yaml: fault.onset: must be a number, got NaN"),
    ({"controllers": ["smc"], "noise": {"delay": float("inf")}},
     "s.yaml: noise.delay: must be a finite number"),
    ({"controllers": ["smc"], "uncertainty": {"m": {"dist": "uniform", "low": 0.9,
                                                    "high": float("inf")}}},
     "s.yaml: uncertainty.m.high: must be a finite number"),
    ({"controllers": ["smc"], "sim": {"duraton": 3}},
     "s.yaml: sim.duraton: unknown key; did you mean 'duration'?"),
    ({"controllers": ["smc"], "uncertainty": {"mass": {"dist": "uniform", "pct": 1}}},
     "s.yaml: uncertainty.mass: unknown key"),
    ({"controllers": ["smc"], "uncertainty": {"m": {"dist": "uniform", "pcd": 1}}},
     "s.yaml: uncertainty.m.pcd: unknown key; did you mean 'pct'?"),
    ({"controllers": ["smc"], "uncertainty": {"m": {"pct": 1}}},
     "s.yaml: uncertainty.m: a distribution needs `dist:`"),
    ({"controllers": ["smc"], "record": {"rollouts": 10**6}},
     "s.yaml: record.rollouts: at most 1,000 recorded rollouts"),
    ({"controllers": ["smc"], "execution": {"chunk": 1e30}},
     "s.yaml: execution.chunk: at most 100,000,000 rollouts per chunk"),
    ({"controllers": ["smc"], "disturbance": {"wind_x": {"dist": "uniform", "pct": 5}}},
     "s.yaml: disturbance.wind_x.pct: pct (relative to the nominal value) is only for "
     "uncertainty"),
    ({"controllers": ["smc"], "initial": {"x": {"dist": "identified"}}},
     "s.yaml: initial.x.dist: identified spreads exist for"),
    ({"controllers": ["smc"], "noise": {"z": {"bias": {"dist": "normal", "pct": 5}}}},
     "s.yaml: noise.z.bias.pct: pct"),
    ({"controllers": ["smc"], "reference": {"radius": 1}},
     "s.yaml: reference.kind: required: one of square, circle"),
])
def test_more_bad_values_are_named(data, message):
    with pytest.raises(ConfigError) as exc:
        parse_study(data, file="s.yaml")
    assert str(exc.value).startswith(message), str(exc.value)


def test_an_override_that_is_not_finite_names_its_set(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text(OK)
    with pytest.raises(ConfigError, match=r"^--set sim.duration=inf: sim.duration: must be a "
                                          "finite number"):
        load_study(p, overrides=["sim.duration=.inf"])
    assert load_study(p, overrides=["sim.duration=4"]).sim.duration == 4.0


@pytest.fixture(scope="module")
def study_schema():
    """A validator of the study file's JSON Schema (the schema itself checked once)."""
    s = schema("study")
    jsonschema.Draft202012Validator.check_schema(s)
    return jsonschema.Draft202012Validator(s)


@pytest.mark.parametrize("name", ["fault15", "nominal", "noise", "envelope"])
def test_shipped_studies_satisfy_the_json_schema(study_schema, name):
    data = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    study_schema.validate(data)


@pytest.mark.parametrize("change", [
    {"rolouts": 5},
    {"sim": {"duration": -1}},
    {"sim": {"drag": "yes"}},
    {"rollouts": 10**9},
    {"fault": {"rotor": 5, "magnitude": 0.1, "onset": 1.0}},
    {"uncertainty": {"m": {"dist": "cauchy"}}},
    {"uncertainty": {"m": {"dist": "uniform", "lo": 1}}},
    {"noise": {"x": {"sigma": 0.1, "bais": 0.0}}},
])
def test_the_json_schema_refuses_what_the_loader_refuses(study_schema, change):
    data = {"controllers": ["smc"], **change}
    with pytest.raises(ConfigError):
        parse_study(data)
    with pytest.raises(jsonschema.ValidationError):
        study_schema.validate(data)


@pytest.mark.parametrize("kind", sorted(SCHEMAS))
def test_every_config_kind_has_a_valid_json_schema(kind):
    pytest.importorskip(SCHEMAS[kind].partition(":")[0])
    s = schema(kind)
    jsonschema.Draft202012Validator.check_schema(s)
    assert s["type"] == "object" and s["additionalProperties"] is False


def test_cli_schema_writes_the_schema(tmp_path, capsys):
    out = tmp_path / "s" / "study.schema.json"
    assert main(["schema", "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == schema("study")
    assert capsys.readouterr().out == f"wrote {out}\n"
    assert main(["schema"]) == 0
    assert json.loads(capsys.readouterr().out) == schema("study")


def test_sim_config_is_built_from_the_sim_section():
    import math

    from qbjax.core.trajectories import Circle

    s = parse_study({"controllers": ["smc"], "sim": {"duration": 40.0, "physics_rate": 800,
                                                     "control_rate": 200, "tilt_crash": 45},
                     "noise": {"preset": "default", "delay": {"dist": "uniform", "low": 0,
                                                              "high": 0.02}},
                     "reference": {"kind": "circle", "radius": 0.5, "laps": 0.4}})
    c = s.sim_config(record_every=4)
    assert (c.dt, c.substeps, c.record_every) == (1 / 800, 4, 4)
    assert c.max_delay == 4 and c.noise is True  # 0.02 s of delay at 200 Hz
    assert c.tilt_crash == pytest.approx(math.radians(45))
    assert isinstance(c.square, Circle) and c.square.duration == 40.0


def test_resolved_once_and_frozen():
    s = parse_study({"controllers": ["smc"]})
    a, b = s.resolved(), s.resolved()
    assert a == b and a is not b  # callers get their own copy of one computed form
    assert s._plain is s._plain
    a["seed"] = 99
    assert s.resolved()["seed"] == 0
    with pytest.raises(Exception, match="frozen|cannot assign"):
        s.sim.duration = 3.0
