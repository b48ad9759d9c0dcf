"""The error envelope: |position error| of every rollout, recorded in the program that flies it.

The study is test_sweep.py's tiny one (20 rollouts of 20 s flights, Euler at 200 Hz, chunks
of 7); its first 9 rollouts are also recorded whole, so that their trajectories span two
chunks.
"""

import types

import numpy as np
import pandas as pd
import pytest
import yaml
from test_sweep import STUDY as TINY

from qbjax.report.analysis import envelope_errors, matrix_envelope_table
from qbjax.sweep import SweepResult
from qbjax.sweep import run as sweep

# test_sweep.py's tiny study, its first 9 rollouts also recorded whole, every second
STUDY = {**TINY, "name": "env", "record": {"rollouts": 9, "every": 1.0}}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return sweep(STUDY, out=tmp_path_factory.mktemp("env") / "ref")


def test_every_rollout_has_an_envelope_that_is_its_trajectory_error(reference):
    r = reference
    t, ids, E = r.envelope_matrix("smc")
    np.testing.assert_allclose(t, np.arange(20) * 1.0)
    assert list(ids) == list(range(20)) and E.shape == (20, 20) and E.dtype == np.float32
    crash = r.rollouts.set_index("rollout")["crash_time"].to_numpy(float)
    assert np.isfinite(crash).any() and np.isinf(crash).any()  # both kinds of flight
    # NaN exactly from the crash on (a crashed vehicle is not flying), a number before it
    np.testing.assert_array_equal(np.isnan(E), t[None, :] > crash[:, None] + 1e-9)
    # The decimated error never exceeds the maximum over every control step.
    max_err = r.rollouts.set_index("rollout")["max_err"].to_numpy(float)
    assert (np.nanmax(E, axis=1) <= max_err + 1e-6).all()
    # The recorded rollouts' trajectories give the same error, up to each crash.
    tr = r.traces
    assert sorted(set(tr["rollout"])) == list(range(9))
    for i in range(9):
        ti = tr[tr["rollout"] == i]
        alive = ~np.isnan(E[i])
        np.testing.assert_allclose(E[i][alive], ti["err"].to_numpy()[alive], rtol=1e-6,
                                   atol=1e-7)
    # The table on disk documents its columns.
    env = pd.read_parquet(r.folder / "envelope.parquet")
    assert list(env.columns[:3]) == ["controller", "rollout", "0"] and len(env) == 20


def test_recording_inside_the_flight_changes_no_number(reference, tmp_path):
    """The rows of a sweep that records nothing (the plain program) are those of one that
    records the envelope and the trajectories, bit for bit."""
    plain = sweep({**STUDY, "record": {"rollouts": 0, "envelope": False}}, out=tmp_path / "p")
    assert plain.envelope is None and plain.traces is None
    assert not (plain.folder / "envelope.parquet").exists()
    pd.testing.assert_frame_equal(plain.rollouts, reference.rollouts)


def test_trajectories_flown_apart_equal_those_recorded_in_the_chunks(reference, tmp_path):
    """A finished folder asked for trajectories flies only them, in a program of their own;
    they equal those the chunks' program recorded, and no chunk is flown again."""
    out = tmp_path / "later"
    sweep({**STUDY, "record": {"rollouts": 0, "every": 1.0}}, out=out)
    later = sweep(STUDY, out=out)
    run = later.manifest["runs"][-1]
    assert run["units_run"] == 0 and run["traces_run"] == 1
    pd.testing.assert_frame_equal(later.traces, reference.traces)
    pd.testing.assert_frame_equal(later.envelope, reference.envelope)
    pd.testing.assert_frame_equal(later.rollouts, reference.rollouts)


def test_an_interrupted_sweep_resumes_to_the_same_envelope_and_traces(reference, tmp_path):
    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        sweep(STUDY, out=out, stop_after=1)  # chunk 0 of 3: the trajectories need chunk 1 too
    assert sorted(p.name for p in (out / "parts" / "smc").glob("*.parquet")) == [
        "c000000.parquet", "envelope-1-c000000.parquet"]
    done = sweep(STUDY, out=out)
    pd.testing.assert_frame_equal(done.envelope, reference.envelope)
    pd.testing.assert_frame_equal(done.traces, reference.traces)
    pd.testing.assert_frame_equal(done.rollouts, reference.rollouts)


def test_a_missing_envelope_part_flies_its_chunk_again(reference, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(reference.folder, out)
    (out / "parts" / "smc" / "envelope-1-c000001.parquet").unlink()
    again = sweep(STUDY, out=out)
    assert again.manifest["runs"][-1]["units_run"] == 1
    pd.testing.assert_frame_equal(again.envelope, reference.envelope)
    pd.testing.assert_frame_equal(again.rollouts, reference.rollouts)


def test_a_folder_from_before_the_envelope_still_loads(reference, tmp_path):
    import shutil

    out = tmp_path / "old"
    shutil.copytree(reference.folder, out, ignore=shutil.ignore_patterns("parts"))
    cfg = yaml.safe_load((out / "config.resolved.yaml").read_text())
    del cfg["record"]["envelope"]
    (out / "config.resolved.yaml").write_text(yaml.safe_dump(cfg))
    (out / "envelope.parquet").unlink()
    old = SweepResult.load(out)
    assert old.envelope is None and old.traces is not None


def test_aligned_envelope_shifts_each_rollout_by_its_onset():
    """Two rollouts, onsets 1 s and 2 s, sampled every second: aligned on the onset from
    1 s before it, each row is its own errors from (onset - 1 s) on."""
    t = np.arange(5.0)
    E = np.array([[0, 1, 2, 3, 4], [10, 11, 12, 13, np.nan]], np.float32)
    rollouts = pd.DataFrame({"controller": "a", "rollout": [0, 1],
                             "fault_onset": [1.0, 2.0], "crashed": [False, True]})
    s = types.SimpleNamespace(envelope_matrix=lambda lab: (t, np.array([0, 1]), E),
                              rollouts=rollouts)
    (tt, ids, A), = envelope_errors(s, ["a"], rollouts, align_onset=True, before=1.0).values()
    np.testing.assert_allclose(tt, [-1, 0, 1, 2, 3])
    np.testing.assert_array_equal(A[0], [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(A[1], [11, 12, 13, np.nan, np.nan])
    env = matrix_envelope_table({"a": (tt, ids, A)})
    assert env["n"].tolist() == [2, 2, 2, 1, 1]
    np.testing.assert_allclose(env["q50"], [5.5, 6.5, 7.5, 3, 4])
    np.testing.assert_allclose(env["q05"], [0.55, 1.55, 2.55, 3, 4])
