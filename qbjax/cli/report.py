"""`qbjax report RESULTS_DIR`: figures and tables for papers from a sweep or tuning folder.

A thin layer over `qbjax.report.build_report`, which checks the arguments."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "report",
        help="figures and tables (Markdown, LaTeX, CSV) and one HTML page from a results folder",
        description="Turn a sweep (or tuning) results folder into a report folder: figures as "
        "PNG and PDF (error envelopes, RMSE distributions, success against fault magnitude "
        "and onset, sensitivity, FDD delays), tables in the thesis' layout and the robustness "
        "summary as Markdown, LaTeX (booktabs) and CSV, and a self-contained report.html. "
        "A figure the study has no data for is left out, and the report says why.",
    )
    p.add_argument("results", help="results folder written by `qbjax sweep` or `qbjax tune`")
    p.add_argument("--out", default=None,
                   help="report folder (default: RESULTS/report, next to the results it "
                   "reads); an older report there is replaced")
    p.add_argument("--format", default="png,pdf", dest="format",
                   help="figure formats, comma-separated, of png and pdf")
    p.add_argument("--formats", dest="format", help=argparse.SUPPRESS)  # the old spelling
    p.add_argument("--min-n", type=int, default=20,
                   help="heat-map cells with fewer rollouts are greyed out and print their n "
                   "only, not a rate")
    p.set_defaults(func=run)


def run(args) -> int:
    from qbjax.report import build_report

    rep = build_report(args.results, args.out, args.format.split(","), min_n=args.min_n)
    out = rep.folder
    try:
        shown = Path(os.path.relpath(out))
    except ValueError:
        shown = out
    print(f"qbjax report: {len(rep.figures)} figures, {len(rep.tables)} tables -> {shown}/")
    print(f"  open {shown / 'report.html'}")
    for name, why in rep.notes.items():
        print(f"  left out {name}: {why}")
    return 0
