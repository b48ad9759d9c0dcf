"""The world a thesis study flies in: today's calm one, or the calibrated one of a preset.

`studies/chapter4.py`, `studies/chapter5.py` and `studies/fault_envelope.py` build their
scenarios by hand (fixed cases, noise seeds, a fault grid). ``--world flight`` flies the
same cases in the world `qbjax calibrate` fitted to the thesis' flight tests
(``configs/presets/flight.yaml``): every seeded flight gets the preset's sensor noise (the
default channels with the fitted motion-capture sigmas) and its indoor-flight terms (OU
turbulent force and torque, per-rotor thrust noise and gain error, ground effect; the
``turb_*``, ``rotor_*`` and ``ground_effect_*`` keys). The preset's gyroscopic entries are
the random Omega of the sweep studies; the thesis studies keep their own Omega design.

The preset is read through the study parser and sampler (`qbjax.study.parse_study`,
`qbjax.study.sampling.sample_scenarios`), so its keys mean exactly what they mean in a study
file. ``--world calm`` (the default) builds `default_noise()` and no rough terms: the
scenarios, and so the results, of the scripts as they were.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from qbjax.core.scenario import Noise, Rough, default_noise

REPO = Path(__file__).resolve().parent.parent
DEFAULT_PRESET = REPO / "configs" / "presets" / "flight.yaml"
WORLDS = ("calm", "flight")
ROUGH_PREFIXES = ("turb_", "rotor_", "ground_effect_")


@dataclasses.dataclass(frozen=True)
class World:
    """Sensor noise and indoor-flight terms of the seeded flights of a study.

    Attributes:
        name: "calm" or "flight".
        preset: the preset file (None for calm).
        noise: the sensor model of a seeded flight.
        rough: the indoor-flight terms (None: absent, today's model).
    """

    name: str
    preset: str | None
    noise: Noise
    rough: Rough | None

    def calm_rough(self) -> Rough | None:
        """The rough terms at zero intensity, for the unseeded cases of a study that mixes
        them with seeded ones (one batch needs one pytree structure; zero intensity flies
        the numbers of an absent term)."""
        if self.rough is None:
            return None
        r, z = self.rough, jnp.zeros_like
        return r.replace(  # intensities to zero; correlation times and height kept
            force=None if r.force is None else r.force.replace(sigma=z(r.force.sigma)),
            torque=None if r.torque is None else r.torque.replace(sigma=z(r.torque.sigma)),
            rotor=None if r.rotor is None else r.rotor.replace(sigma=z(r.rotor.sigma)),
            rotor_gain_std=None if r.rotor_gain_std is None else z(r.rotor_gain_std),
            ground=None if r.ground is None else r.ground.replace(radius=z(r.ground.radius)))

    def describe(self) -> dict:
        """The world as plain data, for a study's config.json."""
        d = {"world": self.name, "preset": self.preset,
             "noise_sigma": np.asarray(self.noise.sigma).tolist()}
        if self.rough is not None:
            d["rough"] = jax.tree.map(lambda v: np.asarray(v).tolist(),
                                      dataclasses.asdict(self.rough))
        return d


def load_world(name: str = "calm", preset: str | Path = DEFAULT_PRESET) -> World:
    """The world `name` ("calm" or "flight", the latter from `preset`)."""
    if name == "calm":
        return World("calm", None, default_noise(), None)
    if name != "flight":
        raise ValueError(f"--world: one of {WORLDS}, got {name!r}")
    from qbjax.study import parse_study
    from qbjax.study.sampling import sample_scenarios

    path = Path(preset).resolve()
    data = yaml.safe_load(path.read_text()) or {}
    dist = {k: v for k, v in (data.get("disturbance") or {}).items()
            if k.startswith(ROUGH_PREFIXES)}
    for k, v in dist.items():
        if not isinstance(v, (int, float)):
            raise ValueError(f"{path}: disturbance.{k}: the thesis studies take fixed values, "
                             f"got {v!r}")
    raw = {"name": "world", "controllers": ["smc"], "rollouts": 1,
           "noise": data.get("noise") or {"preset": "default"}, "disturbance": dist}
    study = parse_study(raw, file=str(path), base=path.parent)
    sc, _ = sample_scenarios(study, np.arange(1))
    first = jax.tree.map(lambda v: v[0], sc)
    noise = Noise(first.noise.sigma, jnp.zeros_like(first.noise.bias),
                  jnp.asarray(0, jnp.int32))
    return World("flight", str(path), noise, first.rough)


def add_world_args(ap) -> None:
    """``--world`` and ``--preset`` on a study script's parser."""
    ap.add_argument("--world", choices=WORLDS, default="calm",
                    help="calm: today's model; flight: the calibrated world of --preset")
    ap.add_argument("--preset", default=str(DEFAULT_PRESET),
                    help="the calibrated world (default configs/presets/flight.yaml)")
