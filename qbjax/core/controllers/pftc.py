"""Passive fault-tolerant sliding-mode control (thesis §5.2.1, eq. 5-1..5-3).

One fixed controller for healthy and faulty flight: the SMC structure of eq. 4-24 with its
own gains and the thesis' boundary-layer law (eq. 5-3)

    u_i = u_hat_i + kps_i * clip(s_i, -delta_i, delta_i),

a clip of s itself (not sat(s / delta)): inside the layer the switching term is the linear
gain kps_i on s_i, outside it the constant kps_i * delta_i. The equivalent control u_hat_i
and the surfaces s_i are those of SMC (`qbjax.core.controllers.smc.smc_inputs`, reused as is:
``kps * clip(s, -delta, delta) = (kps * delta) * sat(s / delta)``).

Why the gains differ from SMC's. A loss k of one rotor at hover is a constant matched
disturbance of k F_h / m = 2.45 k m/s^2 on z, k l F_h / J = 23.3 k rad/s^2 on pitch or roll
and k c F_h / Jz = 1.75 k rad/s^2 on yaw (F_h = m g / 4). In the layer the channel's error
obeys ``e'' + lambda e' + 2 kp e + K s = d`` with K = b kps (b the channel's input gain:
1 for z, l for pitch/roll, c for yaw, u1 ~ g for x/y): its integral part removes d only while
|d| <= b kps delta, the layer's authority A. Beyond it the error settles at an offset
``(d - A) / 2 kp`` and the integral winds up uselessly. A passive controller must carry, in
every flight, the authority and the stiffness the worst fault it is meant for needs:

1. Authority (`fault_authority`): A = 1.5 times the disturbance of a 30 % loss of any one
   rotor at hover: z 1.10 m/s^2, pitch/roll 10.5 rad/s^2, yaw 0.79 rad/s^2; 1 m/s^2 on x, y
   (what a 0.1 rad attitude transient asks of the position loop). SMC's defaults carry
   about a 15 % loss.
2. Loop shape (`LOOP_*`: lambda, kp, K per channel). An abrupt loss tilts the vehicle until
   the attitude integral has taken the new torque over, and the tilt drives the position
   error; so the attitude loop gets a stiffer integral than SMC's (lambda 8, kp 20, K 10
   against SMC's 8, 8, 8): linearised with the 15 rad/s rotor lag its poles are -2.5, -6.0
   and -3.2 +- 13.8j (SMC's: -1.0, -5.5, -4.3 +- 12.7j), and the peak tilt of a step torque
   falls from 0.013 to 0.010 rad per rad/s^2 and settles in 1.2 s instead of 2.7 s. The
   position integral weight is doubled (kp 1) so x, y recover the offset the transient
   leaves; z takes lambda 4, kp 4, K 4. Candidates flown in ``studies/chapter5.py``
   (``results/chapter5/pftc_design.csv``: healthy, 15-45 % on rotor 4, 15 and 30 % on
   rotor 1, default noise): SMC's loop shape with this authority peaks at 56 mm after a 15 %
   loss and at 0.92 m after 35 %; this shape at 29 mm and 0.18 m, the smallest peak at 25 %
   and 45 % and within 4 mm of the best candidate at 15 and 30 % (attitude kp 24 does 0.16 m
   at 35 % but 0.91 m at 45 %); healthy, 12 mm against SMC's 17 mm.

The trade-off the thesis names is the authority: a wider layer rejects larger faults but
also lets large errors (take-off, corners) command proportionally more, where SMC's
switching term stays bounded.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from qbjax.core.controllers.base import Controller
from qbjax.core.controllers.smc import SMCGains, SMCState, smc_inputs
from qbjax.core.params import Params
from qbjax.core.plant import mixer_inv

DESIGN_LOSS = 0.30  # single-rotor loss the PFTC layer is sized for
MARGIN = 1.5  # authority over the design disturbance
LATERAL_AUTHORITY = 1.0  # m/s^2, x/y layer authority


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PFTCGains:
    """PFTC gains (eq. 5-1..5-3), each (6,) over channels (x, y, z, theta, phi, psi).

    Attributes:
        lam: surface slope lambda_pi [1/s].
        kp: integral weight k_pi [1/s^2] (also the doubled proportional term).
        kps: gain k_psi on s inside the boundary layer, in the channel's input units per
            unit of s.
        delta: half-width delta_i of the layer, in units of s [m/s or rad/s]; > 0.
    """

    lam: jax.Array
    kp: jax.Array
    kps: jax.Array
    delta: jax.Array


def channel_input_gain(nominal: Params) -> tuple[float, ...]:
    """b_i: acceleration per unit of each channel's control input (u1 ~ g for x, y)."""
    return (float(nominal.g), float(nominal.g), 1.0, float(nominal.l), float(nominal.l),
            float(nominal.c))


def hover_fault_disturbance(nominal: Params, k: float) -> tuple[float, ...]:
    """Accelerations (z, pitch/roll, yaw) a loss k of one rotor causes at hover."""
    p = nominal
    dF = k * float(p.m) * float(p.g) / 4.0
    return (dF / float(p.m), float(p.l) * dF / float(p.Jx), float(p.c) * dF / float(p.Jz))


# Loop shape (module docstring, step 2): (lambda, kp, K = b kps) of each channel.
LOOP_XY = (2.0, 1.0, 3.0)
LOOP_Z = (4.0, 4.0, 4.0)
LOOP_ATT = (8.0, 20.0, 10.0)
LOOP_YAW = (4.0, 2.0, 2.0)


def design(nominal: Params, authority) -> PFTCGains:
    """Gains of the loop shape above with the given layer authority.

    Args:
        nominal: model parameters (l, c, g set the channels' input gains b).
        authority: (6,) largest disturbance acceleration each channel's layer may reject
            [m/s^2, rad/s^2].

    Returns:
        `PFTCGains` with kps = K / b and delta = authority / K.
    """
    loops = (LOOP_XY, LOOP_XY, LOOP_Z, LOOP_ATT, LOOP_ATT, LOOP_YAW)
    lam, kp, K = (list(col) for col in zip(*loops, strict=True))
    b = channel_input_gain(nominal)
    authority = [float(a) for a in authority]
    return PFTCGains(
        lam=jnp.array(lam),
        kp=jnp.array(kp),
        kps=jnp.array([Ki / bi for Ki, bi in zip(K, b, strict=True)]),
        delta=jnp.array([a / Ki for a, Ki in zip(authority, K, strict=True)]),
    )


def fault_authority(nominal: Params, loss: float, margin: float = MARGIN,
                    lateral: float = LATERAL_AUTHORITY) -> tuple[float, ...]:
    """(6,) layer authority for a single-rotor loss `loss` at hover, times `margin`."""
    dz, datt, dyaw = hover_fault_disturbance(nominal, loss)
    return (lateral, lateral, margin * dz, margin * datt, margin * datt, margin * dyaw)


def default_gains() -> PFTCGains:
    nom = Params()
    return design(nom, fault_authority(nom, DESIGN_LOSS))


def as_smc_gains(gains: PFTCGains) -> SMCGains:
    """The same law in SMC's form: kps clip(s, -delta, delta) = (kps delta) sat(s / delta)."""
    return SMCGains(lam=gains.lam, kp=gains.kp, ks=gains.kps * gains.delta, delta=gains.delta)


def init_state(gains: PFTCGains, nominal: Params) -> SMCState:
    return SMCState(int_e=jnp.zeros(6, jnp.result_type(nominal.m, jnp.float32)))


def control(gains: PFTCGains, nominal: Params, meas, ref, state: SMCState, t, dt, smooth=False):
    U, int_e = smc_inputs(as_smc_gains(gains), nominal, meas, ref, state.int_e, dt, smooth)
    return mixer_inv(nominal, U), SMCState(int_e)


def diagnostics(state: SMCState) -> dict[str, jnp.ndarray]:
    return {}


CONTROLLER = Controller(
    name="pftc",
    gains_type=PFTCGains,
    default_gains=default_gains,
    init_state=init_state,
    control=control,
    diagnostics=diagnostics,
)
