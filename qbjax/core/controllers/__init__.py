"""Controller registry: a name maps to the controller it flies.

A name is one of three kinds, resolved in this order:

- a built-in name (`REGISTRY`, e.g. ``"smc"``): a module of this package that exposes
  ``CONTROLLER``; imported on first use so that adding one costs the others nothing;
- ``"package.module:ATTRIBUTE"``: any importable object that follows the controller
  protocol of `qbjax.core.controllers.base` (a `Controller`, or any object with its attributes),
  e.g. ``mylab.lqr:CONTROLLER`` from a package of your own, nothing forked;
- the name of an entry point of the group ``qbjax.controllers`` that an installed package
  declares (``[project.entry-points."qbjax.controllers"] lqr = "mylab.lqr:CONTROLLER"``).

A study names any of them as ``controllers: [{name: ...}]``; they fly, sweep, tune and
report alike. Results label a ``module:attribute`` controller by the object's ``name``
unless the study gives a ``label`` (see `default_label`).
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import re

from qbjax.core.controllers.base import Controller, as_controller
from qbjax.errors import ConfigError

REGISTRY: dict[str, str] = {
    "smc": "qbjax.core.controllers.smc",
    "flc": "qbjax.core.controllers.flc",
    "flc_att": "qbjax.core.controllers.flc_att",
    "bsc": "qbjax.core.controllers.bsc",
    "smc_ff": "qbjax.core.controllers.smc_ff",
    "bsc_ff": "qbjax.core.controllers.bsc_ff",
    "pftc": "qbjax.core.controllers.pftc",
    "aftc": "qbjax.core.controllers.aftc",
    "aftc_oracle": "qbjax.core.controllers.aftc_oracle",
}

ENTRY_POINT_GROUP = "qbjax.controllers"

_LABEL_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def _entry_points():
    """The ``qbjax.controllers`` entry points of the installed packages (name -> entry point)."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _import_target(target: str, what: str):
    """The object `target` (``module:attribute``, the attribute possibly dotted) names."""
    mod_name, _, attr = target.partition(":")
    if not mod_name or not attr:
        raise ConfigError(f"controller: {what}{target!r}: expected module:attribute")
    try:
        obj = importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and mod_name.startswith(exc.name):
            raise ConfigError(f"controller: {what}{target!r}: no module named {exc.name!r} "
                              "(is its package installed or on PYTHONPATH?)") from None
        raise ConfigError(f"controller: {what}{target!r}: importing {mod_name} failed: "
                          f"{exc}") from None
    except ImportError as exc:  # the module exists but its own imports fail
        raise ConfigError(f"controller: {what}{target!r}: importing {mod_name} failed: "
                          f"{exc}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"controller: {what}{target!r}: module {mod_name} has no "
                              f"attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


@functools.lru_cache(maxsize=64)
def _external(name: str) -> Controller:
    if ":" in name:
        obj = _import_target(name, "")
        where = name
    else:
        eps = _entry_points()
        if name not in eps:
            known = sorted(REGISTRY) + sorted(eps)
            raise ConfigError(f"controller: unknown {name!r}; known: {', '.join(known)}, or "
                              "a module:attribute of your own")
        ep = eps[name]
        try:
            obj = ep.load()
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"controller: entry point {name!r} ({ep.value}) does not "
                              f"load: {exc}") from None
        where = f"{name} ({ep.value})"
    try:
        return as_controller(obj)
    except TypeError as exc:
        raise ConfigError(f"controller: {where} is not a controller: {exc}") from None


def get_controller(name: str) -> Controller:
    """The controller called `name`: built-in, ``module:attribute`` or an entry point.

    Raises:
        ConfigError: unknown name, a module or attribute that does not exist, or an object
            that does not follow the controller protocol.
    """
    if not isinstance(name, str):
        raise ConfigError(f"controller: expected a name, got {name!r}")
    if name in REGISTRY:
        return importlib.import_module(REGISTRY[name]).CONTROLLER
    return _external(name)


def default_label(name: str) -> str:
    """The results label of a controller named `name` when the study gives none.

    Built-in and entry-point names are their own labels; a ``module:attribute`` is labelled
    by the controller's own ``name`` when that is a valid label, else by the attribute.
    """
    own = get_controller(name).name  # also checks that the name resolves
    if ":" not in name:
        return name
    if isinstance(own, str) and _LABEL_RE.match(own):
        return own
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name.rpartition(":")[2])


def names() -> tuple[str, ...]:
    """Built-in controller names, then those installed packages register as entry points."""
    try:
        extra = tuple(sorted(n for n in _entry_points() if n not in REGISTRY))
    except Exception:  # a broken installed distribution must not break the CLI's help
        extra = ()
    return tuple(REGISTRY) + extra
