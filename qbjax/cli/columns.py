"""`qbjax columns`: every column of a sweep's rollouts table, with its unit and meaning.

The same table is `docs/columns.md` (``qbjax columns --format md > docs/columns.md``); the
definitions live in `qbjax.columns`.
"""

from __future__ import annotations

import sys

from qbjax.columns import markdown, rollouts_columns


def add_parser(sub) -> None:
    p = sub.add_parser("columns", help="units and meanings of the rollouts table's columns",
                       description="List every column of a sweep's rollouts.parquet with its "
                       "unit and meaning.")
    p.add_argument("--format", default="text", choices=("text", "md"),
                   help="plain text or a Markdown table (docs/columns.md)")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.format == "md":
        sys.stdout.write(markdown())
        return 0
    rows = rollouts_columns()
    w = max(len(n) for n, _, _ in rows)
    u = max(len(x) for _, x, _ in rows)
    for name, unit, what in rows:
        print(f"{name:<{w}}  {unit:<{u}}  {what}")
    return 0
