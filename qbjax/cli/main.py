"""`qbjax <command>`: each command lives in its own module of `qbjax.cli`.

A command module defines ``add_parser(subparsers)`` (registering its arguments and setting
``func``) and is listed in `COMMANDS`; it is imported only when the CLI starts.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from qbjax.errors import ConfigError

COMMANDS: tuple[str, ...] = ("simulate", "sweep", "tune", "report", "calibrate", "columns",
                             "schema")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="qbjax",
        description="Monte Carlo robustness studies of Qball-X4 quadrotor controllers.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"qbjax {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # Every command shows its defaults in --help (one dialect across commands).
    add = sub.add_parser

    def add_parser(*a, **kw):
        kw.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        return add(*a, **kw)

    sub.add_parser = add_parser
    for name in COMMANDS:
        importlib.import_module(f"qbjax.cli.{name}").add_parser(sub)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("qbjax")
    except PackageNotFoundError:
        return "unknown (not installed)"


INVOCATION: list[str] | None = None
"""The last command line `main` ran (``["qbjax", ...]``), recorded in sweep manifests."""


def main(argv: list[str] | None = None) -> int:
    global INVOCATION
    parser = build_parser()
    INVOCATION = ["qbjax", *(sys.argv[1:] if argv is None else argv)]
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except ConfigError as exc:
        print(f"qbjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qbjax {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
