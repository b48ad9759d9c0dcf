"""Sweeps: reproducible, chunk- and device-independent, resumable, and the CLI end to end.

The studies are tiny (20 rollouts of 20 s flights, Euler at 200 Hz: the sweep machinery does
not depend on the integrator, and Euler halves compilation); the physics is tested in
test_rollout.py.
"""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

import qbjax
from qbjax.cli.main import main
from qbjax.errors import ConfigError
from qbjax.sweep import SweepResult
from qbjax.sweep import run as sweep

ROOT = Path(__file__).resolve().parent.parent
SIM = {"duration": 20.0, "integrator": "euler", "physics_rate": 200.0, "control_rate": 200.0}
STUDY = {
    "name": "tiny",
    "seed": 5,
    "rollouts": 20,
    "controllers": ["smc"],
    "sim": SIM,
    "uncertainty": {"m": {"dist": "uniform", "pct": 10}, "Jx": {"dist": "normal", "pct": 5}},
    "noise": {"preset": "default", "delay": {"dist": "choice", "values": [0.0, 0.01]}},
    "disturbance": {"gyro_mean": {"dist": "uniform", "low": -50, "high": 50}},
    "fault": {"rotor": "random", "magnitude": {"dist": "uniform", "low": 0.0, "high": 0.6},
              "onset": {"dist": "uniform", "low": 0.5, "high": 1.5}},
    "success": {"max_err": 0.3},
    "groups": [{"by": "fault_k", "bins": [0.0, 0.3, 0.6]}],
    "stats": {"bootstrap": 200},
    "record": {"rollouts": 0},
    "execution": {"chunk": 7},
}


def frames_equal(a: SweepResult, b: SweepResult):
    pd.testing.assert_frame_equal(a.rollouts, b.rollouts)
    pd.testing.assert_frame_equal(a.summary, b.summary)
    pd.testing.assert_frame_equal(a.paired, b.paired)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The tiny study, uninterrupted, chunks of 7 (20 rows: 7 + 7 + 6)."""
    out = tmp_path_factory.mktemp("ref") / "tiny"
    return sweep(STUDY, out=out)


def test_result_tables_and_layout(reference):
    r = reference
    df = r.rollouts
    assert len(df) == 20 and list(df["rollout"]) == list(range(20))
    assert (df["controller"] == "smc").all()
    for col in ("p_m", "noise_sigma_z", "noise_delay", "dist_gyro_mean", "fault_rotor",
                "fault_k", "fault_onset", "rmse", "rmse_x", "max_err", "crashed",
                "crash_cause", "pf_rmse", "recovery_time", "win_mean_5_15_z",
                "win_var_overall_x", "effort", "sat_time", "success"):
        assert col in df.columns, col
    ok = ~df["crashed"] & ~(df["max_err"] > 0.3)
    np.testing.assert_array_equal(df["success"].to_numpy(), ok.to_numpy())
    assert set(df["noise_delay"]) <= {0.0, 0.01}
    s = r.summary
    assert set(s["group"]) == {"all", "fault_k"}
    assert s.loc[s.group == "all", "n"].item() == 20
    assert s.loc[s.group == "fault_k", "n"].sum() == 20
    names = {p.name for p in r.folder.iterdir()}
    assert {"rollouts.parquet", "summary.parquet", "summary.csv", "paired.parquet",
            "paired.csv", "manifest.json", "config.resolved.yaml", "parts", "gains",
            "envelope.parquet"} <= names
    parts = sorted(p.name for p in (r.folder / "parts" / "smc").iterdir())
    assert parts == ["c000000.parquet", "c000001.parquet", "c000002.parquet",
                     "envelope-0.1-c000000.parquet", "envelope-0.1-c000001.parquet",
                     "envelope-0.1-c000002.parquet"]
    csv = pd.read_csv(r.folder / "summary.csv")
    assert csv["success_rate"].to_numpy() == pytest.approx(s["success_rate"].to_numpy())
    m = r.manifest
    for key in ("config_hash", "scenario_hash", "seed", "versions", "commit", "devices",
                "throughput", "runs", "host"):
        assert key in m, key
    assert m["seed"] == 5 and m["throughput"]["rollouts_per_s"] > 0
    assert m["runs"][0]["rollouts_flown"] == 20
    # The resolved config repeats the study, with the gains it flew.
    cfg = yaml.safe_load((r.folder / "config.resolved.yaml").read_text())
    assert cfg["controllers"] == [{"name": "smc", "label": "smc", "gains": "gains/smc.yaml"}]
    assert (r.folder / "gains" / "smc.yaml").is_file()


def test_same_seed_same_tables_whatever_the_chunk(reference, tmp_path):
    again = qbjax.sweep.run(STUDY, out=tmp_path / "again")  # the package-level API
    frames_equal(again, reference)
    big = sweep(STUDY, out=tmp_path / "big", chunk=64)
    assert big.manifest["execution"]["chunk"] == 20
    frames_equal(big, reference)
    frames_equal(SweepResult.load(reference.folder), reference)


def test_rerun_of_a_finished_sweep_flies_nothing(reference):
    again = sweep(STUDY, out=reference.folder)
    frames_equal(again, reference)
    assert again.manifest["runs"] == reference.manifest["runs"]  # no new run recorded


def test_interrupted_sweep_resumes_to_the_same_result(reference, tmp_path):
    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        sweep(STUDY, out=out, stop_after=2)
    assert len(list((out / "parts" / "smc").glob("c*.parquet"))) == 2
    assert not (out / "rollouts.parquet").exists()
    # The resumed run may ask for another chunk size: the parts keep theirs.
    done = sweep(STUDY, out=out, chunk=3)
    frames_equal(done, reference)
    runs = done.manifest["runs"]
    assert [r["units_run"] for r in runs] == [2, 1] and runs[1]["units_skipped"] == 2


def test_one_model_of_a_results_folder_finished_or_partial(reference, tmp_path):
    """What a sweep returns is what loading its folder gives, field by field; a folder whose
    sweep was cut short is refused as unfinished, or loads as the rows flown so far."""
    fresh = sweep(STUDY, out=tmp_path / "fresh")  # the reference's folder is rerun elsewhere
    back = SweepResult.load(fresh.folder)
    for field in dataclasses.fields(SweepResult):
        a, b = getattr(back, field.name), getattr(fresh, field.name)
        if isinstance(a, pd.DataFrame):
            pd.testing.assert_frame_equal(a, b)
        elif field.name == "study":
            assert (a.name, a.seed, a.rollouts) == (b.name, b.seed, b.rollouts) == ("tiny", 5, 20)
        else:
            assert a == b, field.name
    frames_equal(back, reference)
    text = (fresh.folder / "config.resolved.yaml").read_text()
    assert back.config_text == text and back.config == yaml.safe_load(text)
    assert back.manifest == json.loads((fresh.folder / "manifest.json").read_text())
    assert back.labels == ["smc"] and back.complete and back.traces is None

    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        sweep(STUDY, out=out, stop_after=2)  # chunks 0 and 1 of 3
    for kind in (FileNotFoundError, ConfigError):  # the report's exit status 2
        with pytest.raises(kind, match="manifest.json: missing"):
            SweepResult.load(out)
    damaged = out / "parts" / "smc" / "c000001.parquet"
    damaged.write_bytes(damaged.read_bytes()[:200])
    part = SweepResult.load(out, partial=True)
    assert not part.complete and part.summary is None and part.manifest is None
    want = reference.rollouts[reference.rollouts["rollout"] < 7]  # chunk 0 only
    pd.testing.assert_frame_equal(part.rollouts, want.reset_index(drop=True))
    assert damaged.stat().st_size == 200  # reading changes nothing in the folder
    frames_equal(sweep(STUDY, out=out), reference)  # the sweep flies it again


def test_the_report_and_the_sweep_read_a_folder_alike(reference):
    """`qbjax report`'s loader and `SweepResult.load` see the same folder: the same tables,
    provenance, config, study and controllers."""
    from qbjax.report.load import load_sweep

    rep, back = load_sweep(reference.folder), SweepResult.load(reference.folder)
    for name in ("rollouts", "summary", "paired"):
        pd.testing.assert_frame_equal(getattr(rep, name), getattr(back, name))
    for name in ("folder", "traces", "manifest", "config", "config_text", "labels"):
        assert getattr(rep, name) == getattr(back, name), name
    assert rep.study.resolved() == back.study.resolved()


def test_shards_split_the_chunks_and_merge(reference, tmp_path):
    out = tmp_path / "sharded"
    assert sweep(STUDY, out=out, shard=(1, 2)) is None  # chunk 1 only; 0 and 2 remain
    assert sorted(p.name for p in (out / "parts" / "smc").iterdir()) == [
        "c000001.parquet", "envelope-0.1-c000001.parquet"]
    frames_equal(sweep(STUDY, out=out, shard=(0, 2)), reference)


def test_a_different_study_is_refused_and_nothing_written(reference):
    before = {p: p.stat().st_mtime_ns for p in reference.folder.rglob("*")}
    with pytest.raises(ConfigError, match="holds the parts of a different study"):
        sweep({**STUDY, "seed": 6}, out=reference.folder)
    assert {p: p.stat().st_mtime_ns for p in reference.folder.rglob("*")} == before


def test_traces_of_the_recorded_rollouts(reference, tmp_path):
    r = sweep({**STUDY, "record": {"rollouts": 2, "every": 1.0}}, out=tmp_path / "rec")
    tr = r.traces
    assert len(tr) == 2 * 20 and set(tr["rollout"]) == {0, 1}
    np.testing.assert_allclose(tr.loc[tr.rollout == 0, "t"], np.arange(20) * 1.0, atol=1e-5)
    pos = tr[["x", "y", "z"]].to_numpy()
    ref = tr[["x_ref", "y_ref", "z_ref"]].to_numpy()
    np.testing.assert_allclose(tr["err"], np.linalg.norm(ref - pos, axis=1), atol=1e-6)
    # Until a crash, the decimated error never exceeds the rollout's maximum over every
    # control step; from the crash on, the samples are marked.
    for i in (0, 1):
        ti = tr[tr.rollout == i]
        ct = r.rollouts.loc[i, "crash_time"]
        np.testing.assert_array_equal(ti["crashed"], ti["t"] >= ct)
        assert ti.loc[~ti.crashed, "err"].max() <= r.rollouts.loc[i, "max_err"] + 1e-6
    # Recording does not change the rollouts.
    pd.testing.assert_frame_equal(r.rollouts, reference.rollouts)
    assert (r.folder / "traces.parquet").is_file()


def test_cli_end_to_end(reference, tmp_path, capsys):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(STUDY))
    assert main(["sweep", str(cfg), "--check"]) == 0
    assert "name: tiny" in capsys.readouterr().out
    assert not (tmp_path / "results").exists()
    out = tmp_path / "cli"
    assert main(["sweep", str(cfg), "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "20 rollouts x 1 controllers" in text and "success %" in text and "smc" in text
    frames_equal(SweepResult.load(out), reference)
    # --n overrides the rollouts (a new study: another folder); its rows are the first 14
    # scenarios of the 20.
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "n14"), "--n", "14",
                 "--quiet"]) == 0
    r14 = SweepResult.load(tmp_path / "n14").rollouts
    pd.testing.assert_frame_equal(r14, reference.rollouts.iloc[:14])


def test_killed_on_two_devices_resumes_on_one_to_the_same_rows(reference, tmp_path):
    """The command line on 2 forced CPU devices, SIGKILLed after some chunks, then resumed
    in this (1-device) process: every part, and the whole, equal the uninterrupted
    1-device reference flown in chunks of 7.
    """
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(STUDY))
    out = tmp_path / "killed"
    parts = out / "parts" / "smc"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-m", "qbjax.cli.main", "sweep", str(cfg),
                             "--out", str(out), "--chunk", "2", "--quiet"], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if parts.is_dir() and len(list(parts.glob("c*.parquet"))) >= 2:
                break
            time.sleep(0.001)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    written = sorted(parts.glob("c*.parquet"))
    assert len(written) >= 2, "the 2-device run wrote no parts"
    record = out / "parts" / "run-all.json"
    run = json.loads(record.read_text())[0] if record.is_file() else None
    assert run is None or run["batch"] == 4  # 2 rows padded to 2 per device
    ref = reference.rollouts.drop(columns="success").set_index("rollout")
    for p in written:  # device count: the 2-device parts hold the 1-device rows
        part = io_read(p).set_index("rollout")
        pd.testing.assert_frame_equal(part, ref.loc[part.index], obj=p.name)
    resumed = sweep(cfg, out=out)  # keeps the chunks of 2 its parts were written with
    assert resumed.manifest["execution"]["chunk"] == 2
    if len(written) < 10:  # killed mid-sweep, as intended
        assert resumed.manifest["runs"][-1]["units_skipped"] == len(written)
    frames_equal(resumed, reference)


def io_read(path):
    from qbjax.sweep.folder import read_parquet

    return read_parquet(path)


def test_two_devices_with_large_chunks_equal_one_device(tmp_path):
    """Chunks of 128 on 2 forced CPU devices (64 per device, where a plain `make_rollout`
    would split its batch over the devices again) fly the same rows as one device."""
    study = {**STUDY, "rollouts": 128, "execution": {"chunk": 128}}
    cfg = tmp_path / "wide.yaml"
    cfg.write_text(yaml.safe_dump(study))
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    two = tmp_path / "two"
    proc = subprocess.run([sys.executable, "-m", "qbjax.cli.main", "sweep", str(cfg),
                           "--out", str(two), "--quiet"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    one = sweep(study, out=tmp_path / "one")
    assert json.loads((two / "manifest.json").read_text())["devices"]["local"] == 2
    pd.testing.assert_frame_equal(SweepResult.load(two).rollouts, one.rollouts)


def test_cli_uses_one_cpu_device_per_core_by_default(tmp_path):
    """`qbjax sweep` with no device flags splits the CPU into one device per core (<= 8)."""
    study = {**STUDY, "rollouts": 4, "execution": {"chunk": 4}}
    cfg = tmp_path / "cores.yaml"
    cfg.write_text(yaml.safe_dump(study))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "qbjax.cli.main", "sweep", str(cfg),
                           "--out", str(out), "--quiet"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    local = json.loads((out / "manifest.json").read_text())["devices"]["local"]
    assert local == max(1, min(os.cpu_count() or 1, 8))


def test_the_sweep_package_imports_only_downward():
    """qbjax.sweep stands on the core, the study and the statistics: none of its modules
    pulls in the report, tuning, calibration or the CLI; and the column documentation
    (`qbjax columns`) loads without JAX."""
    code = ("import json, pkgutil, sys, importlib, qbjax.sweep as s\n"
            "import qbjax.sweep.columns\n"
            "light = 'jax' not in sys.modules\n"
            "for m in pkgutil.iter_modules(s.__path__): importlib.import_module("
            "'qbjax.sweep.' + m.name)\n"
            "print(json.dumps([light, sorted(sys.modules)]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    light, loaded = json.loads(out.stdout)
    assert light
    assert "qbjax.sweep.loop" in loaded and "qbjax.sweep.folder" in loaded
    up = [m for m in loaded if m.split(".")[:2] in (["qbjax", "report"], ["qbjax", "tune"],
                                                    ["qbjax", "calibrate"], ["qbjax", "cli"])]
    assert not up, f"qbjax.sweep imports upward: {up}"
