"""Gains files: a controller's gains as YAML (what tuning installs and a study flies)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from qbjax import atomic
from qbjax.study.base import Invalid, Where, _known_keys, load_yaml, plain

DEFAULT_GAINS_DIR = Path(__file__).resolve().parent.parent.parent / "configs" / "gains"
"""Where tuned gains live in a qbjax checkout: ``configs/gains/<controller>.yaml``."""


def _gain_fields(obj) -> list[str] | None:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [f.name for f in dataclasses.fields(obj)]
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return list(obj._fields)
    return None


def gains_to_data(gains) -> dict[str, Any]:
    """A gains pytree as ``{field: list of numbers}`` (nested gains as nested mappings)."""
    out = {}
    for name in _gain_fields(gains) or []:
        v = getattr(gains, name)
        out[name] = gains_to_data(v) if _gain_fields(v) is not None else np.asarray(v).tolist()
    return out


def _mapping(data, where: Where, allowed=None) -> dict:
    """`data` as a dict (keys in `allowed` when given), else a `ConfigError` at `where`."""
    if allowed is None:
        allowed = list(data) if isinstance(data, Mapping) else []
    try:
        return dict(_known_keys(data, allowed))
    except Invalid as exc:
        raise (where[exc.loc[0]] if exc.loc else where).error(exc.reason) from None


def gains_from_data(default, data: Mapping[str, Any], where: Where):
    """`default` with the fields `data` gives replaced (same shapes; unknown fields error)."""
    import jax.numpy as jnp

    names = _gain_fields(default)
    data = _mapping(data, where, names)
    vals = {}
    for name in names:
        d = getattr(default, name)
        if name not in data:
            vals[name] = d
        elif _gain_fields(d) is not None:
            vals[name] = gains_from_data(d, data[name], where[name])
        else:
            ref = np.asarray(d)
            try:
                v = np.asarray(data[name], dtype=np.float64)
            except (TypeError, ValueError):
                raise where[name].error(f"expected numbers, got {data[name]!r}") from None
            if v.shape != ref.shape:
                raise where[name].error(f"shape {v.shape}, expected {ref.shape}")
            if not np.all(np.isfinite(v)):
                raise where[name].error("must be finite")
            vals[name] = jnp.asarray(v, ref.dtype)
    return type(default)(**vals)


def load_gains(controller: str, path: str | os.PathLike | None = None, *,
               gains_dir: str | os.PathLike | None = None):
    """The gains a controller flies with.

    Args:
        controller: registry name.
        path: a gains YAML file: a mapping of the gains dataclass' field names to (nested)
            lists of numbers, plus optional ``meta:`` (free-form). Fields it omits keep the
            controller's defaults. None: ``<gains_dir>/<controller>.yaml`` if it exists,
            else ``default_gains()``.
        gains_dir: where tuned gains are looked up (default `DEFAULT_GAINS_DIR`).

    Returns:
        The gains pytree.
    """
    from qbjax.core.controllers import get_controller

    ctrl = get_controller(controller)
    default = ctrl.default_gains()
    if path is None:
        folder = Path(gains_dir if gains_dir is not None else DEFAULT_GAINS_DIR)
        cand = folder / f"{controller}.yaml"
        if not cand.is_file():
            return default
        path = cand
    where = Where(str(path))
    data = _mapping(load_yaml(Path(path)), where)
    meta = data.pop("meta", None)
    if meta is not None:
        meta = _mapping(meta, where["meta"])
        if "controller" in meta and meta["controller"] != controller:
            raise where["meta.controller"].error(
                f"these gains are for {meta['controller']!r}, not {controller!r}"
            )
    return gains_from_data(default, data, where)


def save_gains(controller: str, gains, path: str | os.PathLike,
               meta: Mapping[str, Any] | None = None) -> Path:
    """Write `gains` in the layout `load_gains` reads (atomically); returns the path."""
    data: dict[str, Any] = {"meta": {"controller": controller, **dict(meta or {})}}
    data.update(gains_to_data(gains))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_yaml(plain(data), path)
    return path
