"""The report driver: `build_report` reads a results folder, writes its figures, tables and
pages into a staging folder and moves the finished report into place (`qbjax report` is
a thin layer over it). The package docstring (`qbjax.report`) lists what a report holds.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

from qbjax import atomic
from qbjax.errors import ConfigError
from qbjax.report.load import load_sweep, load_tuning, result_kind
from qbjax.report.page import Writer, write_pages
from qbjax.report.sections import sweep_sections, tuning_sections

FIGURE_FORMATS = ("png", "pdf")


MIN_CELL_N = 20
"""Fewest rollouts a heat-map cell needs to be coloured as a rate (a Wilson interval on
fewer spans tens of percentage points)."""


@dataclasses.dataclass
class Report:
    """A written report.

    Attributes:
        folder: the report folder.
        kind: "sweep" or "tuning".
        files: every file written, relative to `folder`.
        figures: figure name -> caption, for those drawn.
        tables: table name -> caption.
        notes: figure or table name -> why it was left out.
    """

    folder: Path
    kind: str
    files: list[str]
    figures: dict[str, str]
    tables: dict[str, str]
    notes: dict[str, str]


def default_out(results: str | os.PathLike) -> Path:
    """Where a report goes by default: next to the results it reads, ``<results>/report``
    (``results/fault15`` -> ``results/fault15/report``), so that reporting one study never
    replaces another's (or the committed) report; ``--out`` chooses any other folder."""
    return Path(results).resolve() / "report"


def _check_out(out: Path, results: Path) -> None:
    if out.resolve() == results.resolve():
        raise ConfigError(f"--out: {out} is the results folder itself; choose another")
    if out.exists() and (not out.is_dir() or (any(out.iterdir())
                                              and not (out / "report.json").is_file())):
        raise ConfigError(f"--out: {out} exists and is not a qbjax report folder; choose "
                          "another, or remove it")


def build_report(results: str | os.PathLike, out: str | os.PathLike | None = None,
                 formats: Sequence[str] = FIGURE_FORMATS, min_n: int = MIN_CELL_N) -> Report:
    """Write the report of a sweep or tuning results folder.

    Args:
        results: the results folder.
        out: the report folder (default `default_out`); an older report there is replaced.
        formats: figure formats, of "png" and "pdf".
        min_n: heat-map cells with fewer rollouts are greyed out, not coloured as a rate.

    Returns:
        The `Report`.

    Raises:
        ConfigError: a missing or unreadable input file (named), an unknown format, or an
            `out` that holds something other than a report; nothing is written then.
    """
    results = Path(results)
    formats = tuple(dict.fromkeys(f.strip().lower() for f in formats if f.strip()))
    bad = [f for f in formats if f not in FIGURE_FORMATS]
    if bad or not formats:
        got = repr(",".join(formats)) if formats else "nothing"
        raise ConfigError(f"--format (--formats): choose from {', '.join(FIGURE_FORMATS)}; "
                          f"got {got}")
    if int(min_n) < 1:
        raise ConfigError(f"--min-n: must be >= 1, got {min_n}")
    kind = result_kind(results)
    data = load_sweep(results) if kind == "sweep" else load_tuning(results)
    out = Path(out) if out is not None else default_out(results)
    _check_out(out, results)
    with atomic.folder(out) as tmp:  # moved into place whole, or removed on any error
        w = Writer(tmp, formats)
        if kind == "sweep":
            meta = sweep_sections(data, w, int(min_n))
        else:
            meta = tuning_sections(data, w)
        write_pages(w, meta, kind)
    return Report(folder=out, kind=kind, files=w.files, figures=w.figures, tables=w.tables,
                  notes=w.notes)
