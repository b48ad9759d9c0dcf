"""The results folder of a sweep: its layout, its checksummed parts, and the one loaded model.

A sweep writes one folder (``<output>/``); everything that reads or writes one (the sweep
itself, ``qbjax report``, tuning's held-out sweeps) goes through this module, so that the
folder has one description::

    config.resolved.yaml     the complete study; `qbjax sweep` on it repeats the sweep
    gains/<label>.yaml       the gains each controller flew (the resolved config uses these)
    manifest.json            hashes, seed, versions, commit, devices, timings, throughput
                             (`qbjax.sweep.manifest`); written last: its presence marks a
                             finished folder
    rollouts.parquet         one row per (controller, rollout) (`qbjax.sweep.columns`)
    summary.parquet, .csv    per (group, bin, controller): `qbjax.stats.summarize`
    paired.parquet, .csv     paired differences of every two controllers (`paired_table`)
    traces.parquet           decimated trajectories of the first `record.rollouts` scenarios
    envelope.parquet         |position error| of every rollout every `record.every` seconds
                             (one row per (controller, rollout), one column per time; NaN
                             after a crash)
    parts/state.json         scenario hash and chunk size the parts belong to
    parts/<label>/c000000.parquet   one chunk of one controller (rollouts rows; checksum
                                    and provenance in the Parquet metadata)
    parts/<label>/traces-<n>-<every>.parquet   that controller's recorded trajectories
    parts/<label>/envelope-<every>-c000000.parquet   one chunk's error envelope rows
    parts/run-<role>.json    each run of a role (all, shard-I-of-N, process-I-of-N): timing,
                             pid, host, the chunks it flew, parts flown again, its stop
    .sweep.lock, .sweep.lock.d/<role>   the folder's locks (`qbjax.sweep.lock`)

`SweepResult.load` reads a finished folder (or, with ``partial=True``, one whose sweep has
not finished: the rollouts of the parts flown so far) into a `SweepResult`, the one model
of a results folder: what `qbjax.sweep.run` returns, what the report draws from.

Parts carry their own checksum and provenance (`qbjax.sweep.parts`). Every file is written
atomically (`qbjax.atomic`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from qbjax import atomic
from qbjax.errors import ConfigError
from qbjax.sweep.lock import LOCK_DIR, LOCK_FILE
from qbjax.sweep.parts import PartError, PartMeta, read_part

if TYPE_CHECKING:
    from qbjax.study import Study

FORMAT = 1
"""Layout of a results folder (``manifest.json`` and ``parts/state.json`` say which)."""

CONFIG = "config.resolved.yaml"
MANIFEST = "manifest.json"
ROLLOUTS = "rollouts.parquet"
SUMMARY = "summary.parquet"
PAIRED = "paired.parquet"
TRACES = "traces.parquet"
ENVELOPE = "envelope.parquet"
GAINS = "gains"
PARTS = "parts"

OUTPUT_FILES = (ROLLOUTS, SUMMARY, "summary.csv", PAIRED, "paired.csv", TRACES, ENVELOPE,
                MANIFEST, CONFIG)
"""The files a sweep writes at the top of its folder (besides ``gains/`` and ``parts/``)."""

FINISHED_FILES = (CONFIG, MANIFEST, ROLLOUTS, SUMMARY, PAIRED)
"""Files every finished folder holds (``traces.parquet`` too when the study recorded any)."""

REQUIRED_COLUMNS = ("controller", "rollout", "crashed", "crash_time", "rmse", "max_err",
                    "success", "fault_rotor", "fault_k", "fault_onset")
"""Rollouts columns every loaded folder has (a folder without them is of another version)."""


class FolderError(ConfigError):
    """A results folder that cannot be read: the message names the file and the problem."""


class MissingFile(FolderError, FileNotFoundError):
    """A file the folder must hold is missing (an unfinished sweep, or not a results folder)."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """The paths of one results folder."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    def __truediv__(self, name: str) -> Path:
        return self.root / name

    @property
    def parts(self) -> Path:
        return self.root / PARTS

    @property
    def state(self) -> Path:
        return self.root / PARTS / "state.json"

    def gains(self, label: str) -> Path:
        return self.root / GAINS / f"{label}.yaml"

    def part(self, label: str, chunk: int) -> Path:
        return self.root / PARTS / label / f"c{chunk:06d}.parquet"

    def traces_part(self, label: str, name: str) -> Path:
        return self.root / PARTS / label / name

    def envelope_part(self, label: str, name: str, chunk: int) -> Path:
        return self.root / PARTS / label / f"{name}-c{chunk:06d}.parquet"

    def run_record(self, role: str) -> Path:
        return self.root / PARTS / f"run-{role}.json"


def traces_part_name(rollouts: int, every: float) -> str:
    """The traces part of a record setting (another setting records anew)."""
    return f"traces-{rollouts}-{every:g}.parquet"


def envelope_part_name(every: float) -> str:
    """The stem of the envelope parts of a record step (another step records anew)."""
    return f"envelope-{every:g}"


def envelope_times(every: float, samples: int) -> list[str]:
    """Column names of the envelope table: the sample times [s], as short decimals."""
    import numpy as np

    return [np.format_float_positional(round(k * every, 9), trim="-") for k in range(samples)]


def package_version() -> str:
    """The installed qbjax version (what a part records of who wrote it)."""
    from importlib import metadata

    try:
        return metadata.version("qbjax")
    except metadata.PackageNotFoundError:
        return "absent"


def read_parquet(path: str | os.PathLike) -> pd.DataFrame:
    """A Parquet table as written here (pyarrow; ``attrs["columns"]`` as written)."""
    return pd.read_parquet(path, engine="pyarrow")


# --- The folder's state while a sweep writes it ------------------------------------------


def read_state(folder: str | os.PathLike) -> dict | None:
    """``parts/state.json`` (scenario hash, chunk size, rollouts, controllers), or None."""
    path = Layout(folder).state
    return json.loads(path.read_text()) if path.is_file() else None


def write_state(folder: str | os.PathLike, hashes: Mapping[str, str], chunk: int,
                rollouts: int, labels: list[str]) -> None:
    atomic.write_json({"format": FORMAT, "scenario_hash": hashes["scenario"],
                       "config_hash": hashes["config"], "chunk": chunk,
                       "rollouts": rollouts, "controllers": list(labels)},
                      Layout(folder).state)


def write_study(folder: str | os.PathLike, study, gains: Mapping[str, Any],
                gains_src: Mapping[str, str]) -> None:
    """The study beside its results: ``gains/<label>.yaml`` (the gains each controller
    flies, with their source) and ``config.resolved.yaml`` (the study, naming those files),
    on which `qbjax sweep` repeats the sweep."""
    from qbjax.study import save_gains, study_to_dict

    lay = Layout(folder)
    for spec in study.controllers:
        save_gains(spec.name, gains[spec.label], lay.gains(spec.label),
                   meta={"label": spec.label, "source": gains_src[spec.label]})
    labels = [c.label for c in study.controllers]
    atomic.write_yaml(study_to_dict(study, gains_paths={c: f"{GAINS}/{c}.yaml" for c in labels}),
                      lay / CONFIG)


def check_folder(folder: Path, scenario_hash: str, force: bool) -> dict | None:
    """The parts state to resume from (None: start afresh); errors on a foreign folder."""
    state = read_state(folder)
    if state is not None:
        if state.get("scenario_hash") == scenario_hash and state.get("format") == FORMAT:
            return state
        if not force:
            raise ConfigError(
                f"{folder}: holds the parts of a different study (scenario hash "
                f"{state.get('scenario_hash')}, this one {scenario_hash}); rerun with --force "
                "to replace them, or choose another --out"
            )
        return None
    if folder.exists() and any(folder.iterdir()) and not force:
        known = set(OUTPUT_FILES) | {PARTS, GAINS, LOCK_FILE, LOCK_DIR}
        foreign = sorted(p.name for p in folder.iterdir() if p.name not in known)
        if foreign or (folder / MANIFEST).exists():
            raise ConfigError(
                f"{folder}: exists and is not this sweep's results folder "
                f"({', '.join(foreign[:3]) or 'a finished sweep without parts'}); choose "
                "another --out, or --force to write into it"
            )
    return None


def clear(folder: Path) -> None:
    """Remove what a sweep writes (and nothing else) from `folder`."""
    for name in OUTPUT_FILES:
        (folder / name).unlink(missing_ok=True)
    for sub in (PARTS, GAINS):
        if (folder / sub).is_dir():
            shutil.rmtree(folder / sub)


def complete(folder: Path, labels: Iterable[str], n_chunks: int, traces: str | None,
             envelope: str | None = None) -> bool:
    """Whether every part of the sweep is there (each one is checked at the merge)."""
    lay = Layout(folder)
    for lab in labels:
        if traces and not lay.traces_part(lab, traces).is_file():
            return False
        if not all(lay.part(lab, c).is_file() for c in range(n_chunks)):
            return False
        if envelope and not all(lay.envelope_part(lab, envelope, c).is_file()
                                for c in range(n_chunks)):
            return False
    return True


def append_run(folder: Path, role: str, rec: Mapping[str, Any]) -> None:
    """Add one run's record to its role's ``parts/run-<role>.json``."""
    path = Layout(folder).run_record(role)
    runs = json.loads(path.read_text()) if path.is_file() else []
    runs.append(dict(rec))
    atomic.write_json(runs, path)


def read_runs(folder: Path) -> list[dict[str, Any]]:
    """Every run's record of every role, in the order they started."""
    runs = []
    for p in sorted(Layout(folder).parts.glob("run-*.json")):
        runs.extend(json.loads(p.read_text()))
    runs.sort(key=lambda r: r.get("started", ""))
    return runs


# --- The loaded model --------------------------------------------------------------------


def read_table(path: Path) -> pd.DataFrame:
    try:
        return read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad input file
        raise FolderError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None


def read_text(path: Path, parse):
    try:
        return parse(path.read_text(encoding="utf-8"))
    except Exception as exc:  # noqa: BLE001
        raise FolderError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None


def _missing(folder: Path, name: str) -> MissingFile:
    return MissingFile(f"{folder / name}: missing; {folder} is not a finished sweep results "
                       "folder")


@dataclasses.dataclass
class SweepResult:
    """A sweep's results folder, read and checked: the one model every reader uses.

    Attributes:
        folder: the results folder.
        rollouts: one row per (controller, rollout) (`qbjax.sweep.columns`).
        summary: per (group, bin, controller) statistics (`qbjax.stats.summarize`); None
            in a partial load.
        paired: paired differences between controllers (`qbjax.stats.paired_table`); None
            in a partial load.
        traces: decimated trajectories of the recorded rollouts, or None (none recorded,
            or a partial load).
        envelope: |position error| of every rollout at the recorded times (columns
            controller, rollout, then one per time [s], NaN once the rollout has crashed;
            `envelope_matrix`), or None (``record.envelope`` off, a folder of a qbjax
            before it, or a partial load).
        manifest: provenance, timings and throughput (`qbjax.sweep.manifest`); None in a
            partial load.
        config: the resolved study, as plain data (``config.resolved.yaml``).
        config_text: that file's text, as written.
        study: the resolved study, parsed (`qbjax.study.Study`).
        labels: the study's controllers that have rows, in study order.
        complete: the sweep finished (merged tables, manifest); False for a partial load
            of a folder still being flown.
    """

    folder: Path
    rollouts: pd.DataFrame
    summary: pd.DataFrame | None
    paired: pd.DataFrame | None
    traces: pd.DataFrame | None
    manifest: dict[str, Any] | None
    config: dict[str, Any]
    config_text: str
    study: Study
    labels: list[str]
    complete: bool = True
    envelope: pd.DataFrame | None = None

    @classmethod
    def load(cls, folder: str | os.PathLike, *, partial: bool = False) -> SweepResult:
        """Read a results folder back.

        Args:
            folder: the results folder.
            partial: a folder whose sweep has not finished is read too: its rollouts are
                the parts flown so far that pass their checksum (others are left out, and
                nothing in the folder is changed), with the study's success column; the
                summary, paired, traces and manifest are None.

        Raises:
            MissingFile: naming the first missing file (a FileNotFoundError and a
                ConfigError).
            FolderError: naming a file (or rollouts column) that is unreadable or of
                another qbjax version.
        """
        import yaml

        from qbjax.study import parse_study

        folder = Path(folder)
        if not folder.is_dir():
            raise MissingFile(f"{folder}: no such results folder")
        finished = (folder / MANIFEST).is_file()
        need = FINISHED_FILES if finished or not partial else (CONFIG,)
        for name in need:
            if not (folder / name).is_file():
                raise _missing(folder, name)
        cfg_path = folder / CONFIG
        config_text = read_text(cfg_path, str)
        config = read_text(cfg_path, yaml.safe_load)
        if not isinstance(config, Mapping):
            raise FolderError(f"{cfg_path}: not a study config")
        study = parse_study(config, file=str(cfg_path), base=folder, check_registry=False)
        if finished:
            manifest = read_text(folder / MANIFEST, json.loads)
            rollouts = read_table(folder / ROLLOUTS)
            summary = read_table(folder / SUMMARY)
            paired = read_table(folder / PAIRED)
            traces = None
            if study.record.rollouts > 0:
                if not (folder / TRACES).is_file():
                    raise _missing(folder, TRACES)
                traces = read_table(folder / TRACES)
            envelope = None
            # (a folder of a qbjax before the envelope has no `record.envelope` key)
            if study.record.envelope and "envelope" in (config.get("record") or {}):
                if not (folder / ENVELOPE).is_file():
                    raise _missing(folder, ENVELOPE)
                envelope = read_table(folder / ENVELOPE)
        else:
            manifest = summary = paired = traces = envelope = None
            rollouts = _partial_rollouts(folder, study)
        for c in REQUIRED_COLUMNS:
            if c not in rollouts.columns:
                raise FolderError(f"{folder / ROLLOUTS}: no column {c!r}; written by another "
                                  "qbjax version? rerun the sweep")
        labels = [c.label for c in study.controllers
                  if (rollouts["controller"] == c.label).any()]
        if not labels and finished:
            raise FolderError(f"{folder / ROLLOUTS}: no rows of the study's controllers")
        return cls(folder=folder, rollouts=rollouts, summary=summary, paired=paired,
                   traces=traces, manifest=manifest, config=dict(config),
                   config_text=config_text, study=study, labels=labels, complete=finished,
                   envelope=envelope)

    def envelope_matrix(self, label: str):
        """One controller's error envelope as arrays: ``(t, rollouts, E)``.

        ``t`` (samples,) [s]; ``rollouts`` (n,) the rollout indices; ``E`` (n, samples)
        float32 |position error| [m], NaN once the rollout has crashed. None when the
        folder has no envelope or no rows of `label`.
        """
        import numpy as np

        if self.envelope is None:
            return None
        rows = self.envelope[self.envelope["controller"] == label]
        if rows.empty:
            return None
        cols = [c for c in self.envelope.columns if c not in ("controller", "rollout")]
        return (np.asarray(cols, dtype=np.float64), rows["rollout"].to_numpy(np.int64),
                rows[cols].to_numpy(np.float32))

    def _repr_html_(self) -> str:
        """The whole-study summary as an HTML table (what Jupyter shows for a result)."""
        import html

        if self.summary is None:
            return (f"<p>{html.escape(str(self.folder))}: unfinished sweep, "
                    f"{len(self.rollouts)} rollouts flown so far</p>")
        s = self.summary[self.summary["group"] == "all"]
        names = {"controller": "controller", "n": "n", "success_rate": "success",
                 "crash_rate": "crash rate", "rmse_mean_nocrash": "RMSE mean, no crash [m]",
                 "rmse_p95_nocrash": "RMSE p95, no crash [m]",
                 "max_err_p95_nocrash": "max err p95, no crash [m]",
                 "rmse_mean_all": "RMSE mean, crash = loss [m]",
                 "recovery_km_median": "recovery median [s]",
                 "effort_mean_nocrash": "effort, no crash [N^2]"}
        names = {k: v for k, v in names.items() if k in s.columns}
        table = s[list(names)].rename(columns=names).to_html(
            index=False, float_format=lambda v: f"{v:.4g}", na_rep="-")
        head = (f"<p><b>{html.escape(str(self.manifest.get('study', '')))}</b>: "
                f"{self.manifest.get('rollouts_per_controller', '')} rollouts per controller "
                f"in {html.escape(str(self.folder))}</p>")
        return head + table

    def table(self, group: str = "all") -> str:
        """The summary of one group as a terminal table."""
        if self.summary is None:
            return "(unfinished sweep: no summary yet)"
        return format_summary(self.summary, group)


def _partial_rollouts(folder: Path, study) -> pd.DataFrame:
    """The rows of the parts flown so far that pass their checks, with ``success``."""
    from qbjax.sweep.columns import success_column

    state = read_state(folder)
    frames = []
    if state is not None and state.get("format") == FORMAT:
        meta = PartMeta(int(state["rollouts"]), int(state["chunk"]), state["scenario_hash"],
                        None)
        lay = Layout(folder)
        n_chunks = -(-int(state["rollouts"]) // int(state["chunk"]))
        for spec in study.controllers:
            for c in range(n_chunks):
                path = lay.part(spec.label, c)
                if path.is_file():
                    try:
                        frames.append(read_part(path, meta.chunk(spec.label, c)))
                    except PartError:
                        pass  # flown again by the sweep's next run; not ours to remove
    if not frames:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in REQUIRED_COLUMNS})
    df = pd.concat(frames, ignore_index=True)
    df["success"] = success_column(df, study)
    return df


def format_summary(summary: pd.DataFrame, group: str = "all") -> str:
    """A compact text table of the summary rows of `group`.

    Headers say what a figure is conditional on: ``| no crash`` over the crash-free
    rollouts, ``| all`` over every rollout with a crash counted as the summary's
    ``crash_loss``.
    """
    s = summary[summary["group"] == group]
    if s.empty:
        return "(no rows)"

    def pct(v):
        return "-" if v != v else f"{100 * v:.1f}"

    def num(v, d=4):
        return "-" if v != v else f"{v:.{d}g}"

    def get(r, *names):  # summaries written before the _nocrash names
        for k in names:
            if k in r.index:
                return r[k]
        return math.nan

    rows = []
    for _, r in s.iterrows():
        row = {"controller": r["controller"]}
        if group != "all":
            row["bin"] = r["bin"]
        row.update({
            "n": int(r["n"]),
            "success %": f"{pct(r['success_rate'])} [{pct(r['success_lo'])}, "
                         f"{pct(r['success_hi'])}]",
            "crash %": pct(r["crash_rate"]),
            "RMSE mean | no crash [m]": (
                f"{num(get(r, 'rmse_mean_nocrash', 'rmse_mean'))} "
                f"[{num(get(r, 'rmse_mean_nocrash_lo', 'rmse_mean_lo'))}, "
                f"{num(get(r, 'rmse_mean_nocrash_hi', 'rmse_mean_hi'))}]"),
            "RMSE p95 | no crash": num(get(r, "rmse_p95_nocrash", "rmse_p95")),
            "RMSE CVaR95 | all": num(get(r, "rmse_cvar95_all")),
            "max err p95 | no crash": num(get(r, "max_err_p95_nocrash", "max_err_p95")),
            "recovered": (f"{int(r['n_recovered'])}/"
                          f"{int(r['n_recovered'] + r['n_not_recovered'])}"
                          if get(r, "n_recovered") == get(r, "n_recovered") else "-"),
            "recovery KM median [s]": num(get(r, "recovery_km_median"), 3),
            "effort | no crash [N^2]": num(get(r, "effort_mean_nocrash", "effort_mean")),
        })
        if r["controller"] != r["baseline"]:
            row["dRMSE | both no crash, vs " + str(r["baseline"])] = (
                f"{num(get(r, 'd_rmse_nocrash', 'd_rmse'), 3)} "
                f"[{num(get(r, 'd_rmse_nocrash_lo', 'd_rmse_lo'), 3)}, "
                f"{num(get(r, 'd_rmse_nocrash_hi', 'd_rmse_hi'), 3)}]"
            )
        rows.append(row)
    return pd.DataFrame(rows).fillna("").to_string(index=False)
