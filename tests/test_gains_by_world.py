"""Gains per world: a study's ``gains_dir`` picks the gains it flies, and the calibrated
studies that `qbjax calibrate` generates pick the flight-tuned ones (configs/gains_flight/)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from qbjax.calibrate import config as cio
from qbjax.core.controllers import get_controller
from qbjax.study import load_gains, load_study, study_hashes

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"


def _write_gains(path: Path, scale: float) -> np.ndarray:
    """SMC gains with lam scaled by `scale` (distinct per world); returns lam."""
    g = get_controller("smc").default_gains()
    lam = np.asarray(g.lam, float) * scale
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"meta": {"world": path.parent.name}, "lam": lam.tolist()}
    path.write_text(yaml.safe_dump(data))
    return lam


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """A folder with calm (gains/) and flight (gains_flight/) SMC gains and two studies."""
    root = tmp_path_factory.mktemp("worlds")
    lam_calm = _write_gains(root / "gains" / "smc.yaml", 0.5)
    lam_flight = _write_gains(root / "gains_flight" / "smc.yaml", 2.0)
    base = {"controllers": ["smc"], "rollouts": 2, "sim": {"duration": 10.0}}
    (root / "calm.yaml").write_text(yaml.safe_dump(base))
    (root / "rough.yaml").write_text(yaml.safe_dump({**base, "gains_dir": "gains_flight"}))
    return root, lam_calm, lam_flight


def _flown(study):
    """The gains a sweep flies: the same resolution as `qbjax.sweep.sweep`."""
    return {s.label: load_gains(s.name, study.gains_path(s), gains_dir=study.gains_dir)
            for s in study.controllers}


def test_gains_dir_picks_the_gains_flown(worlds):
    root, lam_calm, lam_flight = worlds
    calm, rough = load_study(root / "calm.yaml"), load_study(root / "rough.yaml")
    np.testing.assert_allclose(np.asarray(_flown(calm)["smc"].lam), lam_calm, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(_flown(rough)["smc"].lam), lam_flight, rtol=1e-6)
    # The manifest's config hash holds the gains' values: the two worlds' studies differ
    # there only by the gains (gains_dir itself is not hashed).
    h_calm, h_rough = study_hashes(calm, _flown(calm)), study_hashes(rough, _flown(rough))
    assert h_calm["config"] != h_rough["config"]
    assert study_hashes(calm, _flown(rough))["config"] == h_rough["config"]


def test_sweep_check_names_the_world_gains(worlds):
    root, _, _ = worlds
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = {}
    for name in ("calm", "rough"):
        r = subprocess.run([sys.executable, "-m", "qbjax.cli.main", "sweep",
                            str(root / f"{name}.yaml"), "--check"],
                           capture_output=True, text=True, env=env, cwd=root, timeout=120)
        assert r.returncode == 0, r.stderr
        out[name] = [ln for ln in r.stdout.splitlines() if ln.startswith("#   smc:")]
    assert out["calm"] == [f"#   smc: {root / 'gains' / 'smc.yaml'}"]
    assert out["rough"] == [f"#   smc: {root / 'gains_flight' / 'smc.yaml'}"]


def test_shipped_studies_pick_their_world():
    for f in ("flight.yaml", "fault15_flight.yaml"):
        assert Path(load_study(CONFIGS / f).gains_dir) == CONFIGS / "gains_flight", f
    for f in ("noise.yaml", "fault15.yaml"):
        assert Path(load_study(CONFIGS / f).gains_dir) == CONFIGS / "gains", f
    # Every tuning file of the calibrated world tunes on a calibrated study and installs
    # into gains_flight/; its calm twin differs from it in nothing else.
    for c in ("smc", "bsc", "flc", "pftc", "aftc"):
        calm = yaml.safe_load((CONFIGS / f"tune_{c}.yaml").read_text())
        rough = yaml.safe_load((CONFIGS / f"tune_{c}_flight.yaml").read_text())
        assert load_study(CONFIGS / rough["study"]).gains_dir == str(CONFIGS / "gains_flight")
        assert rough["study"] == calm["study"].replace(".yaml", "_flight.yaml").replace(
            "noise_flight", "flight")
        assert rough["tune"]["gains"] == f"gains_flight/{c}.yaml"
        assert rough["tune"]["output"] == f"results/tuning_flight/{c}"
        for k in ("gains", "output"):
            calm["tune"].pop(k), rough["tune"].pop(k)
        assert calm["tune"] == rough["tune"], c


def _absolute_gains(file):
    """A study file's data with its explicit gains paths made absolute."""
    data = yaml.safe_load(Path(file).read_text())
    data["controllers"] = [e if isinstance(e, str) else
                           {**e, "gains": str((Path(file).parent / e["gains"]).resolve())}
                           for e in data["controllers"]]
    return data


def test_generator_writes_the_worlds_gains_dir(tmp_path):
    """`qbjax calibrate`'s study writer names gains_<preset stem>; the shipped calibrated
    studies are what it writes from the shipped preset (apart from the header)."""
    cc = cio.load_calib_config(CONFIGS / "calibrate.yaml")
    data = yaml.safe_load(Path(cc.preset).read_text())
    sections = {"noise": data["noise"], "disturbance": data["disturbance"]}
    for gen in cc.studies:
        shipped = yaml.safe_load(Path(gen.file).read_text())
        g = dataclasses.replace(gen, file=str(tmp_path / Path(gen.file).name))
        raw = cio.generate_study(g, sections, cc.preset, f"Study {g.name}.")
        assert raw["gains_dir"] == "gains_flight"
        assert _absolute_gains(g.file) == _absolute_gains(gen.file)
        # A controller not tuned in this world flies its calm-tuned gains, named in the file.
        for entry in shipped["controllers"]:
            name = entry if isinstance(entry, str) else entry["name"]
            tuned = (CONFIGS / "gains_flight" / f"{name}.yaml").is_file()
            calm = (CONFIGS / "gains" / f"{name}.yaml").is_file()
            assert isinstance(entry, dict) == (calm and not tuned), entry
            if isinstance(entry, dict):
                assert Path(gen.file).parent / entry["gains"] == CONFIGS / "gains" / f"{name}.yaml"
    other = tmp_path / "windy.yaml"
    raw = cio.generate_study(dataclasses.replace(cc.studies[0], file=str(tmp_path / "w.yaml")),
                             sections, str(other), "Study w.")
    assert raw["gains_dir"] == "gains_windy"
