"""Each package of qbjax imports only the packages below it.

The layers, bottom up (ARCHITECTURE.md): `errors` and `atomic` (leaves) · `core` (the
jitted flight) · `stats` (host statistics, no JAX) · `study` (the study file and its
sampling) · `sweep` · `tune` · `calibrate` and `report` · `cli`. A module may import its
own package and any lower layer, never a higher or equal other one: the data path stays one
way and any package can be read without those above it. The check parses every module,
imports inside functions included, so a lazy import cannot hide an upward edge.
"""

import ast
from pathlib import Path

import qbjax

LAYER = {"errors": 0, "atomic": 0, "core": 1, "stats": 2, "study": 2, "sweep": 3,
         "tune": 4, "calibrate": 5, "report": 5, "cli": 6}
ROOT = Path(qbjax.__file__).parent


def _package(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    return rel.parts[0]


def _imported_packages(path: Path):
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = ([f"qbjax.{a.name}" for a in node.names] if node.module == "qbjax"
                     else [node.module])
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "qbjax" and len(parts) > 1:
                yield parts[1], node.lineno


def test_every_package_has_a_layer():
    found = {_package(p) for p in ROOT.rglob("*.py")} - {"__init__"}
    assert found <= set(LAYER), f"packages without a layer: {sorted(found - set(LAYER))}"


def test_imports_point_down_only():
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        me = _package(path)
        if me == "__init__":
            continue
        for target, line in _imported_packages(path):
            if target != me and target in LAYER and LAYER[target] >= LAYER[me]:
                upward.append(f"{path.relative_to(ROOT.parent)}:{line}: {me} -> {target}")
    assert not upward, "imports that point up or sideways:\n" + "\n".join(upward)


def test_the_check_sees_an_upward_import(tmp_path):
    # The parser itself: a lazy import of the report inside a core function is found.
    mod = tmp_path / "m.py"
    mod.write_text("def f():\n    from qbjax.report import build_report\n")
    assert list(_imported_packages(mod)) == [("report", 2)]
