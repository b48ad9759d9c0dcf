"""Controller registry: a name maps to the factory of the controller it flies.

A name is one of three kinds, resolved in this order:

- a built-in name (`REGISTRY`, e.g. ``"smc"``): a `Factory`, the ``make_controller`` of a
  module of this package called with the options the name fixes (``"smc_ff"`` is SMC's
  factory with ``att_ff=True``, ``"aftc_oracle"`` the AFTC's with ``knowledge="oracle"``);
  the module is imported on first use so that adding one costs the others nothing;
- ``"package.module:ATTRIBUTE"``: any importable object that follows the controller
  protocol of `qbjax.core.controllers.base` (a `Controller`, or any object with its attributes),
  e.g. ``mylab.lqr:CONTROLLER`` from a package of your own, nothing forked;
- the name of an entry point of the group ``qbjax.controllers`` that an installed package
  declares (``[project.entry-points."qbjax.controllers"] lqr = "mylab.lqr:CONTROLLER"``).

A built-in name with options is another registered name: ``get_controller("aftc",
knowledge="oracle")`` is ``get_controller("aftc_oracle")``, and `resolve` gives the name a
combination flies, is labelled and is cached as (a study's ``{name: aftc, knowledge:
oracle}`` is ``aftc_oracle`` in every result). `options` lists what a name takes.

A study names any of them as ``controllers: [{name: ...}]``; they fly, sweep, tune and
report alike. Results label a ``module:attribute`` controller by the object's ``name``
unless the study gives a ``label`` (see `default_label`).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.metadata
import re
from typing import Any

from qbjax.core.controllers.base import Controller, as_controller
from qbjax.errors import ConfigError

_PKG = "qbjax.core.controllers"


@dataclasses.dataclass(frozen=True)
class Factory:
    """A built-in controller: ``<module>.make_controller(**options)`` (or, for a module
    whose controller takes no options, its ``CONTROLLER``), imported on first use.

    Attributes:
        module: the module of this package (e.g. ``"aftc"``).
        options: the keyword arguments this name fixes, as sorted (key, value) pairs.
    """

    module: str
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def module_name(self) -> str:
        return f"{_PKG}.{self.module}"

    def __call__(self) -> Controller:
        module = importlib.import_module(self.module_name)
        if not self.options and not hasattr(module, "make_controller"):
            return module.CONTROLLER  # a controller without options is its module's one
        return module.make_controller(**dict(self.options))


def _factory(module: str, **options) -> Factory:
    return Factory(module, tuple(sorted(options.items())))


REGISTRY: dict[str, Factory] = {
    "smc": _factory("smc", att_ff=False),
    "flc": _factory("flc"),
    "flc_att": _factory("flc_att"),
    "bsc": _factory("bsc", att_ff=False),
    "smc_ff": _factory("smc", att_ff=True),
    "bsc_ff": _factory("bsc", att_ff=True),
    "pftc": _factory("pftc"),
    "aftc": _factory("aftc", knowledge="fdd"),
    "aftc_oracle": _factory("aftc", knowledge="oracle"),
}
"""Built-in names and their factories (the names are those of study files and results)."""

STUDY_OPTIONS: tuple[str, ...] = ("knowledge",)
"""Options a study file's controller entry may give beside its name (`resolve`)."""

ENTRY_POINT_GROUP = "qbjax.controllers"

_LABEL_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def options(name: str) -> dict[str, tuple]:
    """The options a built-in name takes and the values each may have (registry order).

    ``options("aftc") == {"knowledge": ("fdd", "oracle")}``; ``{}`` for a name without
    options and for any name that is not built in.
    """
    if name not in REGISTRY:
        return {}
    module = REGISTRY[name].module
    out: dict[str, tuple] = {}
    for f in REGISTRY.values():
        if f.module == module:
            for k, v in f.options:
                if v not in out.setdefault(k, ()):
                    out[k] += (v,)
    return out


def resolve(name: str, **opts) -> str:
    """The registered name that `name` with the options `opts` flies as.

    ``resolve("aftc", knowledge="oracle") == "aftc_oracle"``,
    ``resolve("aftc_oracle", knowledge="fdd") == "aftc"``; without options, `name` itself
    (whatever its kind).

    Raises:
        ConfigError: an option the name does not take, or a value it does not have (the
            message names neither the file nor the field: the caller prefixes them).
    """
    if not opts:
        return name
    have = options(name)
    for k, v in opts.items():
        if k not in have:
            takers = sorted(n for n in REGISTRY if k in options(n))
            base = min(takers, key=len) if takers else None
            who = f"only the {base} has the option {k!r}" if base else f"no option {k!r}"
            raise ConfigError(f"{who}, not {name}")
        if v not in have[k]:
            raise ConfigError(f"{k}: must be one of {', '.join(map(str, have[k]))}, got {v!r}")
    want = dict(dict(REGISTRY[name].options), **opts)
    for n, f in REGISTRY.items():
        if f.module == REGISTRY[name].module and dict(f.options) == want:
            return n
    raise ConfigError(f"{name}: no built-in controller has the options {want}")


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


@functools.cache
def _built_in(name: str) -> Controller:
    """One `Controller` per registered name, so that jit caches see the same functions."""
    return REGISTRY[name]()


def get_controller(name: str, **opts) -> Controller:
    """The controller called `name` (built-in, ``module:attribute`` or an entry point), with
    the options `opts` of a built-in name (`resolve`).

    Raises:
        ConfigError: unknown name, an option the name does not take, a module or attribute
            that does not exist, or an object that does not follow the controller protocol.
    """
    if not isinstance(name, str):
        raise ConfigError(f"controller: expected a name, got {name!r}")
    if opts:
        try:
            name = resolve(name, **opts)
        except ConfigError as exc:
            raise ConfigError(f"controller: {exc}") from None
    if name in REGISTRY:
        return _built_in(name)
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
