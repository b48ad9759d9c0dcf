"""Every uncertain parameter a study may sample reaches the plant; Ka, which does not, is
refused by name."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from qbjax.core import plant
from qbjax.core.params import PARAM_NAMES, nominal_params
from qbjax.errors import ConfigError
from qbjax.study import NOT_IN_MODEL, load_study

P = nominal_params()


@jax.jit
def _plant_outputs(p):
    """The vector field at a generic state (every rate, angle and rotor force non-zero,
    rotors 2 and 4 commanded beyond the thrust limit) and the saturated command."""
    x = jnp.asarray(np.linspace(0.1, 1.6, 16)).at[12:].set(jnp.array([3.0, 3.6, 4.0, 2.5]))
    F_cmd = jnp.array([2.0, 9.0, 3.0, -1.0])
    F = plant.saturate(p, F_cmd)
    return jnp.concatenate([plant.vector_field(x, F, p, jnp.ones(4), 50.0, 0.1), F])


@pytest.mark.parametrize("name", PARAM_NAMES)
def test_a_parameter_reaches_the_plant_unless_refused(name):
    """Raising a parameter by 30 % changes the plant's response, for every field but those
    the config refuses as uncertain (`NOT_IN_MODEL`): sampling those would do nothing."""
    as_arrays = lambda p: jax.tree.map(jnp.asarray, p)  # noqa: E731  (one compile for all)
    base = np.asarray(_plant_outputs(as_arrays(P)))
    moved = np.asarray(_plant_outputs(as_arrays(P.replace(**{name: 1.3 * getattr(P, name)}))))
    changed = not np.allclose(base, moved, rtol=0, atol=0)
    assert changed == (name not in NOT_IN_MODEL), name


def test_sampling_ka_is_refused_with_the_field_named(tmp_path):
    p = tmp_path / "ka.yaml"
    p.write_text(yaml.safe_dump({"controllers": ["smc"], "sim": {"duration": 2.0},
                                 "uncertainty": {"Ka": {"dist": "uniform", "pct": 10}}}))
    with pytest.raises(ConfigError) as exc:
        load_study(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: uncertainty.Ka: not an uncertain parameter"), msg
    assert "F_max" in msg and "omega_act" in msg
