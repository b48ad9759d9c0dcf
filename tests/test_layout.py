"""The package layout the data path promises: the jitted core stands alone.

`qbjax.core` (params, plant, reference, scenario, integrators, rollout, controllers and the
FDD) must import neither pandas nor matplotlib nor any host module of qbjax (study, sweep,
tune, report, cli), so that it can be read, jitted and differentiated on its own. Each
check imports in a fresh interpreter and inspects what got loaded.
"""

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import qbjax.core

CORE = sorted(f"qbjax.core.{m.name}" for m in pkgutil.walk_packages(
    qbjax.core.__path__, onerror=lambda _: None) if not m.name.startswith("_"))
CORE += sorted(f"qbjax.core.controllers.{m.name}" for m in pkgutil.iter_modules(
    [str(Path(qbjax.core.__file__).parent / "controllers")]))

# Modules of qbjax the core may use besides its own: the leaf that defines its error type.
ALLOWED = {"qbjax", "qbjax.errors"}


def _loaded_after(modules):
    code = ("import importlib, json, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return set(json.loads(out.stdout))


def test_core_lists_the_jitted_modules():
    for m in ("params", "plant", "reference", "scenario", "integrators", "rollout",
              "controllers", "controllers.fdd", "controllers.smc", "controllers.aftc"):
        assert f"qbjax.core.{m}" in CORE


def test_core_imports_no_host_code_pandas_or_matplotlib():
    loaded = _loaded_after(CORE)
    assert not {m for m in loaded if m.split(".")[0] in ("pandas", "matplotlib")}
    host = {m for m in loaded if m.startswith("qbjax") and not m.startswith("qbjax.core")}
    assert host <= ALLOWED, f"the core pulled in host modules: {sorted(host - ALLOWED)}"
