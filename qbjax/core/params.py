"""Physical parameters of the Qball-X4 (thesis Tables 3-1, 3-2) and the identified set.

`Params` is an immutable pytree: the plant integrates a *sampled* (true) copy of it and the
controllers are handed the *nominal* copy. Values the thesis does not give are named fields
whose docstring says why the default was chosen.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

G = 9.81  # m/s^2


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Qball-X4 plant parameters; every field is a scalar (or a batch of scalars).

    Attributes:
        m: mass [kg]. Table 3-2: 1.422.
        Jx: pitch moment of inertia [kg m^2]. Table 3-1: 0.03. (The thesis pairs Jx with
            pitch theta and the rotor pair F1, F2.)
        Jy: roll moment of inertia [kg m^2]. Table 3-1: 0.03.
        Jz: yaw moment of inertia [kg m^2]. Table 3-1: 0.04.
        l: arm length, rotor to centre [m]. Table 3-2: 0.2.
        Ka: actuator gain, force per unit PWM [N]. Table 3-2: 120.
        omega_act: actuator bandwidth of F = Ka w/(s+w) W [rad/s]. Table 3-2: 15.
        c: yaw torque per unit rotor force [m]. Not given; 0.02 m is the mean of the
            identified yaw gains p10*Jz/Ka of Tables 3-9..3-11 (42.2, 65.3, 79.5 per PWM).
        Jr: rotor inertia [kg m^2]. Not given; 3.4e-5 is the order of a 10-inch propeller
            with its motor bell, the Qball-X4's rotor size.
        dx, dy, dz: translational drag per unit mass [1/s]. Not given; 0.05 gives ~1 %
            of the commanded acceleration at the square's 0.1 m/s legs, i.e. a small
            disturbance, as the thesis treats drag.
        dtheta, dphi, dpsi: rotational drag per unit inertia [1/s]. Not given; 0.05 by the
            same reasoning.
        F_max: thrust limit per rotor [N]. Not given; 8.0 N is 2.3x the hover share
            m*g/4 = 3.49 N, a usual thrust-to-weight ratio for an indoor quadrotor, and
            leaves room for the square's manoeuvres and a 60 % single-rotor loss.
        g: gravity [m/s^2].
    """

    m: jax.Array | float = 1.422
    Jx: jax.Array | float = 0.03
    Jy: jax.Array | float = 0.03
    Jz: jax.Array | float = 0.04
    l: jax.Array | float = 0.2
    Ka: jax.Array | float = 120.0
    omega_act: jax.Array | float = 15.0
    c: jax.Array | float = 0.02
    Jr: jax.Array | float = 3.4e-5
    dx: jax.Array | float = 0.05
    dy: jax.Array | float = 0.05
    dz: jax.Array | float = 0.05
    dtheta: jax.Array | float = 0.05
    dphi: jax.Array | float = 0.05
    dpsi: jax.Array | float = 0.05
    F_max: jax.Array | float = 8.0
    g: jax.Array | float = G

    def replace(self, **changes) -> Params:
        return dataclasses.replace(self, **changes)

    def astype(self, dtype) -> Params:
        """All fields as arrays of `dtype` (the rollout's precision)."""
        return jax.tree.map(lambda v: jnp.asarray(v, dtype), self)

    def without_drag(self) -> Params:
        """The same parameters with every drag coefficient zero (the thesis' nominal runs)."""
        z = 0.0 * jnp.asarray(self.dx)
        return self.replace(dx=z, dy=z, dz=z, dtheta=z, dphi=z, dpsi=z)


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Params))
"""Field names of `Params`, in order (config keys for uncertainty use these)."""


def nominal_params(drag: bool = True) -> Params:
    """The thesis' parameters (Tables 3-1, 3-2) plus the documented assumptions.

    Args:
        drag: keep the drag coefficients; `False` zeroes them, as in the thesis' nominal runs.
    """
    p = Params()
    return p if drag else p.without_drag()


def hover_force(p: Params) -> jax.Array | float:
    """Force per rotor that balances gravity with four healthy rotors [N]."""
    return p.m * p.g / 4.0


# --- Identified attitude parameters (Tables 3-3..3-11) ------------------------------------
# pitch:  theta'' = p1 theta' + p2 (F1 - F2) + p3 phi' psi'
# roll:   phi''   = p5 phi'   + p6 (F3 - F4) + p7 theta' psi'
# yaw:    psi''   = p9 psi'   + p10 (F1 + F2 - F3 - F4)
# Inputs are PWM differences. Each entry: four runs, their average, and the thesis' error
# bound (half the spread) for the initial conditions IC1..IC3.
IDENTIFIED: dict[str, dict[str, dict[str, tuple[float, ...] | float]]] = {
    "p1": {
        "IC1": {"runs": (-3.0699, -0.3252, 0.1762, 0.1482), "mean": -0.7677, "bound": 2.3022},
        "IC2": {"runs": (-0.0531, -1.6056, 1.4168, -0.3608), "mean": -0.1507, "bound": 1.5675},
        "IC3": {"runs": (-0.7962, 0.1648, 1.0136, -0.7999), "mean": -0.1044, "bound": 1.1180},
    },
    "p2": {
        "IC1": {"runs": (3.1029, 2.4674, 4.3268, 6.6427), "mean": 4.1349, "bound": 2.5078},
        "IC2": {"runs": (-0.2917, 5.4627, 1.7824, 4.2282), "mean": 2.7954, "bound": 2.6673},
        "IC3": {"runs": (-2.1213, 4.0321, 0.5105, 2.2020), "mean": 1.1558, "bound": 3.2771},
    },
    "p3": {
        "IC1": {"runs": (2.8679, -4.7796, -7.2080, -8.9897), "mean": -4.5274, "bound": 4.4623},
        "IC2": {"runs": (-4.1946, 2.7320, -1.6919, -5.0817), "mean": -2.0591, "bound": 4.7911},
        "IC3": {"runs": (-4.8125, -3.0568, -0.7622, -1.2323), "mean": -2.4659, "bound": 2.3466},
    },
    "p5": {
        "IC1": {"runs": (0.4846, -0.5849, 0.3840, 0.6892), "mean": 0.2432, "bound": 0.8281},
        "IC2": {"runs": (-1.2261, -1.4324, -0.1349, 0.9382), "mean": -0.4638, "bound": 1.4020},
        "IC3": {"runs": (-0.7034, 1.8087, 0.9004, 2.7565), "mean": 1.1906, "bound": 1.8940},
    },
    "p6": {
        "IC1": {"runs": (1.0983, 2.2949, 1.0421, 2.0951), "mean": 1.6326, "bound": 0.6623},
        "IC2": {"runs": (1.3172, 5.4702, 2.3934, 1.6203), "mean": 2.7003, "bound": 2.7699},
        "IC3": {"runs": (2.2475, 2.3508, 2.2209, 0.0436), "mean": 1.7157, "bound": 1.6721},
    },
    "p7": {
        "IC1": {"runs": (1.5755, -1.0558, 7.4659, 0.2552), "mean": 2.0602, "bound": 5.4057},
        "IC2": {"runs": (-1.1282, -0.5925, -0.9432, -0.6028), "mean": -0.8167, "bound": 0.3115},
        "IC3": {"runs": (-1.4136, 0.5491, -0.3518, 0.6769), "mean": -0.1349, "bound": 1.2787},
    },
    "p9": {
        "IC1": {"runs": (-0.3036, 7.7218, 10.7151, 10.0678), "mean": 7.0503, "bound": 7.3539},
        "IC2": {"runs": (-8.2324, 5.6769, 7.7716, 2.3841), "mean": 1.9001, "bound": 10.1325},
        "IC3": {"runs": (1.2428, 4.0248, 6.4178, 10.4587), "mean": 5.5360, "bound": 4.9227},
    },
    "p10": {
        "IC1": {"runs": (37.3767, 44.9528, 41.5903, 44.6962), "mean": 42.1540, "bound": 4.7773},
        "IC2": {"runs": (51.2026, 54.8508, 74.1427, 81.0267), "mean": 65.3056, "bound": 15.7211},
        "IC3": {"runs": (91.1459, 71.9005, 75.6902, 79.1548), "mean": 79.4728, "bound": 11.6731},
    },
}


def identified_spread(name: str) -> tuple[float, float]:
    """Pooled mean and sample standard deviation of one identified parameter (12 runs).

    Args:
        name: one of the keys of `IDENTIFIED` (``"p1"`` .. ``"p10"``).

    Returns:
        ``(mean, std)`` over the four runs of each of the three initial conditions.
    """
    runs = [r for ic in IDENTIFIED[name].values() for r in ic["runs"]]  # type: ignore[union-attr]
    n = len(runs)
    mean = sum(runs) / n
    var = sum((r - mean) ** 2 for r in runs) / (n - 1)
    return mean, var**0.5
