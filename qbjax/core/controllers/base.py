"""What every controller is, and the pieces the thesis' controllers share.

The controller protocol. A controller is a set of pure functions; gains travel as an
explicit pytree so that `jax.grad` reaches them:

    default_gains() -> gains                          # the hand-chosen gains pytree
    init_state(gains, nominal) -> ctrl_state
    control(gains, nominal, meas, ref, ctrl_state, t, dt) -> (F_cmd, ctrl_state)
    diagnostics(ctrl_state) -> dict[str, scalar]     # recorded per rollout

A controller sees only what a flying vehicle knows: `nominal` is its model (never the
sampled truth, a `qbjax.core.params.Params`), `meas` the (12,) measured rigid-body state
``[x, xd, y, yd, z, zd, theta, thetad, phi, phid, psi, psid]``, `ref` a
`qbjax.core.reference.Ref` (position, its four derivatives and yaw), `t` the time [s], `dt`
the control period [s], and `F_cmd` the (4,) rotor force commands [N] before saturation.
It never receives the scenario (true parameters, fault, disturbances).

An oracle (``Controller.oracle``, e.g. the thesis' AFTC ``aftc_oracle``) is told the fault:
the rollout passes ``control(..., fault=knowledge)`` each control period, a
`qbjax.core.scenario.FaultKnowledge` (whether a fault is present and each rotor's current
loss, `qbjax.core.scenario.fault_knowledge`): what the thesis assumes a perfect FDD
delivers, and no more (not the onset to come, nor the fault's shape).

A controller that diagnoses faults itself reports its record in `diagnostics` under the
keys of `qbjax.core.controllers.fdd.diagnostics` (at least ``fdd_time`` and ``fdd_rotor``);
the rollout scores it against the true fault with the other metrics (``fdd_delay``,
``fdd_false_alarm``, ``fdd_correct``; `qbjax.core.metrics.fdd_verdict`).

Each function sees one rollout: the rollout vmaps them over the batch and jits the whole
flight, so they must be traceable (no Python branching on traced values, no host
callbacks); `ctrl_state` is any pytree of arrays with a shape that does not change over
the flight.

The gains are a frozen dataclass registered as a pytree (``jax.tree_util.register_dataclass``)
or a NamedTuple, whose fields are arrays (or nested gains of the same kind): gains files
(``configs/gains/<name>.yaml``) map field names to lists of numbers, and `qbjax tune`
tunes every positive floating entry. A controller may accept a keyword ``smooth`` in
`control` (a tanh width that replaces its discontinuities while gains are tuned by
gradient); one that does not is tuned with its own law.

A controller of your own needs no change to qbjax: build a `Controller` in any importable
module and name it in a study as ``module:attribute`` (or register it as an entry point of
the group ``qbjax.controllers``; see `qbjax.core.controllers`). ``examples/mylab`` is one, an
LQR position and attitude controller.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from qbjax.core.params import Params
from qbjax.core.plant import computed_once, sincos


class Controller(NamedTuple):
    """A registered controller: its name, gain type and pure functions (module docstring)."""

    name: str
    gains_type: type
    default_gains: Callable[[], Any]
    init_state: Callable[..., Any]
    control: Callable[..., tuple[jnp.ndarray, Any]]
    diagnostics: Callable[[Any], dict[str, jnp.ndarray]]
    oracle: bool = False
    """True: `control` takes the keyword ``fault``, the true fault's `FaultKnowledge`."""


PROTOCOL: tuple[str, ...] = ("default_gains", "init_state", "control", "diagnostics")
"""The functions every controller has (module docstring)."""


def _is_gains(gains) -> bool:
    """A dataclass instance or a NamedTuple: the gains layouts files and tuning read."""
    import dataclasses

    if dataclasses.is_dataclass(gains) and not isinstance(gains, type):
        return True
    return isinstance(gains, tuple) and hasattr(gains, "_fields")


def as_controller(obj) -> Controller:
    """`obj` as a `Controller`, checked against the protocol (module docstring).

    Accepts a `Controller`, or any object with the protocol's functions (and optionally
    ``name``, ``gains_type`` and ``oracle``), e.g. a module or a class instance.

    Raises:
        TypeError: what is missing or wrong.
    """
    if not isinstance(obj, Controller):
        missing = [f for f in PROTOCOL if not callable(getattr(obj, f, None))]
        if missing:
            raise TypeError(f"{type(obj).__name__} object lacks {', '.join(missing)} (a "
                            "controller needs default_gains, init_state, control and "
                            "diagnostics; see qbjax.core.controllers.base)")
        name = getattr(obj, "name", None) or getattr(obj, "__name__", type(obj).__name__)
        obj = Controller(name=str(name), gains_type=getattr(obj, "gains_type", object),
                         default_gains=obj.default_gains, init_state=obj.init_state,
                         control=obj.control, diagnostics=obj.diagnostics,
                         oracle=bool(getattr(obj, "oracle", False)))
    bad = [f for f in PROTOCOL if not callable(getattr(obj, f))]
    if bad:
        raise TypeError(f"{', '.join(bad)} must be callable")
    try:
        gains = obj.default_gains()
    except Exception as exc:
        raise TypeError(f"default_gains() failed: {exc!r}") from None
    if not _is_gains(gains):
        raise TypeError(f"default_gains() returned {type(gains).__name__}; gains must be a "
                        "dataclass (registered as a pytree) or a NamedTuple of arrays")
    return obj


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

    As with `qbjax.core.plant.sincos`: XLA on the CPU lowers asin to the C library's scalar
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
    are the vectorised float32 ones (`qbjax.core.plant.sincos`, `arcsin`).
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
