"""`qbjax simulate` end to end, in a subprocess as a user runs it."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest


def qbjax(*args, cwd):
    return subprocess.run([sys.executable, "-m", "qbjax.cli.main", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_simulate_writes_the_figure_set_and_the_window_table(tmp_path):
    out = tmp_path / "flight"
    r = qbjax("simulate", "--duration", "20", "--noise", "1", "--fault", "4:0.15:12",
              "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for name in ("path3d.png", "tracking.png", "attitude.png", "inputs.png", "forces.png",
                 "windows.csv", "windows.md", "metrics.json", "trajectory.csv"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    assert metrics["crashed"] is False
    traj = pd.read_csv(out / "trajectory.csv")
    e = np.linalg.norm(traj[["x_ref", "y_ref", "z_ref"]].to_numpy()
                       - traj[["x", "y", "z"]].to_numpy(), axis=1)
    # The trajectory is decimated (every 10 ms), the metric sampled every 5 ms: close, not equal.
    assert metrics["rmse"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=0.05)
    assert metrics["pf_rmse"] is not None and metrics["recovery_time"] is not None
    table = pd.read_csv(out / "windows.csv", index_col=[0, 1, 2])
    # The z row of the first window (5-15 s) is the hover altitude, 0.4 m.
    assert table.loc[("SMC", "Mean", "z"), "5-15"] == pytest.approx(0.4, abs=0.01)
    assert "smc: ok" in r.stdout


@pytest.mark.parametrize("args, field", [
    (["--fault", "4:1.5:20"], "--fault"),
    (["--fault", "nonsense"], "--fault"),
    (["--controller", "pid"], "controller"),
    (["--altitude", "-1"], "--altitude"),
    (["--duration", "10.001"], "duration"),
])
def test_bad_arguments_fail_clearly_and_write_nothing(tmp_path, args, field):
    out = tmp_path / "flight"
    r = qbjax("simulate", "--out", str(out), *args, cwd=tmp_path)
    assert r.returncode == 2
    assert field in r.stderr
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
