"""The resolved study: what a study file means, with every default, path and spread settled.

`load_study` reads a file (`qbjax.study.base.load_yaml`), applies ``--set`` overrides,
validates it against `qbjax.study.schema.StudyFile` and resolves it (`resolve_study`):
relative paths against the study file, the noise preset and groups into per-channel
sensors, relative spreads (``pct``, ``identified``) into absolute distributions, controller
names checked against the registry, the reference built. The `Study` it returns is what the
sweep, the report, tuning and calibration read; `Study.resolved()` is its complete plain
form, saved beside the results so that a run can be repeated exactly, and `study_hashes`
its one pair of hashes (computed from that form, once per study object).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from qbjax.core.params import Params
from qbjax.core.scenario import CHANNEL_GROUPS, CHANNELS, DEFAULT_SENSOR_SIGMA
from qbjax.errors import ConfigError
from qbjax.study.base import (
    Invalid,
    Where,
    apply_overrides,
    blame_override,
    count,
    load_yaml,
    parse_overrides,
    plain,
    validate,
)
from qbjax.study.distribution import Distribution, resolve
from qbjax.study.gains import DEFAULT_GAINS_DIR, gains_to_data
from qbjax.study.reference import parse_reference
from qbjax.study.schema import (
    FACTOR_COLUMNS,
    MAX_ROLLOUTS,
    ControllerEntry,
    Execution,
    Record,
    Sim,
    Stats,
    StudyFile,
    Success,
    given_dists,
    resolve_uncertainty,
)


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """One controller of the study.

    Attributes:
        label: its name in the results (unique; default: the registry name).
        name: controller name: built-in (`qbjax.core.controllers.REGISTRY`),
            ``module:attribute`` or a ``qbjax.controllers`` entry point
            (`qbjax.core.controllers.get_controller`).
        gains: gains file (absolute after loading) or None for the default search.
    """

    label: str
    name: str
    gains: str | None = None


@dataclasses.dataclass(frozen=True)
class ChannelNoise:
    sigma: Distribution
    bias: Distribution


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """Sensor model, resolved per channel (`CHANNELS`); delay in seconds."""

    channels: dict[str, ChannelNoise]
    delay: Distribution

    @property
    def any_noise(self) -> bool:
        return any(c.sigma.support()[1] > 0 for c in self.channels.values())


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """Loss of effectiveness of one rotor (`qbjax.core.scenario.Fault`), resolved."""

    rotor: tuple[int, ...]
    magnitude: Distribution
    onset: Distribution
    shape: tuple[str, ...]
    ramp: Distribution
    period: Distribution
    duty: Distribution
    probability: float


@dataclasses.dataclass(frozen=True)
class GroupSpec:
    """Summary rows per bin (or value) of one or two rollouts columns."""

    by: tuple[str, ...]
    bins: tuple[tuple[float, ...] | None, ...]

    @property
    def name(self) -> str:
        return "*".join(self.by)


@dataclasses.dataclass(frozen=True)
class Study:
    """A resolved study (`qbjax.study` for the file's layout)."""

    name: str
    seed: int
    rollouts: int
    controllers: tuple[ControllerSpec, ...]
    sim: Sim
    params: dict[str, float]
    uncertainty: dict[str, Distribution]
    noise: NoiseSpec
    disturbance: dict[str, Distribution]
    initial: dict[str, Distribution]
    fault: FaultSpec | None
    success: Success
    groups: tuple[GroupSpec, ...]
    stats: Stats
    record: Record
    execution: Execution
    output: str
    gains_dir: str
    source: str | None = None
    reference: Any = None  # a qbjax.core.reference trajectory; None: the thesis square

    def replace(self, **changes) -> Study:
        return dataclasses.replace(self, **changes)

    def nominal(self) -> Params:
        """The controllers' model: `Params` with the study's overrides (drag per sim.drag)."""
        p = Params().replace(**self.params)
        return p if self.sim.drag else p.without_drag()

    def gains_path(self, spec: ControllerSpec) -> Path | None:
        """The gains file `spec` flies: its own, else ``<gains_dir>/<name>.yaml`` if present."""
        if spec.gains is not None:
            return Path(spec.gains)
        p = Path(self.gains_dir) / f"{spec.name}.yaml"
        return p if p.is_file() else None

    @functools.cached_property
    def _plain(self) -> dict[str, Any]:
        return study_to_dict(self)

    def resolved(self) -> dict[str, Any]:
        """The complete config as plain data (every default, absolute distributions);
        computed once per study."""
        return copy.deepcopy(self._plain)

    def trajectory(self):
        """The reference the rollouts fly (`qbjax.core.reference`), at the sim's altitude and
        duration."""
        from qbjax.core.reference import Square

        if self.reference is None:
            return Square(altitude=self.sim.altitude, duration=self.sim.duration)
        return dataclasses.replace(self.reference, altitude=self.sim.altitude,
                                   duration=self.sim.duration)

    def sim_config(self, record_every: int = 0):
        """The rollout's static config (`qbjax.core.rollout.SimConfig`) built from the sim
        section, the reference and the sensors.

        Args:
            record_every: keep the trajectory every this many control periods (0: none).
        """
        from qbjax.core.rollout import SimConfig

        s = self.sim
        return SimConfig(
            square=self.trajectory(), dt=s.dt, substeps=s.substeps, integrator=s.integrator,
            noise=self.noise.any_noise,
            max_delay=int(round(self.noise.delay.support()[1] / s.dt_control)),
            record_every=record_every, tilt_crash=math.radians(s.tilt_crash),
            touchdown_crash=s.touchdown_crash, flyaway=s.flyaway,
            recovery_tol=s.recovery_tol, dtype=s.dtype,
        )


# --- Loading ---------------------------------------------------------------------------


def load_study(path: str | os.PathLike, *, rollouts: int | None = None,
               output: str | os.PathLike | None = None, check_registry: bool = True,
               overrides=None) -> Study:
    """Read, validate and resolve a study file.

    Args:
        path: the YAML file.
        rollouts: override ``rollouts`` (the CLI's ``--n``).
        output: override ``output`` (the CLI's ``--out``).
        check_registry: require every controller to be registered (False lets a study that
            names controllers not yet installed be checked for everything else).
        overrides: ``--set`` values: ``["fault.magnitude=0.3", ...]`` or a mapping of
            dotted keys to values, applied to the file's data before it is validated.

    Raises:
        ConfigError: naming the file, the field and the reason.
    """
    path = Path(path)
    raw = load_yaml(path)
    return parse_study({} if raw is None else raw, file=str(path), base=path.parent.resolve(),
                       default_name=path.stem, rollouts=rollouts, output=output,
                       check_registry=check_registry, overrides=overrides)


def parse_study(raw: Mapping[str, Any], *, file: str | None = None, base: Path | None = None,
                default_name: str = "study", rollouts: int | None = None,
                output: str | os.PathLike | None = None, check_registry: bool = True,
                overrides=None) -> Study:
    """Validate and resolve a study given as plain data (what `load_study` reads).

    `overrides` as in `load_study`; an error in an overridden field names its ``--set``.
    """
    ov = parse_overrides(overrides)
    if ov:
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{file}: expected a mapping at the top level")
        raw = apply_overrides(raw, ov)
    try:
        f = validate(StudyFile, raw, file=file)
        return resolve_study(f, file=file, base=base, default_name=default_name,
                             rollouts=rollouts, output=output, check_registry=check_registry)
    except ConfigError as exc:
        raise blame_override(exc, ov, file) from None
    except Invalid as exc:  # a rule a validator should have caught: still name the field
        raise blame_override(Where(file, ".".join(map(str, exc.loc))).error(exc.reason), ov,
                             file) from None


_ROLLOUTS = count(MAX_ROLLOUTS, "rollouts per controller", ge=1)


def resolve_study(f: StudyFile, *, file: str | None = None, base: Path | None = None,
                  default_name: str = "study", rollouts: int | None = None,
                  output: str | os.PathLike | None = None,
                  check_registry: bool = True) -> Study:
    """The `Study` a validated file means (module docstring).

    Args:
        f: the validated file.
        file: its name (for errors and `Study.source`).
        base: the folder relative paths start from (default: the working directory).
        default_name: the study's name when the file gives none.
        rollouts, output, check_registry: as in `load_study`.
    """
    where = Where(file)
    base = Path(base) if base is not None else Path.cwd()
    name = f.name if f.name is not None else default_name
    n = f.rollouts if rollouts is None else validate(_ROLLOUTS, rollouts, prefix=("--n",))
    if f.gains_dir is None:
        gains_dir = base / "gains" if (base / "gains").is_dir() else DEFAULT_GAINS_DIR
    else:
        gains_dir = base / f.gains_dir
    controllers = _controllers(f.controllers, where["controllers"], base, check_registry)
    labels = [c.label for c in controllers]
    if f.stats.baseline is not None and f.stats.baseline not in labels:
        raise where["stats"]["baseline"].error(
            f"must be one of {', '.join(labels)}; got {f.stats.baseline!r}")
    out = output if output is not None else (f.output or f"results/{name}")
    return Study(
        name=name, seed=f.seed, rollouts=n, controllers=controllers, sim=f.sim,
        params={k: v for k, v in f.params.given().items() if v is not None},
        uncertainty=resolve_uncertainty(f.uncertainty, f.nominal()),
        noise=_noise(f.noise), disturbance=given_dists(f.disturbance),
        initial=given_dists(f.initial), fault=_fault(f.fault), success=f.success,
        groups=tuple(_group(g) for g in f.groups or ()), stats=f.stats,
        record=dataclasses.replace(f.record, rollouts=min(f.record.rollouts, n)),
        execution=f.execution, output=str(out), gains_dir=str(gains_dir), source=file,
        reference=parse_reference(f.reference, where["reference"], base, f.sim),
    )


def _controllers(entries, where: Where, base: Path, check_registry: bool):
    from qbjax.core.controllers import REGISTRY, STUDY_OPTIONS
    from qbjax.core.controllers import default_label as controller_label
    from qbjax.core.controllers import resolve as registered_name

    specs = []
    for i, e in enumerate(entries):
        c = where[i]
        if isinstance(e, str):
            e = ControllerEntry(name=e)
        # Options (the aftc's fault knowledge) select the registered name it flies as.
        opts = {k: getattr(e, k) for k in STUDY_OPTIONS if getattr(e, k) is not None}
        try:
            name = registered_name(e.name, **opts)
        except ConfigError as exc:
            raise c[next(iter(opts))].error(str(exc)) from None
        default_label = name
        if check_registry and name not in REGISTRY:
            # module:attribute or an entry point: imported and checked now, so that a typo
            # is an error naming this field before anything flies.
            try:
                default_label = controller_label(name)
            except ConfigError as exc:
                msg = str(exc).removeprefix("controller: ")
                if msg.startswith("unknown "):
                    msg = "unknown controller " + msg.removeprefix("unknown ")
                raise c["name"].error(msg) from None
        elif ":" in name:
            default_label = re.sub(r"[^A-Za-z0-9_.-]", "_", name.rpartition(":")[2])
        gains = None
        if e.gains is not None:
            gp = base / e.gains
            if not gp.is_file():
                raise c["gains"].error(f"no such file: {gp}")
            gains = str(gp)
        specs.append(ControllerSpec(label=e.label or default_label, name=name, gains=gains))
    labels = [s.label for s in specs]
    dup = {x for x in labels if labels.count(x) > 1}
    if dup:
        raise where.error(f"controller labels must be unique; repeated: {', '.join(sorted(dup))}"
                          " (give each a `label`)")
    return tuple(specs)


def _noise(section) -> NoiseSpec:
    scale = 1.0 if section.scale is None else section.scale
    default = section.preset == "default"
    sig = {c: Distribution.fixed(DEFAULT_SENSOR_SIGMA[i] * scale if default else 0.0)
           for i, c in enumerate(CHANNELS)}
    bias = {c: Distribution.fixed(0.0) for c in CHANNELS}
    # Groups first, then single channels, so that a channel overrides its group.
    for k in (*CHANNEL_GROUPS, *CHANNELS):
        e = getattr(section, k)
        if e is None:
            continue
        chans = CHANNEL_GROUPS.get(k, (k,))
        if e.sigma is not None:
            sig.update({ch: resolve(e.sigma) for ch in chans})
        if e.bias is not None:
            bias.update({ch: resolve(e.bias) for ch in chans})
    return NoiseSpec({c: ChannelNoise(sig[c], bias[c]) for c in CHANNELS},
                     resolve(section.delay))


def _fault(section) -> FaultSpec | None:
    if section is None:
        return None
    return FaultSpec(rotor=section.rotor, magnitude=resolve(section.magnitude),
                     onset=resolve(section.onset), shape=section.shape,
                     ramp=resolve(section.ramp), period=resolve(section.period),
                     duty=resolve(section.duty), probability=section.probability)


def _group(g) -> GroupSpec:
    bins = [g.bins] if len(g.by) == 1 else (g.bins or [None, None])
    return GroupSpec(by=tuple(g.by), bins=tuple(None if b is None else tuple(float(x) for x in b)
                                                 for b in bins))


def parse_uncertainty(raw, where: Where, nominal: Params) -> dict[str, Distribution]:
    """An ``uncertainty:`` section (a study's, or another file's in the same format) as
    absolute distributions.

    Args:
        raw: the section as written.
        where: where it sits (for errors).
        nominal: the nominal parameters ``pct`` is relative to.
    """
    from qbjax.study.schema import Uncertainty

    prefix = [p for p in where.field.split(".") if p]
    section = validate(Uncertainty, raw, file=where.file, prefix=prefix)
    try:
        return resolve_uncertainty(section, nominal)
    except Invalid as exc:
        loc = ".".join(str(p) for p in exc.loc)
        raise where[loc].error(exc.reason) if loc else where.error(exc.reason) from None


def factor_columns(study: Study | None = None) -> list[str]:
    """The rollouts columns that describe a sampled scenario (what `groups` may use)."""
    del study
    return list(FACTOR_COLUMNS)


# --- Resolved form and hashes ----------------------------------------------------------


def study_to_dict(study: Study, *, gains_paths: Mapping[str, str] | None = None) -> dict:
    """The resolved config (loadable by `parse_study`, giving the same study).

    Args:
        study: the study.
        gains_paths: label -> gains file to write into each controller entry (the results
            folder's copies); None keeps the study's own.
    """
    ctrl = []
    for c in study.controllers:
        e: dict[str, Any] = {"name": c.name, "label": c.label}
        g = (gains_paths or {}).get(c.label, c.gains)
        if g is not None:
            e["gains"] = str(g)
        ctrl.append(e)
    noise: dict[str, Any] = {"delay": study.noise.delay.to_yaml()}
    for ch, cn in study.noise.channels.items():
        noise[ch] = {"sigma": cn.sigma.to_yaml(), "bias": cn.bias.to_yaml()}
    fault = None
    if study.fault is not None:
        f = study.fault
        fault = {
            "rotor": list(f.rotor), "magnitude": f.magnitude.to_yaml(),
            "onset": f.onset.to_yaml(), "shape": list(f.shape), "ramp": f.ramp.to_yaml(),
            "period": f.period.to_yaml(), "duty": f.duty.to_yaml(),
            "probability": f.probability,
        }
    groups = []
    for g in study.groups:
        if len(g.by) == 1:
            groups.append({"by": g.by[0], "bins": None if g.bins[0] is None else list(g.bins[0])})
        else:
            groups.append({"by": list(g.by),
                           "bins": [None if b is None else list(b) for b in g.bins]})
    out = {
        "name": study.name,
        "seed": study.seed,
        "rollouts": study.rollouts,
        "controllers": ctrl,
        "sim": dataclasses.asdict(study.sim),
        "params": dict(study.params),
        "uncertainty": {k: v.to_yaml() for k, v in study.uncertainty.items()},
        "noise": noise,
        "disturbance": {k: v.to_yaml() for k, v in study.disturbance.items()},
        "initial": {k: v.to_yaml() for k, v in study.initial.items()},
        "fault": fault,
        "success": dataclasses.asdict(study.success),
        "groups": groups,
        "stats": dataclasses.asdict(study.stats),
        "record": dataclasses.asdict(study.record),
        "execution": dataclasses.asdict(study.execution),
        "output": study.output,
        "gains_dir": study.gains_dir,
    }
    if study.reference is not None:  # absent for the square: its hashes stay as they were
        out["reference"] = study.reference.as_dict()
    return plain(out)


SCENARIO_KEYS = ("seed", "rollouts", "sim", "params", "uncertainty", "noise", "disturbance",
                 "initial", "fault")
"""Resolved keys the flown rollouts depend on (with the controllers and their gains).

Success criteria, groups and statistics only change the summary, and the recorded
trajectories are parts of their own (named by what they record): a rerun with those
changed reuses every flown chunk."""


def digest(data) -> str:
    """The project's config hash: sha256 of the canonical JSON of plain `data`, 16 hex digits
    (the study's hashes, and any other config's run hash)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def study_hashes(study: Study, gains: Mapping[str, Any]) -> dict[str, str]:
    """Hashes of the study: ``scenario`` (what the parts depend on) and ``config`` (all
    but execution settings and paths).

    Args:
        study: the study.
        gains: label -> gains pytree actually flown (values enter the hash, not paths).
    """
    r = study._plain
    ctrl = [{"label": c.label, "name": c.name, "gains": gains_to_data(gains[c.label])}
            for c in study.controllers]
    scen = {k: r[k] for k in SCENARIO_KEYS}
    if "reference" in r:
        scen["reference"] = r["reference"]
    scen["controllers"] = ctrl
    full = {k: v for k, v in r.items() if k not in ("execution", "output", "gains_dir", "name")}
    full["controllers"] = ctrl
    return {"scenario": digest(scen), "config": digest(full)}

