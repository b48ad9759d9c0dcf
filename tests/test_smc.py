"""SMC (thesis eq. 4-14..4-25) held to its designed surface dynamics, in closed loop.

With the model exact, the law cancels gravity, drag and the inertia coupling, so that each
channel's error obeys ``e'' + lambda e' + 2 kp e = -b ks sw(s)``, ``s = e' + lambda e +
kp int(e)`` (b: cos(phi) cos(theta) for z, l for pitch and roll, c for yaw). That ODE is
integrated here by SciPy, independently of the law, and compared with the error the law
produces on the full nonlinear plant (`qbjax.core.plant.vector_field`: drag on every axis,
inertia coupling, yaw away from zero). A law with a sign error in any one cancellation term
(a mutation made inside the test) must fail the same comparison.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from qbjax.core import plant
from qbjax.core.controllers import smc
from qbjax.core.integrators import rk4
from qbjax.core.params import nominal_params
from qbjax.core.reference import Ref, Square
from qbjax.core.rollout import SimConfig, make_rollout
from qbjax.core.scenario import default_noise, make_scenario, stack

DTC = 1e-3  # control period of the test loop [s] (ZOH error O(DTC) against the ODE)
T_END = 3.0
Z_REF = 1.0
# Exact model, chosen so that every cancelled term is large: drag 1/s on every checked axis
# (20x the default), inertias far apart (coupling coefficients (Jy - Jz)/Jx = -2,
# (Jz - Jx)/Jy = 1.5, (Jx - Jy)/Jz = -0.25) and rates of 1-3 rad/s on all three axes.
# No translational drag in x, y: the position loop is switched off there (below), so the
# desired pitch and roll stay exactly zero.
TRUE = nominal_params().replace(Jx=0.015, Jy=0.03, Jz=0.06, dx=0.0, dy=0.0, dz=1.0,
                                dtheta=1.0, dphi=1.0, dpsi=1.0)
G = smc.default_gains()
GAINS = dataclasses.replace(G, lam=G.lam.at[:2].set(0.0), kp=G.kp.at[:2].set(0.0),
                            ks=G.ks.at[:2].set(0.0))
# theta, phi, psi and z away from their targets (0, 0, 0, Z_REF), all rates non-zero.
X0 = np.zeros(12)
X0[[plant.Z, plant.ZD, plant.TH, plant.THD, plant.PH, plant.PHD, plant.PS, plant.PSD]] = \
    [0.8, 0.3, 0.15, 2.5, -0.12, -3.0, 0.6, 1.0]
CHANNELS = {"z": (2, plant.Z), "theta": (3, plant.TH), "phi": (4, plant.PH),
            "psi": (5, plant.PS)}  # gain index, state index
MUTATIONS = ("dz", "dtheta", "dphi", "dpsi", "coupling_theta", "coupling_phi",
             "coupling_psi", "g")


def _closed_loop():
    """Jitted loop: SMC at 1 kHz, ZOH, actuators without lag (the commanded force arrives:
    the designed dynamics ignore the rotor lag), RK4 in 4 substeps. Arguments: the
    controller's model and a (3,) factor on its inertia-coupling terms (the mutations)."""
    ref = Ref(jnp.array([0.0, 0.0, Z_REF]), jnp.zeros(3), jnp.zeros(3), jnp.zeros(3),
              jnp.zeros(3), jnp.zeros(()))
    p = TRUE.replace(omega_act=0.0)  # F_dot = 0: the force set each period is held
    orig = smc.gyro_coupling

    def run(model, coup_factor):
        def step(carry, _):
            x, int_e = carry
            U, int_e = smc.smc_inputs(GAINS, model, x[:12], ref, int_e, DTC)
            F = plant.mixer_inv(model, U)
            x = x.at[12:].set(F)
            for _ in range(4):
                x = rk4(plant.vector_field, x, DTC / 4, F, p, jnp.ones(4))
            return (x, int_e), x[:12]

        smc.gyro_coupling = lambda nom, meas: coup_factor * orig(nom, meas)
        try:
            x0 = jnp.concatenate([jnp.asarray(X0), jnp.zeros(4)])
            _, xs = jax.lax.scan(step, (x0, jnp.zeros(6)), None, length=int(T_END / DTC))
        finally:
            smc.gyro_coupling = orig
        return jnp.concatenate([jnp.asarray(X0)[None], xs[:-1]])  # state at each control time

    return jax.jit(run)


def _designed(channel, b_of_t):
    """SciPy: e'' + lambda e' + 2 kp e = -b(t) ks sat(s / delta), s = e' + lambda e + kp I."""
    i, k = CHANNELS[channel]
    lam, kp, ks, dl = (float(np.asarray(v)[i]) for v in (GAINS.lam, GAINS.kp, GAINS.ks,
                                                          GAINS.delta))
    target = Z_REF if channel == "z" else 0.0
    e0, de0 = target - X0[k], -X0[k + 1]

    def rhs(t, y):
        e, de, integ = y
        s = de + lam * e + kp * integ
        return [de, -lam * de - 2 * kp * e - b_of_t(t) * ks * np.clip(s / dl, -1, 1), e]

    t = np.arange(int(T_END / DTC)) * DTC
    sol = solve_ivp(rhs, (0.0, t[-1]), [e0, de0, 0.0], t_eval=t, rtol=1e-10, atol=1e-12,
                    max_step=DTC)
    return sol.y[0]


@pytest.fixture(scope="module")
def flights():
    """The exact law and each mutated one, flown from X0 (float64)."""
    with jax.enable_x64(True):
        run = _closed_loop()
        model = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), TRUE)
        out = {"exact": np.asarray(run(model, jnp.ones(3)))}
        for m in MUTATIONS:
            if m.startswith("coupling"):
                axis = ("theta", "phi", "psi").index(m.split("_")[1])
                out[m] = np.asarray(run(model, jnp.ones(3).at[axis].set(-1.0)))
            else:
                out[m] = np.asarray(run(model.replace(**{m: -getattr(model, m)}), jnp.ones(3)))
    return out


def _error(states, channel):
    k = CHANNELS[channel][1]
    return (Z_REF if channel == "z" else 0.0) - states[:, k]


def _b_of_t(states, channel):
    t = np.arange(len(states)) * DTC
    if channel == "z":
        b = np.cos(states[:, plant.PH]) * np.cos(states[:, plant.TH])
        return lambda s: np.interp(s, t, b)
    b = float(TRUE.c) if channel == "psi" else float(TRUE.l)
    return lambda s: b


@pytest.fixture(scope="module")
def designed(flights):
    """Each channel's designed error (SciPy) and its scale; z's b(t) is the exact flight's
    tilt cos(phi) cos(theta)."""
    x = flights["exact"]
    return {ch: (_designed(ch, _b_of_t(x, ch)), np.max(np.abs(_error(x, ch))))
            for ch in CHANNELS}


def _deviation(states, channel, designed):
    """Largest |e_law - e_designed| relative to the error's size (inf if the flight blew
    up)."""
    ref, scale = designed[channel]
    d = np.max(np.abs(_error(states, channel) - ref)) / scale
    return float(np.nan_to_num(d, nan=np.inf))


TOL = 0.01


@pytest.mark.parametrize("channel", list(CHANNELS))
def test_each_channel_obeys_its_designed_surface_dynamics(flights, designed, channel):
    """Within 1 % of the error's size over 3 s (the ZOH and the rectangle-rule integral at
    1 kHz are the only differences; measured 0.07-0.4 %), with every cancelled term large."""
    x = flights["exact"]
    assert np.max(np.abs(x[:, plant.PSD])) > 0.5 and np.max(np.abs(x[:, plant.PHD])) > 0.5
    assert _deviation(x, channel, designed) < TOL


@pytest.mark.parametrize("mutation", MUTATIONS)
def test_a_sign_error_in_any_cancellation_term_breaks_them(flights, designed, mutation):
    """Flip the sign of one cancelled term in the law: some channel leaves its designed
    dynamics by at least twice the exact law's tolerance."""
    worst = max(_deviation(flights[mutation], ch, designed) for ch in CHANNELS)
    assert worst > 2 * TOL, (mutation, worst)


def test_mutations_are_what_they_claim():
    """The drag mutation flips the sign of exactly the term -d * rate of the channel's
    commanded acceleration (checked on the law's output, one step, model otherwise equal)."""
    meas = jnp.asarray(X0)
    ref = Ref(jnp.array([0.0, 0.0, Z_REF]), jnp.zeros(3), jnp.zeros(3), jnp.zeros(3),
              jnp.zeros(3), jnp.zeros(()))
    U, _ = smc.smc_inputs(GAINS, TRUE, meas, ref, jnp.zeros(6), DTC)
    Um, _ = smc.smc_inputs(GAINS, TRUE.replace(dtheta=-TRUE.dtheta), meas, ref, jnp.zeros(6),
                           DTC)
    # u2 = (... + dtheta thetad ...) / l: flipping dtheta moves it by 2 dtheta thetad / l.
    want = 2 * float(TRUE.dtheta) * X0[plant.THD] / float(TRUE.l)
    assert float(U[1] - Um[1]) == pytest.approx(want, rel=1e-5)
    np.testing.assert_array_equal(np.asarray(U)[[0, 2, 3]], np.asarray(Um)[[0, 2, 3]])


# --- chattering: the thesis' pure sign law (delta = 0) against the boundary layer ----------

def command_variation(F_cmd: np.ndarray, dt: float) -> np.ndarray:
    """Total variation of each rollout's rotor commands per second, sum_i sum_k |dF_i| / T."""
    return np.abs(np.diff(F_cmd, axis=1)).sum(axis=(1, 2)) / (F_cmd.shape[1] * dt)


@pytest.fixture(scope="module")
def sign_law_flights():
    """6 s of the Chapter 4 square (take-off, hover) with default noise, each law."""
    cfg = SimConfig(square=Square(duration=6.0), record_every=1)
    p = nominal_params()
    sc = stack([make_scenario(p, noise=default_noise(), seed=4)] * 2)
    run = make_rollout(cfg, "smc")
    out = {}
    for name, g in (("layer", G), ("sign", dataclasses.replace(G, delta=jnp.zeros(6)))):
        o = run(g, p, sc)
        out[name] = (np.asarray(o["record"]["F_cmd"])[:1], o)
    return cfg, out


def test_pure_sign_law_chatters_the_rotors(sign_law_flights):
    """By hand: one flip of sw in pitch or roll moves F1 - F2 (F3 - F4) by 2 ks J = 1.2 N,
    i.e. 1.2 N of total variation; one in yaw moves all four by 2 ks Jz / 4 = 0.4 N, 1.6 N.
    Flipping every 200 Hz period, that is 800 N/s; the sign law must show at least half of
    it, and many times the boundary layer's (whose variation is the noise through its
    finite loop gain), which is why the layer is the default."""
    cfg, out = sign_law_flights
    tv = {k: float(command_variation(v[0], cfg.dt_control)[0]) for k, v in out.items()}
    flip = 2 * 20.0 * (0.03 + 0.03 + 0.04)  # N per flip of all three attitude channels
    assert flip / cfg.dt_control == pytest.approx(800.0)
    assert tv["sign"] > 0.5 * flip / cfg.dt_control, tv
    assert tv["sign"] > 5.0 * tv["layer"], tv
    for _, o in out.values():
        assert not bool(o["crashed"][0])
