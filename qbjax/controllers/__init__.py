"""Controller registry: a name maps to the module that defines it.

Each module exposes ``CONTROLLER`` (a `qbjax.controllers.base.Controller`); modules are
imported on first use so that adding one costs the others nothing.
"""

from __future__ import annotations

import importlib

from qbjax.controllers.base import Controller
from qbjax.errors import ConfigError

REGISTRY: dict[str, str] = {
    "smc": "qbjax.controllers.smc",
    "flc": "qbjax.controllers.flc",
    "flc_att": "qbjax.controllers.flc_att",
    "bsc": "qbjax.controllers.bsc",
    "smc_ff": "qbjax.controllers.smc_ff",
    "bsc_ff": "qbjax.controllers.bsc_ff",
    "pftc": "qbjax.controllers.pftc",
    "aftc": "qbjax.controllers.aftc",
    "aftc_oracle": "qbjax.controllers.aftc_oracle",
}


def get_controller(name: str) -> Controller:
    """The registered controller called `name` (e.g. ``"smc"``)."""
    if name not in REGISTRY:
        raise ConfigError(f"controller: unknown {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return importlib.import_module(REGISTRY[name]).CONTROLLER


def names() -> tuple[str, ...]:
    return tuple(REGISTRY)
