"""`qbjax report` end to end on a tiny sweep: every file, tables that read back, bad inputs."""

import base64
import json
import re
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

from qbjax.cli.main import main
from qbjax.core.rollout import reference_rows
from qbjax.report import build_report, spearman
from qbjax.report import tables as T
from qbjax.study import parse_study
from qbjax.sweep import run as sweep
from qbjax.sweep import sim_config

TINY = {
    "name": "tiny",
    "seed": 7,
    "rollouts": 12,
    "controllers": ["smc", "bsc"],
    "sim": {"duration": 16.0, "altitude": 0.5},
    "uncertainty": {"m": {"dist": "uniform", "pct": 10}, "Jx": {"dist": "uniform", "pct": 10}},
    "fault": {"rotor": 4, "magnitude": {"dist": "uniform", "low": 0.0, "high": 0.5},
              "onset": {"dist": "uniform", "low": 6.0, "high": 12.0}},
    "success": {"crash_free": True, "max_err": 0.3},
    "groups": [{"by": "fault_k", "bins": [0.0, 0.25, 0.5]}],
    "stats": {"bootstrap": 200, "baseline": "smc"},
    "record": {"rollouts": 3, "every": 0.1},
}

FIGURES = ("error_envelope", "error_envelope_onset", "rmse_distribution", "success_overall",
           "success_vs_magnitude", "success_heatmap", "sensitivity")
TABLES = ("windows_x", "windows_y", "windows_z", "robustness", "robustness_fault_k", "paired",
          "sensitivity", "sobol", "time_to_event")
DATA = ("envelope", "envelope_onset", "success_by_fault_k", "success_grid", "windows")


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "tiny"
    sweep(TINY, out=out)
    return out


@pytest.fixture(scope="module")
def report(results, tmp_path_factory):
    out = tmp_path_factory.mktemp("rep") / "tiny"
    rc = main(["report", str(results), "--out", str(out), "--formats", "png,pdf"])
    assert rc == 0
    return out


def parse_markdown(path):
    lines = [ln for ln in path.read_text().splitlines() if ln.startswith("|")]
    cells = [[c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", ln)[1:-1]]
             for ln in lines]
    return cells[0], cells[2:]


def test_report_writes_every_listed_file(report):
    for name in FIGURES:
        png = (report / "figures" / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, name
        assert (report / "figures" / f"{name}.pdf").read_bytes()[:5] == b"%PDF-", name
    for name in TABLES:
        for ext in ("md", "tex", "csv"):
            assert (report / "tables" / f"{name}.{ext}").stat().st_size > 0, (name, ext)
    for name in DATA:
        assert (report / "tables" / f"{name}.csv").stat().st_size > 0, name
    index = json.loads((report / "report.json").read_text())
    for f in index["files"]:
        assert (report / f).is_file(), f
    assert set(index["figures"]) == set(FIGURES)
    # The study has no FDD: the report says so instead of drawing an empty figure.
    assert set(index["notes"]) == {"fdd_delay"}
    assert not (report / "figures" / "fdd_delay.png").exists()
    page = (report / "report.html").read_text()
    imgs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(imgs) == len(FIGURES)
    assert base64.b64decode(imgs[0])[:4] == b"\x89PNG"
    assert "scenario_hash" in page and "max_err: 0.3" in page and "fdd_delay" in page
    assert "figures/error_envelope.png" in (report / "report.md").read_text()
    assert not list(report.parent.glob(".tiny.tmp*"))  # the staging folder is gone


def test_tables_read_back_the_dataframes(results, report):
    r = pd.read_parquet(results / "rollouts.parquet")
    s = pd.read_parquet(results / "summary.parquet")
    study = parse_study(yaml.safe_load((results / "config.resolved.yaml").read_text()),
                        base=results, check_registry=False)
    ref, _ = reference_rows(sim_config(study))

    # Thesis layout: the CSV holds the numbers at full precision, the Markdown at 4 figures.
    csv = pd.read_csv(report / "tables" / "windows_y.csv", index_col=[0, 1])
    header, body = parse_markdown(report / "tables" / "windows_y.md")
    cols = [f"win_mean_{w}_y" for w in T.WINDOW_COLUMNS]
    expect = {("Ref", "Mean"): ref[:, 1]}
    for lab in ("smc", "bsc"):
        d = r[(r["controller"] == lab) & ~r["crashed"]]
        expect[(lab.upper(), "Mean")] = d[cols].mean().to_numpy()
        expect[(lab.upper(), "Variance")] = d[[c.replace("mean", "var") for c in cols]].mean(
        ).to_numpy()
    name = ""
    for cells in body:
        name = cells[0] or name
        want = expect[(name, cells[1])]
        np.testing.assert_allclose(csv.loc[(name, cells[1])].to_numpy(float), want,
                                   rtol=1e-14, atol=0, equal_nan=True)
        for text, v in zip(cells[2:], want, strict=True):
            if np.isnan(v):  # a window after the end of this short flight
                assert text == "–"
            else:
                assert float(text) == pytest.approx(v, rel=5e-4, abs=1e-12), (name, text, v)
    assert header[2:] == ["5-15", "15-30", "30-45", "45-60", "60-75", "overall"]

    # Robustness: the CSV equals the summary exactly; every printed interval reads back.
    rob = pd.read_csv(report / "tables" / "robustness.csv", index_col=0)
    alls = s[s["group"] == "all"].set_index("controller")
    for c in ("success_rate", "success_lo", "rmse_mean_nocrash", "rmse_mean_nocrash_hi",
              "rmse_cvar95_nocrash", "rmse_cvar95_all", "n_recovered"):
        for lab in ("smc", "bsc"):
            assert rob.loc[lab.upper(), c] == alls.loc[lab, c], c
    header, body = parse_markdown(report / "tables" / "robustness.md")
    col = header.index("RMSE mean | no crash [m]")
    k_succ = header.index("success [%]")
    k_rec = header.index("recovered | no crash")
    for cells in body:
        row = alls.loc[cells[0].lower()]
        m = ("rmse_mean_nocrash", "rmse_mean_nocrash_lo", "rmse_mean_nocrash_hi")
        v, lo, hi = T.parse_ci(cells[col])
        d = T.decimals_for([row[c] for c in m], 3)
        for a, c in zip((v, lo, hi), m, strict=True):
            assert abs(a - row[c]) <= 0.5 * 10.0**-d + 1e-15
        # Recovered / faulty crash-free flights, counted from the rollouts' censoring flag.
        rr = r[(r["controller"] == cells[0].lower()) & r["has_fault"] & ~r["crashed"]]
        assert cells[k_rec] == f"{int(rr['recovered'].sum())} / {len(rr)}"
        v, lo, hi = T.parse_ci(cells[k_succ])
        assert abs(v - 100 * row["success_rate"]) <= 0.05 + 1e-9
        assert abs(lo - 100 * row["success_lo"]) <= 0.05 + 1e-9
        assert int(cells[header.index("n")]) == row["n"] == 12


def test_figure_data_match_the_rollouts(results, report):
    r = pd.read_parquet(results / "rollouts.parquet")
    curve = pd.read_csv(report / "tables" / "success_by_fault_k.csv")
    for _, row in curve.iterrows():
        d = r[r["controller"] == row["controller"]]
        hi_ok = d["fault_k"] <= row["hi"] if row["hi"] == 0.5 else d["fault_k"] < row["hi"]
        m = (d["fault_k"] >= row["lo"]) & hi_ok
        assert row["n"] == m.sum() and row["k"] == d.loc[m, "success"].sum()
    assert curve.groupby("controller")["n"].sum().tolist() == [12, 12]
    sens = pd.read_csv(report / "tables" / "sensitivity.csv")
    assert set(sens["factor"]) == {"p_m", "p_Jx", "fault_k", "fault_onset"}
    from scipy.stats import spearmanr

    d = r[r["controller"] == "bsc"]
    y = np.where(d["crashed"], np.inf, d["rmse"])
    got = sens[(sens["controller"] == "bsc") & (sens["factor"] == "fault_k")].iloc[0]
    assert got["rho"] == pytest.approx(spearmanr(d["fault_k"], y).statistic, abs=1e-12)
    # The envelope is over every rollout (12 per controller), not the 3 recorded ones.
    env = pd.read_csv(report / "tables" / "envelope.csv")
    assert set(env["controller"]) == {"smc", "bsc"} and env["n"].max() == 12
    wide = pd.read_parquet(results / "envelope.parquet")
    tr = pd.read_parquet(results / "traces.parquet")
    crash = r.set_index(["controller", "rollout"])["crash_time"]
    t0 = tr[(tr["controller"] == "smc")]
    t0 = t0[t0["t"].to_numpy() <= crash.loc[list(zip(t0["controller"], t0["rollout"],
                                                      strict=True))].to_numpy()]
    long = (wide[wide["controller"] == "smc"].drop(columns="controller")
            .melt(id_vars="rollout", var_name="t", value_name="err").dropna())
    long["t"] = long["t"].astype(float).round(4)
    # its rows of the recorded rollouts are their trajectories' error, up to each crash
    mine = long.set_index(["rollout", "t"])["err"]
    key = list(zip(t0["rollout"], t0["t"].astype(float).round(4), strict=True))
    np.testing.assert_allclose(mine.loc[key].to_numpy(), t0["err"].to_numpy(), rtol=1e-6)
    assert len(mine) > len(t0)
    # and the drawn median is the median over the rollouts still flying at each time
    med = long.groupby("t")["err"].median()
    e = env[env["controller"] == "smc"]
    e = e.set_index(e["t"].round(4))["q50"]
    np.testing.assert_allclose(e.loc[med.index].to_numpy(), med.to_numpy(), rtol=1e-6)
    n = long.groupby("t")["err"].count()
    np.testing.assert_array_equal(n.loc[e.index].to_numpy(),
                                  env.loc[env["controller"] == "smc", "n"].to_numpy())


def test_spearman_interval_brackets_the_estimate():
    rng = np.random.default_rng(0)
    x = rng.random(200)
    rho, lo, hi = spearman(x, x + 0.3 * rng.random(200))
    assert lo < rho < hi and rho > 0.8
    assert np.isnan(spearman(x, np.ones(200))[0])


@pytest.mark.parametrize("name", ["summary.parquet", "rollouts.parquet", "manifest.json",
                                  "config.resolved.yaml", "traces.parquet",
                                  "envelope.parquet"])
def test_a_missing_file_is_named_and_nothing_is_written(results, tmp_path, capsys, name):
    bad = tmp_path / "res"
    shutil.copytree(results, bad, ignore=shutil.ignore_patterns("parts"))
    (bad / name).unlink()
    out = tmp_path / "rep"
    assert main(["report", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert name in err and "missing" in err
    assert not out.exists() and not list(tmp_path.glob(".rep*"))


def test_bad_out_and_formats_are_refused(results, tmp_path, capsys):
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep me")
    assert main(["report", str(results), "--out", str(other)]) == 2
    assert "not a qbjax report folder" in capsys.readouterr().err
    assert (other / "mine.txt").read_text() == "keep me"
    assert main(["report", str(results), "--out", str(tmp_path / "r"), "--formats", "svg"]) == 2
    assert "--formats" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nowhere")]) == 2


def test_fdd_columns_give_the_delay_figure_and_table(results, tmp_path):
    res = tmp_path / "res"
    shutil.copytree(results, res, ignore=shutil.ignore_patterns("parts"))
    r = pd.read_parquet(res / "rollouts.parquet")
    bsc = r["controller"] == "bsc"
    # Pretend bsc has an FDD: it detects each fault 0.1 + k s after onset on the right rotor,
    # and raises one false alarm before the onset of rollout 0.
    delay = 0.1 + r["fault_k"]
    r["ctrl_fdd_time"] = np.where(bsc, r["fault_onset"] + delay, np.nan)
    r.loc[bsc & (r["rollout"] == 0), "ctrl_fdd_time"] = 1.0
    r["ctrl_fdd_rotor"] = np.where(bsc, 4, 0)
    r.to_parquet(res / "rollouts.parquet", index=False)
    rep = build_report(res, tmp_path / "rep", formats=("png",))
    assert "fdd_delay" in rep.figures and "fdd" in rep.tables
    fdd = pd.read_csv(tmp_path / "rep" / "tables" / "fdd.csv")
    assert fdd["controller"].tolist() == ["bsc"]
    row = fdd.iloc[0]
    faulty = r[bsc & (r["fault_k"] > 0)]
    assert row["n_fault"] == len(faulty) and row["false_alarms"] == 1
    assert row["detected"] == len(faulty) - 1 and row["isolation_rate"] == 1.0
    want = np.median((0.1 + faulty["fault_k"])[faulty["rollout"] != 0])
    assert row["delay_median_detected"] == pytest.approx(want, rel=1e-9)
    # Every faulty flight but the false alarm is detected: no censoring, so the
    # Kaplan-Meier median is the sample median (an even count: midway, as np.median).
    assert row["never_detected"] == 0
    assert row["delay_km_median"] == pytest.approx(want, rel=1e-9)


def test_a_study_without_faults_or_traces_leaves_those_figures_out(results, tmp_path):
    res = tmp_path / "res"
    shutil.copytree(results, res, ignore=shutil.ignore_patterns("parts"))
    cfg = yaml.safe_load((res / "config.resolved.yaml").read_text())
    cfg.update(fault=None, groups=[], record={"rollouts": 0, "every": 0.1},
               uncertainty={})
    (res / "config.resolved.yaml").write_text(yaml.safe_dump(cfg))
    (res / "traces.parquet").unlink()
    r = pd.read_parquet(res / "rollouts.parquet")
    r["fault_rotor"], r["fault_k"], r["fault_onset"] = 0, 0.0, np.inf
    for c in ("p_m", "p_Jx"):
        r[c] = r[c].iloc[0]
    r.to_parquet(res / "rollouts.parquet", index=False)
    rep = build_report(res, tmp_path / "rep", formats=("png",))
    gone = {"error_envelope", "success_vs_magnitude", "success_heatmap", "sensitivity",
            "fdd_delay"}
    assert gone <= set(rep.notes) and not gone & set(rep.figures)
    assert {"rmse_distribution", "success_overall"} <= set(rep.figures)
    assert sorted(p.stem for p in (tmp_path / "rep" / "figures").glob("*.png")) == sorted(
        rep.figures)
    assert "record.rollouts" in rep.notes["error_envelope"]


def test_tuning_folder_gives_history_and_before_after(tmp_path):
    from qbjax.tune import compare

    folder = tmp_path / "tuning"
    folder.mkdir()
    steps = np.arange(12)
    hist = pd.DataFrame({"controller": "smc", "method": "gradient", "step": steps,
                         "rollouts": 8 * (steps + 1), "loss": 0.05 / (1 + steps),
                         "val_loss": np.where(steps % 3 == 2, 0.04 / (1 + steps), np.nan)})
    hist.to_parquet(folder / "history.parquet", index=False)
    base = hist.assign(method="cmaes", loss=0.06 / (1 + 0.5 * steps))
    base.to_parquet(folder / "baseline_history.parquet", index=False)
    rng = np.random.default_rng(3)
    n = 40
    rm = 0.02 + 0.005 * rng.random(n)
    held = pd.concat([
        pd.DataFrame({"gains": "default", "scenario": np.arange(n), "rmse": rm,
                      "crashed": rng.random(n) < 0.1, "cost": rm + 0.01}),
        pd.DataFrame({"gains": "tuned", "scenario": np.arange(n), "rmse": rm - 0.004,
                      "crashed": np.zeros(n, bool), "cost": rm + 0.005}),
    ], ignore_index=True)
    held.to_parquet(folder / "heldout.parquet", index=False)
    (folder / "gains.yaml").write_text("meta: {controller: smc}\nlam: [1, 2, 3, 4, 5, 6]\n")
    rep = build_report(folder, tmp_path / "rep", formats=("png",))
    assert rep.kind == "tuning" and "tuning_history" in rep.figures
    assert {"before_after", "gains"} <= set(rep.tables)
    want = compare(held, "default", "tuned", n_resamples=2000, seed=0)
    header, body = parse_markdown(tmp_path / "rep" / "tables" / "before_after.md")
    cells = dict(zip(header, body[0], strict=True))
    v, lo, hi = T.parse_ci(cells["ΔRMSE [m]"])
    d = T.decimals_for([want["d_rmse"], want["d_rmse_lo"], want["d_rmse_hi"]], 3)
    assert abs(v - want["d_rmse"]) <= 0.5 * 10.0**-d
    v, _, _ = T.parse_ci(cells["crash before [%]"])
    assert v == pytest.approx(100 * want["crash_a"], abs=0.05)
    g = pd.read_csv(tmp_path / "rep" / "tables" / "gains.csv", index_col=[0, 1])
    assert g.loc[("lam", 3), "tuned"] == 3 and "default" in g.columns


def test_gains_flown_are_checked_against_the_defaults(results, tmp_path):
    from qbjax.core.controllers import get_controller
    from qbjax.report import gains_flown, load_sweep
    from qbjax.study import save_gains

    res = tmp_path / "res"
    shutil.copytree(results, res, ignore=shutil.ignore_patterns("parts"))
    g = get_controller("bsc").default_gains()
    save_gains("bsc", g, res / "gains" / "bsc.yaml", meta={"source": "anything"})
    assert gains_flown(load_sweep(res))["bsc"] == "default"
    save_gains("bsc", type(g)(**{f: 2 * getattr(g, f) for f in g.__dataclass_fields__}),
               res / "gains" / "bsc.yaml")
    assert gains_flown(load_sweep(res))["bsc"] != "default"


def test_the_report_reads_a_sweep_through_the_sweeps_folder_model(results):
    # One model of a results folder: the report's loader returns the sweep's SweepResult
    # itself, not a copy of its fields (test_sweep checks that both read the same data).
    from qbjax.report import load_sweep
    from qbjax.sweep import SweepResult

    loaded = load_sweep(results)
    assert type(loaded) is SweepResult and loaded.complete


def test_sensitivity_enters_phases_as_sine_and_cosine_and_corrects_for_many_tests():
    from qbjax.report import sensitivity_table

    rng = np.random.default_rng(3)
    n = 400
    phase = rng.uniform(0, 2 * np.pi, n)
    noise = rng.random((8, n))  # factors that do nothing
    df = pd.DataFrame({"controller": "smc", "rollout": np.arange(n), "dist_gyro_phase": phase,
                       **{f"p_f{i}": noise[i] for i in range(8)},
                       "rmse": 0.05 + 0.01 * np.cos(phase) + 0.001 * rng.random(n),
                       "crashed": False})
    factors = ["dist_gyro_phase"] + [f"p_f{i}" for i in range(8)]
    s = sensitivity_table(df, ["smc"], factors, n_resamples=100).set_index("term")
    assert {"dist_gyro_phase sin", "dist_gyro_phase cos"} <= set(s.index)
    assert "dist_gyro_phase" not in s.index  # never the raw angle
    assert s.loc["dist_gyro_phase cos", "rho"] > 0.9
    assert bool(s.loc["dist_gyro_phase cos", "significant"])
    # Holm over the 10 terms: each adjusted p is at least the raw one, and the order of
    # the p-values is kept.
    assert np.all(s["p_holm"] >= s["p"] - 1e-15) and len(s) == 10
    order = np.argsort(s["p"].to_numpy())
    assert np.all(np.diff(s["p_holm"].to_numpy()[order]) >= -1e-15)
    assert not s.drop(index=["dist_gyro_phase cos", "dist_gyro_phase sin"])["significant"].any()
    # The Sobol index bins the phase itself: high for it, about 0 for the others.
    assert s.loc["dist_gyro_phase cos", "sobol"] > 0.9
    assert s.loc["dist_gyro_phase sin", "sobol"] == s.loc["dist_gyro_phase cos", "sobol"]
    assert s.drop(index=["dist_gyro_phase cos", "dist_gyro_phase sin"])["sobol"].abs().max() \
        < 0.1


def test_heatmap_prints_n_in_every_cell_and_greys_small_cells():
    from qbjax.report.figures import sweep as rf

    xe, ye = np.array([0.0, 0.3, 0.6]), np.array([10.0, 40.0, 70.0])
    n = np.array([[25, 5], [0, 40]])
    rate = np.array([[0.8, 1.0], [np.nan, 0.5]])
    fig = rf.heatmap_figure({"smc": (xe, ye, rate, n)}, ["smc"], {"smc": "SMC"}, "k", "onset",
                            min_n=20)
    texts = sorted(t.get_text() for t in fig.axes[0].texts)
    # Rate and n where n >= 20, n only where fewer, nothing in the empty cell.
    assert texts == sorted(["80\nn=25", "n=5", "50\nn=40"])
    # The coloured mesh leaves the small and empty cells out (masked).
    mesh = fig.axes[0].collections[-1]
    assert int(np.ma.count(mesh.get_array())) == 2
    import matplotlib.pyplot as plt

    plt.close(fig)
