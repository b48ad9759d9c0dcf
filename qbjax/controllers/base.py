"""What every controller is, and the pieces the thesis' controllers share.

A controller is a set of pure functions; gains travel as an explicit pytree so that
`jax.grad` reaches them:

    init_state(gains, nominal, scenario) -> ctrl_state
    control(gains, nominal, meas, ref, ctrl_state, t, dt) -> (F_cmd, ctrl_state)
    diagnostics(ctrl_state) -> dict[str, scalar]     # recorded per rollout

`nominal` is the controller's model (never the sampled truth), `meas` the (12,) measured
rigid-body state, `ref` a `qbjax.reference.Ref`, `dt` the control period, and `F_cmd` the
(4,) rotor force commands [N] before saturation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp

from qbjax.params import Params


class Controller(NamedTuple):
    """A registered controller: its name, gain type and pure functions (module docstring)."""

    name: str
    gains_type: type
    default_gains: Callable[[], Any]
    init_state: Callable[..., Any]
    control: Callable[..., tuple[jnp.ndarray, Any]]
    diagnostics: Callable[[Any], dict[str, jnp.ndarray]]


def no_diagnostics(ctrl_state) -> dict[str, jnp.ndarray]:
    return {}


def switch(s: jnp.ndarray, delta: jnp.ndarray, smooth: bool | float = False) -> jnp.ndarray:
    """Switching function of a sliding-mode law.

    ``delta <= 0`` gives the thesis' sign(s) (eq. 4-25); ``delta > 0`` a boundary layer
    sat(s / delta) (eq. 5-3). With `smooth` (a width factor, only while tuning) the
    discontinuities become tanh so gradients pass; every result is evaluated without it.
    """
    if smooth:
        width = jnp.where(delta > 0, delta, 1e-2) * float(smooth)
        return jnp.tanh(s / width)
    safe = jnp.where(delta > 0, delta, 1.0)
    return jnp.where(delta > 0, jnp.clip(s / safe, -1.0, 1.0), jnp.sign(s))


def desired_attitude(ux: jnp.ndarray, uy: jnp.ndarray, psi: jnp.ndarray, tilt_max: float):
    """Pitch and roll that realise the virtual inputs ux, uy at yaw psi.

    Inverts ``ux = c(phi) s(theta) c(psi) + s(phi) s(psi)``,
    ``uy = c(phi) s(theta) s(psi) - s(phi) c(psi)``; at psi = 0 this is the thesis'
    ``phi_d = -asin(uy)``, ``theta_d = asin(ux / cos(phi_d))``. The arguments are clipped so
    a large demand asks for at most `tilt_max` instead of producing NaN.
    """
    sps, cps = jnp.sin(psi), jnp.cos(psi)
    lim = jnp.sin(tilt_max)
    sphi = jnp.clip(ux * sps - uy * cps, -lim, lim)
    phi_d = jnp.arcsin(sphi)
    sth = jnp.clip((ux * cps + uy * sps) / jnp.cos(phi_d), -lim, lim)
    return jnp.arcsin(sth), phi_d


def gyro_coupling(nominal: Params, meas: jnp.ndarray) -> jnp.ndarray:
    """Inertia-coupling accelerations (3,) of pitch, roll and yaw in eq. 4-13 (Omega unknown)."""
    thd, phd, psd = meas[7], meas[9], meas[11]
    p = nominal
    return jnp.stack([
        (p.Jy - p.Jz) / p.Jx * phd * psd,
        (p.Jz - p.Jx) / p.Jy * thd * psd,
        (p.Jx - p.Jy) / p.Jz * thd * phd,
    ])
