"""Study configs: validation errors name file, field and reason; defaults; resolved form."""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from qbjax.cli.main import main
from qbjax.core.controllers import REGISTRY, get_controller
from qbjax.core.params import IDENTIFIED, Params
from qbjax.errors import ConfigError
from qbjax.study import (
    DEFAULT_GAINS_DIR,
    load_gains,
    load_study,
    parse_study,
    save_gains,
    study_hashes,
    study_to_dict,
)

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
GOOD = {
    "name": "tiny",
    "controllers": ["smc"],
    "rollouts": 4,
    "sim": {"duration": 2.0},
    "uncertainty": {"m": {"dist": "uniform", "pct": 10}},
    "noise": {"preset": "default"},
    "fault": {"rotor": 4, "magnitude": 0.15, "onset": 1.0},
}


def write(tmp_path, data, name="study.yaml") -> Path:
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def with_(**changes):
    d = yaml.safe_load(yaml.safe_dump(GOOD))
    for path, value in changes.items():
        keys = path.split("__")
        node = d
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return d


BAD = [
    # (case, study, field named in the error, words of the reason)
    ("unknown key", with_(rollout=5), "rollout", "unknown key"),
    ("unknown nested key", with_(sim__duraton=3.0), "sim.duraton", "unknown key"),
    ("unknown parameter", with_(uncertainty__mass={"dist": "uniform", "pct": 1}),
     "uncertainty.mass", "unknown key"),
    ("wrong type", with_(rollouts="many"), "rollouts", "expected an integer"),
    ("wrong nested type", with_(sim__drag="yes"), "sim.drag", "true or false"),
    ("negative sigma", with_(noise__z={"sigma": -0.01}), "noise.z.sigma", "must lie in [0"),
    ("k > 1", with_(fault__magnitude=1.2), "fault.magnitude", "must lie in [0.0, 1.0]"),
    ("k > 1 in a distribution", with_(fault__magnitude={"dist": "uniform", "low": 0.5,
                                                        "high": 1.5}),
     "fault.magnitude", "reaches [0.5, 1.5]"),
    ("onset after the end", with_(fault__onset=30.0), "fault.onset", "within the flight"),
    ("unknown controller", with_(controllers=["smc", "lqr"]), "controllers.1.name",
     "unknown controller 'lqr'"),
    ("negative pct", with_(uncertainty__m={"dist": "uniform", "pct": -5}),
     "uncertainty.m.pct", "must be >= 0"),
    ("unknown distribution", with_(uncertainty__m={"dist": "cauchy"}), "uncertainty.m.dist",
     "must be one of"),
    ("rotor 5", with_(fault__rotor=5), "fault.rotor", "must be <= 4"),
    ("unbounded delay", with_(noise__delay={"dist": "normal", "mean": 0.01, "std": 0.01}),
     "noise.delay", "bounded"),
    ("record step", with_(record={"rollouts": 2, "every": 0.0123}), "record.every",
     "whole number of control periods"),
    ("duration", with_(sim__duration=2.0001), "sim.duration", "whole number"),
    ("group column", with_(groups=[{"by": "fault_size"}]), "groups.0.by", "must be one of"),
    ("group by value", with_(groups=[{"by": "p_m"}]), "groups.0.bins", "takes bin edges"),
    ("knowledge on smc", with_(controllers=[{"name": "smc", "knowledge": "oracle"}]),
     "controllers.0.knowledge", "only the aftc"),
    ("duplicate labels", with_(controllers=["smc", "smc"]), "controllers", "unique"),
    ("baseline", with_(stats={"baseline": "flc"}), "stats.baseline", "must be one of"),
    ("identified where none", with_(uncertainty__m={"dist": "identified"}),
     "uncertainty.m.dist", "identified spreads exist for"),
    ("mass reaching zero", with_(uncertainty__m={"dist": "uniform", "low": 0.0, "high": 2.0}),
     "uncertainty.m", "must stay > 0"),
]


@pytest.mark.parametrize("case,data,field,reason", BAD, ids=[b[0] for b in BAD])
def test_bad_config_names_file_field_and_reason(tmp_path, case, data, field, reason):
    p = write(tmp_path, data)
    with pytest.raises(ConfigError) as exc:
        load_study(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {field}: "), msg
    assert reason in msg, msg


def test_malformed_yaml_and_missing_file(tmp_path):
    p = write(tmp_path, "controllers: [smc\nrollouts: 3\n")
    with pytest.raises(ConfigError, match=rf"^{p}: malformed YAML: line \d+, column \d+"):
        load_study(p)
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match=rf"^{missing}: no such file"):
        load_study(missing)


@pytest.mark.parametrize("case", ["unknown key", "negative sigma", "k > 1", "onset after the end",
                                  "unknown controller", "malformed", "missing"])
def test_cli_bad_config_exits_nonzero_and_writes_nothing(tmp_path, capsys, case):
    if case == "malformed":
        p = write(tmp_path, "controllers: [smc\n")
    elif case == "missing":
        p = tmp_path / "missing.yaml"
    else:
        p = write(tmp_path, next(b[1] for b in BAD if b[0] == case))
    out = tmp_path / "results"
    before = sorted(tmp_path.iterdir())
    assert main(["sweep", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"qbjax sweep: error: {p}: ")
    assert not out.exists()
    assert sorted(tmp_path.iterdir()) == before


def test_defaults_live_in_code(tmp_path):
    s = load_study(write(tmp_path, {"controllers": ["smc"]}, "minimal.yaml"))
    assert s.name == "minimal" and s.seed == 0 and s.rollouts == 100
    assert s.sim.duration == 84.0 and s.sim.dt == 0.0025 and s.sim.substeps == 2
    assert s.fault is None and s.uncertainty == {} and not s.noise.any_noise
    assert s.output == "results/minimal"
    assert s.success.crash_free and s.success.max_err is None


def test_relative_spreads_are_resolved_against_the_nominal_value():
    s = parse_study(with_(params={"m": 2.0}, uncertainty={
        "m": {"dist": "uniform", "pct": 10},
        "Jx": {"dist": "normal", "pct": 5},
        "Jz": {"dist": "truncnormal", "pct": 5, "clip": 3},
        "drag": {"dist": "uniform", "pct": 50},
    }))
    u = s.uncertainty
    assert (u["m"].low, u["m"].high) == pytest.approx((1.8, 2.2))
    assert (u["Jx"].mean, u["Jx"].std) == pytest.approx((0.03, 0.0015))
    assert (u["Jz"].low, u["Jz"].high) == pytest.approx((0.04 - 3 * 0.002, 0.04 + 3 * 0.002))
    for f in ("dx", "dy", "dz", "dtheta", "dphi", "dpsi"):
        assert (u[f].low, u[f].high) == pytest.approx((0.025, 0.075))
    assert s.nominal().m == 2.0


def test_identified_spread_uses_the_pooled_runs():
    s = parse_study(with_(uncertainty={"c": {"dist": "identified"},
                                       "Jx": {"dist": "identified", "scale": 0.5}}))
    for field, p, scale in (("c", "p10", 1.0), ("Jx", "p2", 0.5)):
        runs = np.concatenate([IDENTIFIED[p][ic]["runs"] for ic in ("IC1", "IC2", "IC3")])
        cv = runs.std(ddof=1) / abs(runs.mean())
        d = s.uncertainty[field]
        assert d.kind == "lognormal" and d.median == getattr(Params(), field)
        assert d.sigma == pytest.approx(scale * math.sqrt(math.log(1 + cv * cv)))
        assert d.clip == 2.0


def test_noise_groups_channels_and_preset():
    s = parse_study(with_(noise={"preset": "default", "scale": 2.0,
                                 "position": {"sigma": 0.01}, "z": {"sigma": 0.02},
                                 "attitude": {"bias": {"dist": "normal", "mean": 0,
                                                       "std": 0.01}},
                                 "delay": 0.01}))
    ch = s.noise.channels
    assert ch["x"].sigma.value == 0.01 and ch["z"].sigma.value == 0.02  # channel beats group
    assert ch["thetad"].sigma.value == pytest.approx(0.04)  # default 0.02 rad/s, scaled 2x
    assert ch["phi"].bias.kind == "normal" and ch["x"].bias.value == 0.0
    assert s.noise.delay.value == 0.01


def test_knowledge_maps_to_the_aftc_variants():
    s = parse_study(with_(controllers=[{"name": "aftc", "knowledge": "oracle"},
                                       {"name": "aftc", "knowledge": "fdd"}]),
                    check_registry=False)
    assert [(c.label, c.name) for c in s.controllers] == [("aftc_oracle", "aftc_oracle"),
                                                          ("aftc", "aftc")]


def test_yaml_number_strings_are_numbers(tmp_path):
    # YAML 1.1 reads 1e-3 (no dot) as a string; it is accepted as the number it spells.
    p = write(tmp_path, "controllers: [smc]\nuncertainty:\n  Jr: {dist: uniform, low: 1e-5,"
                        " high: 5e-5}\n")
    d = load_study(p).uncertainty["Jr"]
    assert (d.low, d.high) == (1e-5, 5e-5)


def test_resolved_config_round_trips(tmp_path):
    s = parse_study(with_(
        uncertainty={"m": {"dist": "uniform", "pct": 10}, "c": {"dist": "identified"},
                     "drag": {"dist": "normal", "pct": 20}},
        disturbance={"gyro_mean": {"dist": "uniform", "low": -50, "high": 50}},
        initial={"x": {"dist": "choice", "values": [-0.1, 0.1]}},
        fault={"rotor": "random", "magnitude": {"dist": "uniform", "low": 0, "high": 0.6},
               "onset": {"dist": "uniform", "low": 0.5, "high": 1.5},
               "shape": ["abrupt", "incipient"], "probability": 0.5},
        groups=[{"by": "fault_k", "bins": [0, 0.3, 0.6]},
                {"by": ["fault_k", "fault_rotor"], "bins": [[0, 0.6], None]}],
    ))
    r = study_to_dict(s)
    p = write(tmp_path, r, "resolved.yaml")
    s2 = load_study(p)
    assert study_to_dict(s2) == r
    gains = {"smc": get_controller("smc").default_gains()}
    assert study_hashes(s2, gains) == study_hashes(s, gains)


def test_hashes_ignore_execution_and_follow_what_is_flown():
    gains = {"smc": get_controller("smc").default_gains()}
    base = study_hashes(parse_study(GOOD), gains)
    assert study_hashes(parse_study(with_(execution={"chunk": 7}), output="elsewhere"),
                        gains) == base
    assert study_hashes(parse_study(with_(seed=1)), gains)["scenario"] != base["scenario"]
    # Success criteria change the summary, not the flown parts.
    h = study_hashes(parse_study(with_(success={"max_err": 0.3})), gains)
    assert h["scenario"] == base["scenario"] and h["config"] != base["config"]
    g2 = {"smc": get_controller("smc").default_gains().__class__(
        **{k: v * 1.1 for k, v in vars(gains["smc"]).items()})}
    assert study_hashes(parse_study(GOOD), g2)["scenario"] != base["scenario"]


def test_overrides_of_n_and_out(tmp_path):
    s = load_study(write(tmp_path, with_(record={"rollouts": 20})), rollouts=3,
                   output=tmp_path / "o")
    assert s.rollouts == 3 and s.output == str(tmp_path / "o")
    assert s.record.rollouts == 3  # never more traces than rollouts
    with pytest.raises(ConfigError, match="--n: must be >= 1"):
        load_study(write(tmp_path, GOOD), rollouts=0)


def test_gains_round_trip_partial_files_and_errors(tmp_path):
    g = get_controller("smc").default_gains()
    g2 = g.__class__(lam=g.lam * 2, kp=g.kp, ks=g.ks, delta=g.delta)
    p = save_gains("smc", g2, tmp_path / "smc.yaml", meta={"objective": "rmse"})
    data = yaml.safe_load(p.read_text())
    assert data["meta"] == {"controller": "smc", "objective": "rmse"}
    assert data["lam"] == np.asarray(g2.lam).tolist()
    back = load_gains("smc", p)
    np.testing.assert_array_equal(np.asarray(back.lam), np.asarray(g2.lam))
    # A file holding only some fields keeps the defaults for the others.
    part = write(tmp_path, {"kp": [1, 1, 1, 1, 1, 1]}, "part.yaml")
    got = load_gains("smc", part)
    np.testing.assert_array_equal(np.asarray(got.kp), np.ones(6))
    np.testing.assert_array_equal(np.asarray(got.lam), np.asarray(g.lam))
    with pytest.raises(ConfigError, match=r"bad.yaml: gamma: unknown key"):
        load_gains("smc", write(tmp_path, {"gamma": [1]}, "bad.yaml"))
    with pytest.raises(ConfigError, match=r"shape.yaml: kp: shape \(3,\), expected \(6,\)"):
        load_gains("smc", write(tmp_path, {"kp": [1, 2, 3]}, "shape.yaml"))
    with pytest.raises(ConfigError, match="these gains are for 'bsc'"):
        load_gains("smc", write(tmp_path, {"meta": {"controller": "bsc"}}, "other.yaml"))
    # No file in the gains folder: the controller's defaults.
    empty = tmp_path / "none"
    empty.mkdir()
    d = load_gains("smc", gains_dir=empty)
    np.testing.assert_array_equal(np.asarray(d.lam), np.asarray(g.lam))


def test_study_finds_tuned_gains_in_its_gains_dir(tmp_path):
    (tmp_path / "gains").mkdir()
    g = get_controller("smc").default_gains()
    save_gains("smc", g.__class__(lam=g.lam * 3, kp=g.kp, ks=g.ks, delta=g.delta),
               tmp_path / "gains" / "smc.yaml")
    s = load_study(write(tmp_path, GOOD))
    assert s.gains_path(s.controllers[0]) == tmp_path / "gains" / "smc.yaml"
    s_default = parse_study(GOOD, base=tmp_path / "elsewhere")
    assert Path(s_default.gains_dir) == DEFAULT_GAINS_DIR


@pytest.mark.parametrize("name", ["fault15", "nominal", "noise", "envelope"])
def test_shipped_studies_validate(name):
    s = load_study(CONFIGS / f"{name}.yaml", check_registry=False)
    assert s.name == name
    missing = [c.name for c in s.controllers if c.name not in REGISTRY]
    if not missing:
        load_study(CONFIGS / f"{name}.yaml")
    if name == "fault15":
        assert [c.name for c in s.controllers] == ["flc", "smc", "bsc", "pftc", "aftc"]
        f = s.fault
        assert f.rotor == (4,) and f.magnitude.value == 0.15 and f.onset.value == 20.0
        assert s.sim.altitude == 0.5 and s.noise.any_noise and s.uncertainty
    if name == "envelope":
        assert s.fault.rotor == (1, 2, 3, 4)
        assert s.fault.magnitude.support() == (0.0, 0.6)
        assert s.fault.onset.support() == (10.0, 70.0)
