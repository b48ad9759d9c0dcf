"""A controller of one's own (examples/mylab), --set overrides, and one CLI dialect.

The example package is imported from its folder (as ``PYTHONPATH=examples/mylab`` would),
not installed; its entry point is exercised through a stand-in for the installed
distributions' entry points.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "examples" / "mylab"))

from mylab import lqr  # noqa: E402

from qbjax.cli.main import main  # noqa: E402
from qbjax.core import controllers  # noqa: E402
from qbjax.errors import ConfigError  # noqa: E402
from qbjax.study import gains_to_data, load_gains, load_study, parse_study  # noqa: E402

LQR = "mylab.lqr:CONTROLLER"
FAULT15 = str(ROOT / "configs" / "fault15.yaml")
# fault15, tiny: two rollouts of a 10 s flight around a small circle, the fault at 3 s.
TINY = [
    "rollouts=2", "sim.duration=10.0", "fault.onset=3.0", "record.rollouts=0",
    "stats.bootstrap=100", f"controllers=[smc, {{name: '{LQR}'}}]",
    "reference={kind: circle, radius: 0.2, period: 6.0, laps: 1, start: 2.0, ramp: 0.5, "
    "takeoff: [0.2, 1.2], smooth: 0.2}",
]


def _sets(items):
    return [a for s in items for a in ("--set", s)]


# --- Resolving names ------------------------------------------------------------------------


def test_module_attribute_and_entry_point_name_the_same_controller(monkeypatch):
    assert controllers.get_controller(LQR) is lqr.CONTROLLER
    ep = importlib.metadata.EntryPoint(name="mylab_lqr", value=LQR,
                                       group=controllers.ENTRY_POINT_GROUP)
    monkeypatch.setattr(controllers, "_entry_points", lambda: {"mylab_lqr": ep})
    controllers._external.cache_clear()
    try:
        assert controllers.get_controller("mylab_lqr") is lqr.CONTROLLER
        assert "mylab_lqr" in controllers.names()
        study = parse_study({"controllers": ["smc", "mylab_lqr", {"name": LQR, "label": "mine"}]})
        assert [c.label for c in study.controllers] == ["smc", "mylab_lqr", "mine"]
        assert [c.name for c in study.controllers] == ["smc", "mylab_lqr", LQR]
    finally:
        controllers._external.cache_clear()
    # Without a label, module:attribute is labelled by the controller's own name.
    assert parse_study({"controllers": [LQR]}).controllers[0].label == "mylab_lqr"


class _NotGains:
    name = "bad"

    @staticmethod
    def default_gains():
        return {"k": 1.0}

    init_state = control = diagnostics = staticmethod(lambda *a: None)


BAD = _NotGains()


@pytest.mark.parametrize("name, match", [
    ("nosuchlab.lqr:CONTROLLER", "no module named 'nosuchlab'"),
    ("mylab.lqr:NOPE", "module mylab.lqr has no attribute 'NOPE'"),
    ("qbjax.core.params:Params", "is not a controller: .*lacks default_gains"),
    ("test_byo:BAD", "gains must be a dataclass"),
    ("pid", "unknown controller 'pid'"),
])
def test_bad_controller_names_are_config_errors_naming_file_and_field(name, match):
    sys.modules.setdefault("test_byo", sys.modules[__name__])
    with pytest.raises(ConfigError, match=match) as err:
        parse_study({"controllers": ["smc", {"name": name}]}, file="mystudy.yaml")
    assert str(err.value).startswith("mystudy.yaml: controllers.1.name: ")


def test_lqr_gains_solve_the_riccati_equation():
    """The closed-form feedback of the example is the LQR gain scipy's CARE solver gives for
    a double integrator with Q = diag(q_pos, q_vel), R = 1."""
    from scipy.linalg import solve_continuous_are

    g = lqr.default_gains()
    kp, kd = (np.asarray(v) for v in lqr.feedback(g))
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    for i in range(6):
        Q = np.diag([float(g.q_pos[i]), float(g.q_vel[i])])
        P = solve_continuous_are(A, B, Q, np.eye(1))
        K = (B.T @ P).ravel()
        np.testing.assert_allclose([kp[i], kd[i]], K, rtol=1e-5)


# --- Sweep, report and tune, end to end --------------------------------------------------------


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("byo") / "lqr_vs_smc"
    rc = main(["sweep", FAULT15, "--out", str(out), "--quiet", *_sets(TINY)])
    assert rc == 0
    return out


def test_own_controller_sweeps_against_smc_on_fault15(swept):
    import pandas as pd

    df = pd.read_parquet(swept / "rollouts.parquet")
    assert sorted(set(df["controller"])) == ["mylab_lqr", "smc"]
    assert not df["crashed"].any()
    # Both track the small circle through the 15 % rotor loss within a few centimetres.
    assert (df["max_err"] < 0.1).all(), df[["controller", "max_err"]]
    assert np.allclose(df["fault_k"], 0.15) and np.allclose(df["fault_onset"], 3.0)
    # Not the square: the thesis windows are empty, the whole flight is not.
    assert df["win_mean_5_15_x"].isna().all() and df["win_mean_overall_x"].notna().all()
    summary = pd.read_parquet(swept / "summary.parquet")
    assert set(summary["controller"]) == {"mylab_lqr", "smc"}
    # The gains it flew, saved beside the results, are the controller's defaults.
    flown = load_gains(LQR, swept / "gains" / "mylab_lqr.yaml")
    for k, v in gains_to_data(lqr.default_gains()).items():
        np.testing.assert_allclose(getattr(flown, k), v)
    # The resolved config repeats the study: same scenario hash, --set values included.
    man = json.loads((swept / "manifest.json").read_text())
    again = load_study(swept / "config.resolved.yaml")
    assert again.trajectory() == load_study(FAULT15, overrides=TINY).trajectory()
    assert again.fault.onset.value == 3.0 and again.rollouts == 2
    from qbjax.study import study_hashes

    gains = {c.label: load_gains(c.name, again.gains_path(c)) for c in again.controllers}
    assert study_hashes(again, gains)["scenario"] == man["scenario_hash"]


def test_manifest_traces_gains_command_and_host(swept):
    man = json.loads((swept / "manifest.json").read_text())
    by = {c["label"]: c for c in man["controllers"]}
    assert by["mylab_lqr"]["gains"] == "defaults" and by["mylab_lqr"]["name"] == LQR
    smc_file = ROOT / "configs" / "gains" / "smc.yaml"
    assert by["smc"]["gains"] == ("gains/smc.yaml" if smc_file.is_file() else "defaults")
    # The hash is of the values: equal values (any file layout) give the same hash.
    values = gains_to_data(load_gains("smc", swept / "gains" / "smc.yaml"))
    text = json.dumps(json.loads(json.dumps(values)), sort_keys=True)
    assert by["smc"]["gains_sha256"] == hashlib.sha256(text.encode()).hexdigest()
    assert by["smc"]["gains_sha256"] != by["mylab_lqr"]["gains_sha256"]
    assert "--set" in man["command"] and "fault.onset=3.0" in man["command"]
    assert {"optax", "matplotlib", "scipy", "jax"} <= set(man["versions"])
    assert "cpu_model" in man["host"]


def test_report_writes_next_to_the_results_of_a_non_square_study(swept, capsys):
    assert main(["report", str(swept), "--format", "png"]) == 0
    assert (swept / "report" / "report.html").is_file()
    # The results folder still resumes: the sweep sees its own finished parts.
    assert main(["sweep", FAULT15, "--out", str(swept), "--quiet", *_sets(TINY)]) == 0


def test_check_prints_the_gains_each_controller_flies(capsys):
    assert main(["sweep", FAULT15, "--check", *_sets(TINY)]) == 0
    out = capsys.readouterr().out
    assert "#   mylab_lqr: defaults" in out
    resolved = yaml.safe_load(out)
    assert resolved["reference"]["kind"] == "circle" and resolved["rollouts"] == 2


@pytest.mark.slow
def test_tune_one_gain_of_the_own_controller_without_installing(tmp_path):
    import pandas as pd

    from qbjax.cli.tune import install_if_safer

    target = tmp_path / "gains" / "lqr.yaml"
    cfg = {
        "study": {"name": "tiny", "seed": 3, "rollouts": 2, "controllers": [LQR],
                  "sim": {"duration": 2.0}, "uncertainty": {"m": {"dist": "uniform", "pct": 10}}},
        "tune": {"controller": LQR, "duration": 1.0, "steps": 5, "batch": 2,
                 "smooth": [[0.0, 0.0]], "validation": {"rollouts": 2, "every": 1},
                 "test": {"rollouts": 2}, "checkpoint_every": 0,
                 "bounds": {"fields": {"q_vel": {"fixed": True}, "ki": {"fixed": True}}},
                 "output": str(tmp_path / "out"), "gains": str(target)},
    }
    path = tmp_path / "tune_lqr.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert main(["tune", str(path), "--quiet", "--test", "--set", "tune.steps=1"]) == 0
    out = tmp_path / "out"
    hist = pd.read_parquet(out / "history.parquet")
    assert list(hist["step"]) == [-1, 0]  # --set tune.steps=1 replaced the file's 5
    assert not target.exists()  # nothing installed without --install
    tuned = load_gains(LQR, out / "gains.yaml")
    d = lqr.default_gains()
    np.testing.assert_array_equal(np.asarray(tuned.q_vel), np.asarray(d.q_vel))
    np.testing.assert_array_equal(np.asarray(tuned.ki), np.asarray(d.ki))
    q = np.asarray(tuned.q_pos)
    assert np.all(q >= np.asarray(d.q_pos) / 10 * (1 - 1e-6))
    assert np.all(q <= np.asarray(d.q_pos) * 10 * (1 + 1e-6))
    s = pd.read_csv(out / "heldout_summary.csv").set_index("b").loc["tuned"]
    installed, _ = install_if_safer(out, target)
    assert installed == (round(s["crash_b"] * s["n"]) <= round(s["crash_a"] * s["n"]))
    if installed:
        assert target.read_text() == (out / "gains.yaml").read_text()


def test_install_gate_refuses_gains_that_crash_more(tmp_path):
    from qbjax.cli.tune import install_if_safer

    (tmp_path / "gains.yaml").write_text("lam: [1, 1, 1, 1, 1, 1]\n")
    (tmp_path / "heldout_summary.csv").write_text("a,b,n,crash_a,crash_b\n"
                                                  "default,tuned,10,0.1,0.2\n")
    target = tmp_path / "installed" / "smc.yaml"
    target.parent.mkdir()
    target.write_text("old")
    installed, msg = install_if_safer(tmp_path, target)
    assert not installed and not target.exists() and "NOT installed" in msg
    (tmp_path / "heldout_summary.csv").write_text("a,b,n,crash_a,crash_b\n"
                                                  "default,tuned,10,0.2,0.2\n")
    assert install_if_safer(tmp_path, target)[0]
    assert target.read_text() == (tmp_path / "gains.yaml").read_text()
    with pytest.raises(ConfigError, match="held-out test"):
        install_if_safer(tmp_path / "nothing", target)


# --- Overrides and flags: checked before anything flies -----------------------------------------


@pytest.mark.parametrize("args, match", [
    (["--set", "fault.magnitude=2"], "--set fault.magnitude=2: fault.magnitude: "),
    (["--set", "sim.duraton=3"], "--set sim.duraton=3: sim.duraton: unknown key"),
    (["--set", "seed"], "--set seed: expected key.path=value"),
    (["--set", "fault.magnitude.k=1"], "--set fault.magnitude.k: fault.magnitude is float"),
    (["--group", "fault_k"], "--group: the study has no group 'fault_k'"),
    (["--chunk", "0"], "--chunk: must be >= 1"),
    (["--n", "0"], "--n: must be >= 1"),
])
def test_bad_overrides_and_flags_fail_under_check(capsys, args, match):
    assert main(["sweep", FAULT15, "--check", *args]) == 2
    assert match in capsys.readouterr().err


def test_the_api_mirrors_set(tmp_path):
    from qbjax.sweep.loop import _as_study

    study = _as_study(FAULT15, None, None, True, {"fault.magnitude": 0.3, "seed": 7})
    assert study.fault.magnitude.value == 0.3 and study.seed == 7
    again = _as_study(study, None, None, True, ["rollouts=3"])
    assert again.rollouts == 3 and again.seed == 7
    with pytest.raises(ConfigError, match="--set rollouts=0"):
        _as_study(FAULT15, None, None, True, {"rollouts": 0})


def test_one_cli_dialect(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("qbjax ")
    from qbjax.cli.main import COMMANDS, build_parser

    parser = build_parser()
    for cmd in COMMANDS:
        with pytest.raises(SystemExit):
            parser.parse_args([cmd, "--help"])
        text = capsys.readouterr().out
        assert "(default:" in text, cmd
    # One spelling each, the old ones still accepted (and hidden).
    assert parser.parse_args(["sweep", "x.yaml", "--no-progress"]).quiet
    assert parser.parse_args(["report", "r", "--formats", "pdf"]).format == "pdf"
    for cmd in ("sweep", "tune"):
        assert parser.parse_args([cmd, "x.yaml", "--quiet"]).quiet
    with pytest.raises(SystemExit):
        parser.parse_args(["sweep", "x.yaml", "--shard", "3/2"])
    assert "0 <= I < N" in capsys.readouterr().err


def test_the_compile_phase_has_a_progress_bar_that_quiet_silences(swept, tmp_path, capsys):
    """Another seed flies the fixture's programs (compiled already in this process): the
    bar counts the sampler and both controllers' rollouts; --quiet shows no bar at all."""
    args = ["sweep", FAULT15, *_sets([*TINY, "seed=8"])]
    assert main([*args, "--out", str(tmp_path / "loud")]) == 0
    err = capsys.readouterr().err
    assert re.search(r"fault15: compiling: 100%.*\b3/3 \[\d+:\d+<00:00", err), err
    assert re.search(r"fault15: 100%.*\b2/2 \[", err), err  # then the flights' bar
    assert main([*args, "--out", str(tmp_path / "quiet"), "--quiet"]) == 0
    assert "compiling" not in capsys.readouterr().err


def test_the_compile_bar_ticks_per_program_and_raises_the_first_failure(capsys):
    from qbjax.sweep.loop import _compile_all, _compile_bar

    done = []
    with _compile_bar(3, True, "study") as bar:
        _compile_all([lambda i=i: done.append(i) for i in range(3)], bar)
        assert bar.n == 3
    assert sorted(done) == [0, 1, 2]
    assert re.search(r"study: compiling: 100%.*3/3 \[.*program", capsys.readouterr().err)

    def boom():
        raise RuntimeError("no such program")

    with _compile_bar(2, True, "study") as bar:
        with pytest.raises(RuntimeError, match="no such program"):
            _compile_all([boom, lambda: done.append("other")], bar)
        assert bar.n < 2  # the failed program is not counted
    assert done[-1] == "other"  # the other job still ran to its end
    capsys.readouterr()
    with _compile_bar(2, False, "study") as bar:  # --quiet
        _compile_all([lambda: None] * 2, bar)
    assert capsys.readouterr().err == ""


def test_every_column_of_the_written_tables_is_documented(swept):
    """`qbjax columns` (and docs/columns.md, generated from it) describes every column of
    the tables a sweep writes; the committed docs are the generated ones."""
    import pandas as pd

    from qbjax.sweep.columns import markdown, undocumented

    table = pd.read_parquet(swept / "rollouts.parquet")
    cols = list(table.columns)
    assert undocumented(cols) == []
    # The same units and meanings travel in the file's schema metadata.
    docs = json.loads(table.attrs["columns"])
    assert set(docs) == set(cols)
    assert docs["rmse"]["unit"] == "m" and docs["p_Jx"]["unit"] == "kg m^2"
    assert docs["win_var_overall_z"]["unit"] == "m^2"
    assert undocumented(["rmse", "win_mean_5_15_x", "made_up"]) == ["made_up"]
    assert (ROOT / "docs" / "columns.md").read_text() == markdown()
    # So do the summary and paired tables (tests/test_columns.py: every family of columns).
    for name in ("summary", "paired", "envelope"):
        t = pd.read_parquet(swept / f"{name}.parquet")
        assert undocumented(t.columns, name) == [], name
        assert set(json.loads(t.attrs["columns"])) == set(t.columns), name
    docs = json.loads(pd.read_parquet(swept / "summary.parquet").attrs["columns"])
    assert docs["rmse_mean_nocrash_hi"]["unit"] == "m"
    assert docs["recovery_km_median"]["unit"] == "s"
    docs = json.loads(pd.read_parquet(swept / "envelope.parquet").attrs["columns"])
    assert docs["rollout"]["unit"] == "" and docs["0.5"]["unit"] == "m"


def test_a_result_shows_its_summary_as_html_in_notebooks(swept):
    import pandas as pd

    from qbjax.sweep import SweepResult

    page = SweepResult.load(swept)._repr_html_()
    assert page.count("<table") == 1 and "mylab_lqr" in page and "smc" in page
    s = pd.read_parquet(swept / "summary.parquet").set_index(["group", "controller"])
    for col in ("rmse_mean_nocrash", "rmse_mean_all", "recovery_km_median"):
        assert f"{s.loc[('all', 'smc'), col]:.4g}" in page, col
    # Every column it names is one the summary has (none silently dropped).
    assert page.count("<th>") == 10


def test_tune_set_errors_name_the_set_and_reach_into_a_study_file(tmp_path, capsys):
    (tmp_path / "study.yaml").write_text("controllers: [smc]\nsim: {duration: 4.0}\n")
    (tmp_path / "tune.yaml").write_text(yaml.safe_dump({
        "study": "study.yaml", "tune": {"controller": "smc", "output": str(tmp_path / "o")}}))
    cfg = str(tmp_path / "tune.yaml")
    assert main(["tune", cfg, "--quiet", "--set", "tune.steps=0"]) == 2
    assert "--set tune.steps=0: tune.steps: must be >= 1" in capsys.readouterr().err
    assert main(["tune", cfg, "--quiet", "--set", "study.sim.duration=-1"]) == 2
    assert "--set study.sim.duration=-1: study.sim.duration: must be > 0" in (
        capsys.readouterr().err)
    from qbjax.cli.main import build_parser
    from qbjax.cli.tune import load_config

    args = build_parser().parse_args(["tune", cfg, "--set", "study.sim.duration=2.0",
                                      "--set", "tune.steps=3"])
    tc = load_config(args)
    assert tc.study.sim.duration == 2.0 and tc.schedule.steps == 3 and tc.study.name == "study"
    assert not (tmp_path / "o").exists()  # checked, nothing written


def test_the_example_study_validates():
    study = load_study(ROOT / "examples" / "lqr_vs_smc.yaml")
    assert [c.label for c in study.controllers] == ["smc", "mylab_lqr"]
    assert study.fault.magnitude.value == 0.15
