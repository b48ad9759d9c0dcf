"""The column documentation of the summary, paired and traces tables (`qbjax.sweep.columns`).

The tables are built by the functions a sweep writes them with (`qbjax.stats.summarize`,
`qbjax.stats.paired_table`, `qbjax.sweep.columns.trace_table`) from small synthetic inputs that
exercise every family of columns: group bounds of a numeric and a value group, the recovery,
crash and detection Kaplan-Meier columns, numeric and boolean diagnostics, the paired
differences. No rollout is flown; test_byo.py checks the tables of a real sweep.
"""

from __future__ import annotations

import fnmatch
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from qbjax.cli.main import main
from qbjax.stats import paired_table, summarize
from qbjax.study import CHANNELS, GroupSpec
from qbjax.sweep.columns import TABLES, _pattern, describe, markdown, trace_table, undocumented

ROOT = Path(__file__).resolve().parent.parent
GROUPS = (GroupSpec(by=("fault_k",), bins=((0.0, 0.3, 0.6),)),
          GroupSpec(by=("fault_rotor",), bins=(None,)))


def _rollouts(n=24, seed=0) -> pd.DataFrame:
    """Two controllers on the same n faulty scenarios, a few crashes, an FDD on `a` only."""
    rng = np.random.default_rng(seed)
    k = rng.uniform(0, 0.6, n)
    onset = np.full(n, 2.0)
    frames = []
    for c, crash_p in (("a", 0.2), ("b", 0.1)):
        crashed = rng.random(n) < crash_p
        rmse = rng.uniform(0.02, 0.05, n)
        rt = rng.uniform(0.5, 6.0, n)
        frames.append(pd.DataFrame({
            "controller": c, "rollout": np.arange(n), "fault_rotor": 1 + np.arange(n) % 2,
            "fault_k": k, "fault_onset": onset, "has_fault": True, "crashed": crashed,
            "crash_time": np.where(crashed, 5.0, np.inf), "flight_time":
            np.where(crashed, 5.0, 10.0), "rmse": rmse, "max_err": 2 * rmse,
            "pf_rmse": rmse, "pf_max_err": 2 * rmse,
            "recovery_time": np.where(crashed, np.nan, rt), "recovered": ~crashed & (rt < 5),
            "effort": 50.0, "sat_time": 0.0, "success": ~crashed & (rmse < 0.045),
        }))
    # Diagnostics only `a` reports: a detection time (numeric) and a flag (boolean).
    frames[0]["ctrl_fdd_time"] = onset + rng.uniform(0.1, 0.5, n)
    frames[0]["ctrl_detected"] = pd.array(np.arange(n) % 3 == 0, dtype="boolean")
    df = pd.concat(frames, ignore_index=True)
    df["ctrl_detected"] = df["ctrl_detected"].astype("boolean")
    return df


@pytest.fixture(scope="module")
def tables():
    df = _rollouts()
    summary = summarize(df, ["a", "b"], groups=GROUPS, n_resamples=50)
    paired = paired_table(df, ["a", "b"], groups=GROUPS, n_resamples=50)
    r, s = 2, 5
    record = {"t": np.tile(np.arange(s, dtype=float), (r, 1)),
              "state": np.zeros((r, s, len(CHANNELS))), "ref": np.ones((r, s, 3)),
              "U": np.zeros((r, s, 4)), "F": np.zeros((r, s, 4))}
    traces = trace_table("a", record, np.arange(r), np.full(r, np.inf))
    return {"summary": summary, "paired": paired, "traces": traces}


@pytest.mark.parametrize("table", ["summary", "paired", "traces"])
def test_every_column_is_documented_and_every_entry_is_a_column(tables, table):
    cols = list(tables[table].columns)
    assert undocumented(cols, table) == []
    # Both ways: no documented name (or family, group bounds aside) is missing from the
    # table, so the documentation follows the code that writes the table.
    for name, _, _ in TABLES[table]():
        if "<rollouts column>" in name:
            continue
        for p in _pattern(name):
            assert any(fnmatch.fnmatchcase(c, p) for c in cols), (table, name)
    # A made-up column, and another table's column, are not passed off as documented.
    other = {"summary": "diff", "paired": "d_success_p", "traces": "p_Jx"}[table]
    assert undocumented(["made_up", other], table) == ["made_up", other]


def test_units_of_the_families(tables):
    s = describe(tables["summary"].columns, "summary")
    assert s["rmse_mean_nocrash_lo"]["unit"] == "m" and "BCa" in s["rmse_mean_nocrash_lo"][
        "meaning"]
    assert s["success_hi"]["unit"] == "1" and "Wilson" in s["success_hi"]["meaning"]
    assert s["recovery_by_5s_hi"]["unit"] == "1" and s["recovery_km_median"]["unit"] == "s"
    assert s["detect_km_median_lo"]["unit"] == "s" and s["crash_km_median"]["unit"] == "s"
    assert s["d_rmse_all_lo"]["unit"] == "m" and s["effort_mean_nocrash"]["unit"] == "N^2"
    assert "ctrl_fdd_time_median" in s and s["ctrl_detected_rate"]["unit"] == "1"
    # A group's bounds carry the unit and meaning of the column they bin.
    assert s["fault_k_lo"]["unit"] == "1" and "loss of effectiveness" in s["fault_k_lo"][
        "meaning"]
    assert "faulty rotor" in s["fault_rotor"]["meaning"]
    p = describe(tables["paired"].columns, "paired")
    assert p["p_value"]["unit"] == "1" and "McNemar" in p["p_value"]["meaning"]
    t = describe(tables["traces"].columns, "traces")
    assert t["t"]["unit"] == "s" and t["thetad"]["unit"] == "rad/s" and t["F3"]["unit"] == "N"
    assert t["u1"]["unit"] == "m/s^2" and t["z_ref"]["unit"] == "m"
    with pytest.raises(ValueError, match="unknown table 'sumary'"):
        describe(["n"], "sumary")


def test_cli_prints_one_table_or_all_and_the_committed_docs_are_generated(capsys):
    assert main(["columns", "--table", "summary"]) == 0
    out = capsys.readouterr().out
    names = {line.split("  ")[0] for line in out.splitlines()}
    assert {"rmse_mean_nocrash", "d_success_p", "recovery_by_<t>s"} <= names
    assert "p_Jx" not in names and "diff" not in names
    assert main(["columns", "--table", "paired", "--format", "md"]) == 0
    md = capsys.readouterr().out
    assert "## `paired.parquet`" in md and "## `summary.parquet`" not in md
    assert re.search(r"^\| `p_value` \| 1 \| exact McNemar", md, re.M)
    assert main(["columns"]) == 0
    out = capsys.readouterr().out
    assert all(f"{t}.parquet" in out for t in TABLES)
    text = (ROOT / "docs" / "columns.md").read_text()
    assert text == markdown()
    assert all(f"## `{t}.parquet`" in text for t in TABLES)


def test_the_metadata_a_sweep_writes_reads_back(tables, tmp_path):
    """pandas keeps a frame's attrs in the Parquet schema; the sweep writes them this way."""
    from qbjax import atomic

    s = tables["summary"].copy()
    s.attrs = {"columns": json.dumps(describe(s.columns, "summary"))}
    atomic.write_parquet(s, tmp_path / "summary.parquet")
    back = json.loads(pd.read_parquet(tmp_path / "summary.parquet").attrs["columns"])
    assert set(back) == set(s.columns)
    assert back["crash_loss"]["unit"] == "m"
