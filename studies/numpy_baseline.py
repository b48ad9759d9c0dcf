"""The rollout in plain NumPy: the same plant, SMC, sensors and metrics, for benchmarking.

A reference implementation written the way one would without JAX: arrays of shape (n, B)
with the batch as the last axis, one NumPy call per operation, a Python loop over time.
`simulate` flies a whole batch at once (vectorised); `simulate_per_rollout` loops over the
rollouts one at a time, the way a scalar simulator is usually driven. Both follow
`qbjax.core.rollout` step by step (thesis eq. 4-13 plant with eq. 3-7 rotor lags, RK4 at dt with
`substeps` per control period, SMC of §4.2 with boundary layers, window statistics and the
robustness metrics accumulated per step), at the precision of `cfg.dtype`.

Differences from the JAX rollout, all immaterial to the cost: sensor noise comes from
`numpy.random.Generator.standard_normal` (not the per-rollout counter-based hash), and
sensor delays are not modelled (`cfg.max_delay` must be 0). Only SMC is implemented.

    python studies/numpy_baseline.py --batch 100 --duration 5
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from qbjax.core.reference import WINDOWS
from qbjax.core.rollout import SimConfig

X, XD, Y, YD, Z, ZD, TH, THD, PH, PHD, PS, PSD = range(12)
TILT_CMD_MAX = 0.5  # as qbjax.core.controllers.smc
GROUND_ZERO = np.array([0, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0, 1] + [0] * 4, dtype=bool)


def _np_tree(tree):
    """A pytree of JAX arrays (e.g. a Scenario batch or Params) as plain NumPy arrays."""
    import jax

    return jax.tree.map(np.asarray, tree)


class Reference:
    """The smoothed square (qbjax.core.reference) with its first two derivatives, in NumPy."""

    def __init__(self, cfg: SimConfig, dtype):
        T, A = cfg.square.ramps()
        self.T = T.astype(dtype)
        self.A = A.astype(dtype)
        self.h = cfg.square.smooth
        self.dtype = dtype

    def __call__(self, t):
        h, w = self.h, 2.0 * self.h
        s = np.asarray(t, self.dtype)[..., None, None] - self.T
        x = np.clip((s + h) / w, 0.0, 1.0)
        x2 = x * x
        om = 1.0 - x
        P = x2 * x2 * x * (7.0 - 14.0 * x + 10.0 * x2 - 2.5 * x2 * x)
        S0 = w * P + np.maximum(s - h, 0.0)
        S1 = x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x2 * x)
        S2 = 140.0 * x2 * x * om**3 / w
        return tuple(np.sum(self.A * d, axis=-1) for d in (S0, S1, S2))  # pos, vel, acc


def window_masks(t, duration, dtype):
    lo = np.array([w[0] for w in WINDOWS] + [0.0], dtype)
    hi = np.array([w[1] for w in WINDOWS] + [duration], dtype)
    return (t >= lo) & (t <= hi)


def window_shift(cfg: SimConfig, ref: Reference) -> np.ndarray:
    """Per-window mean of the reference (6, 3), the centring of the window sums."""
    dtc = cfg.dt_control
    t = (np.arange(cfg.n_control) * dtc).astype(ref.dtype)
    pos = ref(t)[0].astype(np.float64)
    mask = window_masks(t[:, None], cfg.square.duration, ref.dtype)
    with np.errstate(invalid="ignore"):
        return np.stack([pos[mask[:, k]].mean(axis=0) if mask[:, k].any() else
                         np.full(3, np.nan) for k in range(6)])


def smc_control(g, nom, meas, ref_pos, ref_vel, ref_acc, int_e, dt):
    """The SMC law (`qbjax.core.controllers.smc`) on (12, B) measurements: forces (4, B)."""
    lam, kp, ks, delta = (v[:, None] for v in (g.lam, g.kp, g.ks, g.delta))
    pos, vel = meas[[X, Y, Z]], meas[[XD, YD, ZD]]
    th, ph, ps = meas[TH], meas[PH], meas[PS]
    rates = meas[[THD, PHD, PSD]]

    def switch(s, d):
        safe = np.where(d > 0, d, 1.0)
        return np.where(d > 0, np.clip(s / safe, -1.0, 1.0), np.sign(s))

    e_p = ref_pos[:, None] - pos
    de_p = ref_vel[:, None] - vel
    drag_p = np.array([nom.dx, nom.dy, nom.dz], meas.dtype)[:, None]
    int_p = int_e[:3] + e_p * dt
    sw_p = switch(de_p + lam[:3] * e_p + kp[:3] * int_p, delta[:3])
    a_p = ref_acc[:, None] + drag_p * vel + lam[:3] * de_p + 2.0 * kp[:3] * e_p
    tilt = np.maximum(np.cos(ph) * np.cos(th), 0.5)
    u1 = np.maximum((a_p[2] + nom.g) / tilt + ks[2] * sw_p[2], 0.0)
    u1_div = np.maximum(u1, 0.25 * nom.g)
    ux = a_p[0] / u1_div + ks[0] * sw_p[0]
    uy = a_p[1] / u1_div + ks[1] * sw_p[1]
    sps, cps = np.sin(ps), np.cos(ps)
    lim = math.sin(TILT_CMD_MAX)
    ph_d = np.arcsin(np.clip(ux * sps - uy * cps, -lim, lim))
    th_d = np.arcsin(np.clip((ux * cps + uy * sps) / np.cos(ph_d), -lim, lim))

    e_a = np.stack([th_d, ph_d, np.zeros_like(ps)]) - np.stack([th, ph, ps])
    de_a = -rates
    int_a = int_e[3:] + e_a * dt
    sw_a = switch(de_a + lam[3:] * e_a + kp[3:] * int_a, delta[3:])
    thd, phd, psd = meas[THD], meas[PHD], meas[PSD]
    coup = np.stack([(nom.Jy - nom.Jz) / nom.Jx * phd * psd, (nom.Jz - nom.Jx) / nom.Jy * thd * psd,
                     (nom.Jx - nom.Jy) / nom.Jz * thd * phd])
    drag_a = np.array([nom.dtheta, nom.dphi, nom.dpsi], meas.dtype)[:, None]
    acc_a = -coup + drag_a * rates + lam[3:] * de_a + 2.0 * kp[3:] * e_a
    b_a = np.array([nom.l, nom.l, nom.c], meas.dtype)[:, None]
    u2, u3, u4 = acc_a / b_a + ks[3:] * sw_a

    s12 = 0.5 * (nom.m * u1 + nom.Jz * u4)  # mixer inverse (plant.mixer_inv)
    s34 = 0.5 * (nom.m * u1 - nom.Jz * u4)
    d12, d34 = nom.Jx * u2, nom.Jy * u3
    F = np.stack([0.5 * (s12 + d12), 0.5 * (s12 - d12), 0.5 * (s34 + d34), 0.5 * (s34 - d34)])
    return F, np.concatenate([int_p, int_a])


def vector_field(s, F_cmd, p, eff, Omega, wind):
    """qbjax.core.plant.vector_field on (16, B) states."""
    xd, yd, zd = s[XD], s[YD], s[ZD]
    th, thd, ph, phd, ps, psd = s[TH], s[THD], s[PH], s[PHD], s[PS], s[PSD]
    F_lag = s[12:16]
    F = eff * F_lag
    u1 = (F[0] + F[1] + F[2] + F[3]) / p.m
    sth, cth, sph, cph = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    sps, cps = np.sin(ps), np.cos(ps)
    out = np.empty_like(s)
    out[X], out[Y], out[Z] = xd, yd, zd
    out[TH], out[PH], out[PS] = thd, phd, psd
    out[XD] = u1 * (cph * sth * cps + sph * sps) - p.dx * xd + wind[0]
    out[YD] = u1 * (cph * sth * sps - sph * cps) - p.dy * yd + wind[1]
    out[ZD] = u1 * cph * cth - p.g - p.dz * zd + wind[2]
    out[THD] = ((p.Jy - p.Jz) / p.Jx * phd * psd + p.l * (F[0] - F[1]) / p.Jx
                - p.Jr / p.Jx * phd * Omega - p.dtheta * thd)
    out[PHD] = ((p.Jz - p.Jx) / p.Jy * thd * psd + p.l * (F[2] - F[3]) / p.Jy
                + p.Jr / p.Jy * thd * Omega - p.dphi * phd)
    out[PSD] = ((p.Jx - p.Jy) / p.Jz * thd * phd + p.c * (F[0] + F[1] - F[2] - F[3]) / p.Jz
                - p.dpsi * psd)
    out[12:16] = p.omega_act * (F_cmd - F_lag)
    return out


def effectiveness(f, t):
    """qbjax.core.scenario.effectiveness for (B,) fault fields: (4, B)."""
    since = t - f.onset
    ramp = np.clip(since / np.maximum(f.ramp, 1e-9), 0.0, 1.0)
    period = np.maximum(f.period, 1e-9)
    inter = (np.mod(np.maximum(since, 0.0), period) / period) < f.duty
    level = np.where(f.shape == 1, ramp, np.where(f.shape == 2, inter, 1.0))
    return 1.0 - f.k * np.where(since >= 0.0, level, 0.0).astype(t.dtype)


def simulate(cfg: SimConfig, gains, nominal, scenarios, seed: int = 0) -> dict[str, np.ndarray]:
    """Fly a batch of scenarios (batch axis first on every leaf) with SMC; metrics per rollout.

    Args:
        cfg: the rollout settings (square, dt, substeps, noise, crash limits, dtype).
        gains: `SMCGains` (JAX or NumPy arrays).
        nominal: the controller's `Params`.
        scenarios: a `Scenario` batch as `qbjax.core.scenario.stack` builds it.
        seed: seed of the NumPy noise generator.

    Returns:
        The metrics of `qbjax.core.metrics.finalize` (rmse, max_err, win_mean, ...), batch first.
    """
    if cfg.max_delay or cfg.integrator != "rk4" or cfg.smooth:
        raise ValueError("the NumPy baseline models RK4, no delay, true switching laws")
    dt_ = np.dtype(cfg.dtype)
    f = lambda v: np.asarray(v, dt_)  # noqa: E731
    sc = _np_tree(scenarios)
    B = sc.init.shape[0]
    T = lambda v: np.moveaxis(np.asarray(v), 0, -1)  # noqa: E731
    p = type(sc.params)(**{k: f(v) for k, v in vars(sc.params).items()})
    nom = type(nominal)(**{k: dt_.type(v) for k, v in vars(_np_tree(nominal)).items()})
    g = type(gains)(**{k: f(v) for k, v in vars(_np_tree(gains)).items()})
    fault = type(sc.fault)(**{k: T(v).astype(dt_ if k != "shape" else np.int32)
                              for k, v in vars(sc.fault).items()})
    d = type(sc.disturbance)(**{k: T(f(v)) for k, v in vars(sc.disturbance).items()})
    sigma, bias = T(f(sc.noise.sigma)), T(f(sc.noise.bias))
    rng = np.random.default_rng(seed)
    ref = Reference(cfg, dt_)
    shift = window_shift(cfg, ref).astype(dt_)
    dt, dtc, h = dt_.type(cfg.dt), dt_.type(cfg.dt_control), dt_.type(cfg.dt / 6.0)

    x = np.zeros((16, B), dt_)
    x[:12] = T(f(sc.init))
    int_e = np.zeros((6, B), dt_)
    z = lambda *s: np.zeros((*s, B), dt_)  # noqa: E731
    win_n, win_sum, win_sq = z(6), z(6, 3), z(6, 3)
    n, err_sq, err_sq_xyz, err_max, effort, sat = z(), z(), z(3), z(), z(), z()
    tilt_max, rate_sq = z(), z()
    pf_n, pf_err_sq, pf_z_sq, pf_err_max = z(), z(), z(), z()
    last_above = np.full(B, -np.inf, dt_)
    crashed = np.zeros(B, bool)
    crash_time = np.full(B, np.inf, dt_)
    crash_cause = np.zeros(B, np.int32)

    for k in range(cfg.n_control):
        t = dt_.type(k) * dtc
        alive = ~crashed
        meas = x[:12] + bias
        if cfg.noise:
            meas = meas + sigma * rng.standard_normal((12, B), dtype=dt_)
        rpos, rvel, racc = ref(t)
        F_cmd, int_new = smc_control(g, nom, meas, rpos, rvel, racc, int_e, dtc)
        F_sat = np.clip(F_cmd, 0.0, p.F_max)
        eff = effectiveness(fault, t)

        pos = x[[X, Y, Z]]
        e = rpos[:, None] - pos
        e2 = np.sum(e * e, axis=0)
        en = np.sqrt(e2)
        a = alive.astype(dt_)
        wm = window_masks(t, cfg.square.duration, dt_).astype(dt_)[:, None] * a
        dd = pos[None] - shift[:, :, None]
        after = (t >= fault.onset) & alive
        af = after.astype(dt_)
        win_n += wm
        win_sum += wm[:, None] * dd
        win_sq += wm[:, None] * dd * dd
        n += a
        err_sq += a * e2
        err_sq_xyz += a * e * e
        err_max = np.where(alive, np.maximum(err_max, en), err_max)
        tilt_max = np.where(alive, np.maximum(tilt_max, np.maximum(np.abs(x[TH]), np.abs(x[PH]))),
                            tilt_max)
        rate_sq += a * (x[THD] ** 2 + x[PHD] ** 2)
        effort += a * np.sum(F_sat * F_sat, axis=0)
        sat += a * np.any((F_cmd <= 0.0) | (F_cmd >= p.F_max), axis=0).astype(dt_)
        pf_n += af
        pf_err_sq += af * e2
        pf_z_sq += af * e[2] * e[2]
        pf_err_max = np.where(after, np.maximum(pf_err_max, en), pf_err_max)
        last_above = np.where(after & (en > cfg.recovery_tol), t, last_above)

        Omega = d.gyro_mean + d.gyro_amp * np.sin(2.0 * np.pi * d.gyro_freq * t + d.gyro_phase)
        wind = d.wind_mean + d.gust_amp * np.sin(2.0 * np.pi * d.gust_freq * t + d.gust_phase)
        xn, hard, tilt = x, np.zeros(B, bool), np.zeros(B, bool)
        for _ in range(cfg.substeps):
            k1 = vector_field(xn, F_sat, p, eff, Omega, wind)
            k2 = vector_field(xn + (0.5 * dt) * k1, F_sat, p, eff, Omega, wind)
            k3 = vector_field(xn + (0.5 * dt) * k2, F_sat, p, eff, Omega, wind)
            k4 = vector_field(xn + dt * k3, F_sat, p, eff, Omega, wind)
            xn = xn + h * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            below = xn[Z] < 0.0
            hard |= below & (xn[ZD] < -cfg.touchdown_crash)
            tilt |= np.maximum(np.abs(xn[TH]), np.abs(xn[PH])) > cfg.tilt_crash  # before contact
            if below.any():
                grounded = np.where(GROUND_ZERO[:, None], 0.0, xn).astype(dt_)
                grounded[ZD] = np.maximum(xn[ZD], 0.0)
                xn = np.where(below, grounded, xn)
        with np.errstate(invalid="ignore"):
            bad = ~np.all(np.isfinite(xn), axis=0)
        cause = np.where(bad, 4, np.where(tilt, 1, np.where(hard, 2, np.where(
            en > cfg.flyaway, 3, 0))))
        crash_now = alive & (cause > 0)
        crashed |= crash_now
        crash_time = np.where(crash_now, t + dtc, crash_time)
        crash_cause = np.where(crash_now, cause, crash_cause)
        x = np.where(crashed, x, xn)
        int_e = np.where(crashed, int_e, int_new)

    wn = np.maximum(win_n, 1.0)[:, None]
    m = win_sum / wn
    nn, pfn = np.maximum(n, 1.0), np.maximum(pf_n, 1.0)
    has_fault = np.isfinite(fault.onset) & (pf_n > 0)
    recovery = np.where(last_above >= fault.onset, last_above + dtc - fault.onset, 0.0)
    out = {
        "win_mean": m + shift[:, :, None], "win_var": np.maximum(win_sq / wn - m * m, 0.0),
        "rmse": np.sqrt(err_sq / nn), "rmse_xyz": np.sqrt(err_sq_xyz / nn), "max_err": err_max,
        "max_tilt": tilt_max, "rate_rms": np.sqrt(rate_sq / nn),
        "effort": effort / nn, "sat_time": sat * dtc, "flight_time": n * dtc,
        "crashed": crashed, "crash_time": crash_time, "crash_cause": crash_cause,
        "has_fault": has_fault,
        "pf_rmse": np.where(has_fault, np.sqrt(pf_err_sq / pfn), np.nan),
        "pf_z_rmse": np.where(has_fault, np.sqrt(pf_z_sq / pfn), np.nan),
        "pf_max_err": np.where(has_fault, pf_err_max, np.nan),
        "recovery_time": np.where(has_fault & ~crashed, recovery, np.nan),
    }
    return {k: np.moveaxis(v, -1, 0) for k, v in out.items()}


def simulate_per_rollout(cfg: SimConfig, gains, nominal, scenarios,
                         seed: int = 0) -> dict[str, np.ndarray]:
    """`simulate` one rollout at a time (a Python loop over the batch)."""
    import jax

    sc = _np_tree(scenarios)
    B = sc.init.shape[0]
    outs = [simulate(cfg, gains, nominal, jax.tree.map(lambda v, i=i: v[i:i + 1], sc), seed + i)
            for i in range(B)]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def main(argv=None) -> int:
    from qbjax.core.controllers import get_controller
    from qbjax.core.params import nominal_params
    from qbjax.core.reference import Square
    from qbjax.core.scenario import make_scenario, stack

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--per-rollout", action="store_true")
    args = ap.parse_args(argv)
    cfg = SimConfig(square=Square(duration=args.duration), noise=False)
    p = nominal_params()
    scs = stack([make_scenario(p, seed=i) for i in range(args.batch)])
    g = get_controller("smc").default_gains()
    fn = simulate_per_rollout if args.per_rollout else simulate
    t0 = time.perf_counter()
    out = fn(cfg, g, p, scs)
    wall = time.perf_counter() - t0
    print(f"{args.batch * cfg.n_physics / wall / 1e6:.3f} M drone-steps/s, "
          f"rmse {float(np.mean(out['rmse'])):.6f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
