"""Reading a results folder for a report, checked before anything is written.

A sweep's folder is read by the sweep's own folder model (`load_sweep` returns a
`qbjax.sweep.folder.SweepResult`, the one model every reader uses); a tuning run's by
`load_tuning` (-> `TuningData`). A missing or unreadable file is a `ConfigError` naming it.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from qbjax.errors import ConfigError
from qbjax.sweep.folder import FINISHED_FILES, Layout, SweepResult, read_table, read_text

TUNING_HISTORY = ("history.parquet", "history.csv")


def _missing(folder: Path, name: str, what: str) -> ConfigError:
    return ConfigError(f"{folder / name}: missing; {folder} is not a complete {what} results "
                       f"folder (a report needs {name})")


def result_kind(folder: str | os.PathLike) -> str:
    """``"sweep"`` or ``"tuning"``: what a results folder holds (ConfigError if neither)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such results folder")
    if any((folder / n).is_file() for n in TUNING_HISTORY):
        return "tuning"
    if any((folder / n).exists() for n in FINISHED_FILES):
        return "sweep"
    raise ConfigError(f"{folder}: neither a sweep results folder (no "
                      f"{', '.join(FINISHED_FILES)}) nor a tuning one (no "
                      f"{' or '.join(TUNING_HISTORY)})")


def load_sweep(folder: str | os.PathLike) -> SweepResult:
    """Read a finished sweep results folder for a report (`SweepResult.load`).

    Raises:
        ConfigError: naming the first file (or rollouts column) that is missing or
            unreadable (`qbjax.sweep.folder.MissingFile` / `FolderError`); nothing has been
            written when it is raised.
    """
    return SweepResult.load(folder)


def gains_flown(s: SweepResult) -> dict[str, str]:
    """Per controller: "default" when the gains it flew (the results folder's
    ``gains/<label>.yaml``) equal its ``default_gains()``, else the file they came from."""
    from qbjax.core.controllers import get_controller
    from qbjax.study import gains_to_data

    src = {c.get("label"): str(c.get("gains", "")) for c in s.manifest.get("controllers") or []}
    out = {}
    for spec in s.study.controllers:
        if spec.label not in s.labels:
            continue
        path = Layout(s.folder).gains(spec.label)
        try:
            flown = read_text(path, yaml.safe_load) if path.is_file() else None
            default = gains_to_data(get_controller(spec.name).default_gains())
        except (ConfigError, ImportError):
            flown, default = None, None
        if flown is not None and default is not None and _same_gains(flown, default):
            out[spec.label] = "default"
        else:
            out[spec.label] = src.get(spec.label) or (str(path) if flown else "unknown")
    return out


def _same_gains(a: Mapping, b: Mapping) -> bool:
    for k, v in b.items():
        if isinstance(v, Mapping):
            if not isinstance(a.get(k), Mapping) or not _same_gains(a[k], v):
                return False
        elif k not in a or np.shape(a[k]) != np.shape(v) or not np.allclose(
                np.asarray(a[k], float), np.asarray(v, float), rtol=1e-6, atol=0):
            return False
    return True


@dataclasses.dataclass
class TuningData:
    folder: Path
    histories: dict[str, pd.DataFrame]
    heldout: pd.DataFrame | None
    heldout_summary: pd.DataFrame | None
    gains: dict[str, dict[str, Any]]
    controller: str | None
    config_text: str
    manifest: dict[str, Any]


def load_tuning(folder: str | os.PathLike) -> TuningData:
    """Read a tuning results folder (the layout `qbjax tune` writes).

    Reads ``history.parquet`` (or ``.csv``: one row per gradient step) and, when present,
    ``baseline_history.*`` (the gradient-free baseline, one row per generation),
    ``heldout.parquet`` (per-scenario metrics of each candidate's gains on the held-out
    test set: gains, scenario, rmse, crashed, cost, ...), ``heldout_summary.csv``
    (`qbjax.tune.compare` of each candidate against the default gains), the gains
    files ``gains.yaml`` and ``baseline_gains.yaml``, and the settings ``resolved.yaml``.

    Raises:
        ConfigError: the history is missing or a file is unreadable (named).
    """
    folder = Path(folder)

    def first(stem, exts=(".parquet", ".csv")):
        for ext in exts:
            if (folder / f"{stem}{ext}").is_file():
                return read_table(folder / f"{stem}{ext}")
        return None

    hist = first("history")
    if hist is None:
        raise _missing(folder, "history.parquet", "tuning")
    method = str(hist["method"].iloc[0]) if "method" in hist and len(hist) else "gradient"
    histories = {method: hist}
    b = first("baseline_history")
    if b is not None:
        m = str(b["method"].iloc[0]) if "method" in b and len(b) else "baseline"
        histories[m if m != method else f"{m} baseline"] = b
    heldout = first("heldout")
    if heldout is not None:
        for c in ("gains", "scenario", "rmse", "crashed"):
            if c not in heldout.columns:
                raise ConfigError(f"{folder / 'heldout.parquet'}: no column {c!r}")
    summary = first("heldout_summary", (".csv", ".parquet"))
    controller = str(hist["controller"].iloc[0]) if "controller" in hist and len(hist) else None
    config_text = ""
    for name in ("resolved.yaml", "config.resolved.yaml"):
        if (folder / name).is_file():
            config_text = (folder / name).read_text()
            break
    gains = {}
    for label, name in (("tuned", "gains.yaml"), ("baseline", "baseline_gains.yaml")):
        if (folder / name).is_file():
            g = read_text(folder / name, yaml.safe_load)
            if isinstance(g, Mapping):
                gains[label] = {k: v for k, v in g.items() if k != "meta"}
                controller = controller or (g.get("meta") or {}).get("controller")
    if gains and controller is not None:
        start = "default"
        if config_text:
            cfg = yaml.safe_load(config_text) or {}
            start = ((cfg.get("tune") or {}).get("start")) or "default"
        try:
            from qbjax.core.controllers import get_controller
            from qbjax.study import gains_to_data, load_gains

            g0 = (get_controller(controller).default_gains() if start == "default"
                  else load_gains(controller, start))
            gains = {"default" if start == "default" else "start": gains_to_data(g0), **gains}
        except (ConfigError, ImportError):
            pass  # the starting gains are unknown here; the table shows what was tuned
    man = folder / "manifest.json"
    manifest = read_text(man, json.loads) if man.is_file() else {}
    return TuningData(folder, histories, heldout, summary, gains, controller, config_text,
                      manifest)
