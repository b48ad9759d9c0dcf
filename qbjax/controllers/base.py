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
import numpy as np

from qbjax.params import Params
from qbjax.plant import computed_once, sincos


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


_F32 = np.float32
# Cephes asinf: minimax polynomial of (asin(x) - x) / x^3 in x^2 on |x| <= 0.5.
_ASIN = (_F32(4.2163199048e-2), _F32(2.4181311049e-2), _F32(4.5470025998e-2),
         _F32(7.4953002686e-2), _F32(1.6666752422e-1))


def arcsin(x: jnp.ndarray) -> jnp.ndarray:
    """asin(x) for |x| <= 1; in float32 by a polynomial that XLA vectorises.

    As with `qbjax.plant.sincos`: XLA on the CPU lowers asin to the C library's scalar
    atan2, one element at a time, and the position loop of SMC and BSC needs two per step.
    The Cephes reduction (|x| > 0.5 through asin(x) = pi/2 - 2 asin(sqrt((1 - |x|) / 2)))
    and polynomial stay within 2.5 ulp of the exact value on [-1, 1] (the worst just above
    |x| = 0.5), and within 0.7 ulp for |x| <= sin(0.5), the tilt demands of
    `desired_attitude`. Other dtypes use `jnp.arcsin`.
    """
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.arcsin(x)
    a = jnp.abs(x)
    big = a > 0.5
    z = jnp.where(big, _F32(0.5) * (_F32(1.0) - a), a * a)
    r = jnp.where(big, jnp.sqrt(jnp.where(big, z, 1.0)), a)  # sqrt'(0) kept out of the gradient
    poly = ((((_ASIN[0] * z + _ASIN[1]) * z + _ASIN[2]) * z + _ASIN[3]) * z + _ASIN[4]) * z * r + r
    y = jnp.where(big, _F32(np.pi / 2) - (poly + poly), poly)
    return jnp.where(x < 0.0, -y, y)


def desired_attitude(ux: jnp.ndarray, uy: jnp.ndarray, psi: jnp.ndarray, tilt_max: float):
    """Pitch and roll that realise the virtual inputs ux, uy at yaw psi.

    Inverts ``ux = c(phi) s(theta) c(psi) + s(phi) s(psi)``,
    ``uy = c(phi) s(theta) s(psi) - s(phi) c(psi)``; at psi = 0 this is the thesis'
    ``phi_d = -asin(uy)``, ``theta_d = asin(ux / cos(phi_d))``. The arguments are clipped so
    a large demand asks for at most `tilt_max` instead of producing NaN. sin, cos and asin
    are the vectorised float32 ones (`qbjax.plant.sincos`, `arcsin`).
    """
    sps, cps = sincos(psi)
    lim = np.sin(tilt_max)
    sphi = jnp.clip(ux * sps - uy * cps, -lim, lim)
    phi_d = arcsin(sphi)
    sth = jnp.clip((ux * cps + uy * sps) / sincos(phi_d)[1], -lim, lim)
    # Computed once: XLA would copy the polynomials into each kernel that reads them.
    return computed_once(arcsin(sth), phi_d)


def gyro_coupling(nominal: Params, meas: jnp.ndarray) -> jnp.ndarray:
    """Inertia-coupling accelerations (3,) of pitch, roll and yaw in eq. 4-13 (Omega unknown)."""
    thd, phd, psd = meas[7], meas[9], meas[11]
    p = nominal
    return jnp.stack([
        (p.Jy - p.Jz) / p.Jx * phd * psd,
        (p.Jz - p.Jx) / p.Jy * thd * psd,
        (p.Jx - p.Jy) / p.Jz * thd * phd,
    ])
