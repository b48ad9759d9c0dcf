"""`qbjax columns`: every column of a sweep's tables, with its unit and meaning.

The same tables are `docs/columns.md` (``qbjax columns --format md > docs/columns.md``); the
definitions live in `qbjax.sweep.columns`.
"""

from __future__ import annotations

import sys

from qbjax.sweep.columns import TABLES, markdown


def add_parser(sub) -> None:
    p = sub.add_parser("columns", help="units and meanings of the columns of a sweep's tables",
                       description="List every column of a sweep's rollouts, summary, paired, "
                       "traces and envelope tables (<table>.parquet) with its unit and meaning.")
    p.add_argument("--table", choices=("all", *TABLES), default="all",
                   help="the table to describe")
    p.add_argument("--format", default="text", choices=("text", "md"),
                   help="plain text or Markdown tables (docs/columns.md)")
    p.set_defaults(func=run)


def run(args) -> int:
    tables = list(TABLES) if args.table == "all" else [args.table]
    if args.format == "md":
        sys.stdout.write(markdown(tables))
        return 0
    for i, t in enumerate(tables):
        rows = TABLES[t]()
        if len(tables) > 1:
            print(("\n" if i else "") + f"{t}.parquet")
        w = max(len(n) for n, _, _ in rows)
        u = max(len(x) for _, x, _ in rows)
        for name, unit, what in rows:
            print(f"{name:<{w}}  {unit:<{u}}  {what}")
    return 0
