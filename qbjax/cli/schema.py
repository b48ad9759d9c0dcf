"""`qbjax schema`: the JSON Schema of a config file, so that editors complete and check it.

With the YAML language server, a study file that starts with
``# yaml-language-server: $schema=study.schema.json`` is completed and checked as it is
typed (keys, types, bounds, the distributions' kinds). The schema states the file's form;
the rules across sections (a fault's onset within the flight, ...) are checked by
``qbjax sweep --check``.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

SCHEMAS: dict[str, str] = {
    "study": "qbjax.study.schema:StudyFile",
    "tune": "qbjax.tune.schema:TuneFile",
    "calibrate": "qbjax.calibrate.schema:CalibFile",
}
"""Config kind -> ``module:model`` of its schema (a `qbjax.study.base.Schema`)."""


def schema(kind: str = "study") -> dict:
    """The JSON Schema (draft 2020-12) of a config kind of `SCHEMAS`."""
    module, _, attr = SCHEMAS[kind].partition(":")
    model = getattr(importlib.import_module(module), attr)
    out = {"$schema": "https://json-schema.org/draft/2020-12/schema",
           "title": f"qbjax {kind} file"}
    out.update(model.model_json_schema())
    out["title"] = f"qbjax {kind} file"
    return out


def add_parser(sub) -> None:
    p = sub.add_parser("schema", help="write the JSON Schema of a config file (for editors)",
                       description=__doc__.splitlines()[0])
    p.add_argument("kind", nargs="?", default="study", choices=sorted(SCHEMAS),
                   help="which config file")
    p.add_argument("--out", default=None, help="file to write (default: standard output)")
    p.set_defaults(func=run)


def run(args) -> int:
    text = json.dumps(schema(args.kind), indent=2) + "\n"
    if args.out is None:
        print(text, end="")
        return 0
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    print(f"wrote {path}")
    return 0
