"""Fault detection and diagnosis: a Kalman estimator of each rotor's effectiveness.

What a real Qball-X4 has is its measured (noisy) state and the forces it commanded; what it
needs is eta_i = 1 - k_i, the fraction of rotor i's force that still arrives. The
estimator stacks four measured velocities with the four effectivenesses,

    X = [zd, thetad, phid, psid, eta1, eta2, eta3, eta4],

and runs a linear Kalman filter on the model of eq. 4-13 over one control period dt:

    v+ = v + dt (b(meas) + H eta),    eta+ = eta + w_eta (random walk),
    H  = M(attitude) diag(F_bar),
    M  = [[cos(phi)cos(theta)/m] * 4, l/Jx [1, -1, 0, 0], l/Jy [0, 0, 1, -1], c/Jz [1, 1, -1, -1]],

where b holds gravity, drag and the inertia coupling (from the measured rates) and F_bar is
the mean force each rotor delivers over the period *before* any loss. The plant's rotors lag
their commands (eq. 3-7, 15 rad/s); the estimator keeps its own copy of that lag, driven by
the commands actually sent (saturated to the nominal thrust limits) and stepped in closed
form for a held command:

    F(t_k + tau) = F_cmd + (F_k - F_cmd) exp(-omega tau),
    F_bar        = F_cmd + (F_k - F_cmd) (1 - exp(-omega dt)) / (omega dt).

The velocities are measured, so no numerical differentiation is needed: the innovation of
each step carries the unexplained acceleration, and the random walk of eta decides how
fast the estimate may move. M is invertible (it is Gamma of eq. 5-7 up to row scales), so
the four channels separate the four rotors: a loss of rotor 4 lowers the vertical
acceleration and raises the roll and yaw accelerations; no other single-rotor loss has
that signature.

Detection: rotor i is flagged when its estimated loss relative to the most effective rotor,
1 - eta_i / max_j eta_j, stays above `threshold` for `persist` consecutive control periods,
and cleared when it falls under half the threshold (relative, because a mass or
thrust-constant error of the model scales all four estimates alike and is no rotor fault:
the vertical loop's integral absorbs it). The first flag is the detection (latched), the
rotor with the largest estimated loss among those flagged then is the isolated one. The
estimator is frozen while the vehicle is on or near the ground (`z_gate`), where the
ground reaction makes the free-flight model wrong.

All functions are pure and jit/vmap-safe; the state is a NamedTuple that travels in the
controller state.

References:
    Zhang, Y. M., Jiang, J., "Active fault-tolerant control system against partial actuator
    failures", IEE Proc. Control Theory Appl. 149(1), 2002 (thesis ref. [43]: Kalman
    estimation of actuator effectiveness).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qbjax.core.controllers.base import gyro_coupling
from qbjax.core.params import Params
from qbjax.core.scenario import DEFAULT_SENSOR_SIGMA

VEL_IDX = (5, 7, 9, 11)  # zd, thetad, phid, psid in the 12-state measurement
N_V = 4  # measured velocity channels


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FDDParams:
    """Tuning of the effectiveness estimator and its detection rule.

    Attributes:
        sigma_v: (4,) standard deviation the filter assumes for the measured zd, thetad,
            phid, psid [m/s, rad/s]; default: those of `DEFAULT_SENSOR_SIGMA`.
        q_acc: (4,) standard deviation of unmodelled acceleration per channel
            [m/s^2, rad/s^2] (drag and inertia errors, the unknown gyroscopic term).
        q_eta: standard deviation of the random walk of each effectiveness per second
            [1/sqrt(s)]: how fast the estimate may follow a change.
        threshold: estimated loss relative to the most effective rotor,
            1 - eta_i / max_j eta_j, above which rotor i is suspect (cleared under half).
        persist: control periods the loss must stay above `threshold` to flag the rotor.
        z_gate: the estimator runs only above this measured altitude [m].
    """

    sigma_v: jax.Array
    q_acc: jax.Array
    q_eta: jax.Array
    threshold: jax.Array
    persist: jax.Array
    z_gate: jax.Array


def default_params() -> FDDParams:
    s = DEFAULT_SENSOR_SIGMA
    return FDDParams(
        sigma_v=jnp.array([s[5], s[7], s[9], s[11]]),
        q_acc=jnp.array([0.05, 0.2, 0.2, 0.1]),
        q_eta=jnp.asarray(0.05),
        threshold=jnp.asarray(0.07),
        persist=jnp.asarray(10, jnp.int32),
        z_gate=jnp.asarray(0.15),
    )


class FDDState(NamedTuple):
    """Estimator and detector state (one vehicle).

    Attributes:
        xhat: (8,) estimate [zd, thetad, phid, psid, eta1..eta4].
        P: its covariance: an (8, 8) array, or its upper triangle as a tuple of 36 scalars
            (row by row, `UPPER`), the form `init` gives and `update` keeps (`covariance`
            gives the matrix). As one array, the rollout assembled it from its entries
            each period in one slow kernel; as entries each is one vector of the batch.
        F_lag: (4,) the estimator's copy of the rotor lag states [N].
        F_prev: (4,) the saturated command sent in the last control period [N].
        meas_prev: (12,) the last measurement (for the model's known part and tilt).
        started: whether a measurement has been seen yet.
        count: (4,) consecutive periods each rotor's loss has exceeded the threshold.
        flags: (4,) rotors currently flagged faulty.
        det_time: time of the first flag [s]; +inf until then (latched).
        det_rotor: isolated rotor, 1-based; 0 until a detection.
        k_at_det: estimated loss of the isolated rotor at detection.
        t: time of the last update [s].
    """

    xhat: jnp.ndarray
    P: jnp.ndarray
    F_lag: jnp.ndarray
    F_prev: jnp.ndarray
    meas_prev: jnp.ndarray
    started: jnp.ndarray
    count: jnp.ndarray
    flags: jnp.ndarray
    det_time: jnp.ndarray
    det_rotor: jnp.ndarray
    k_at_det: jnp.ndarray
    t: jnp.ndarray


def init(prm: FDDParams, nominal: Params, dtype=jnp.float32) -> FDDState:
    """Healthy prior (eta = 1) on a vehicle at rest on the ground with its rotors off."""
    var0 = [jnp.asarray(prm.sigma_v[i], dtype) ** 2 for i in range(N_V)]
    var0 += [jnp.asarray(0.05**2, dtype)] * 4
    P0 = tuple(var0[i] if i == j else jnp.zeros((), dtype) for i, j in UPPER)
    return FDDState(
        xhat=jnp.concatenate([jnp.zeros(4, dtype), jnp.ones(4, dtype)]),
        P=P0,
        F_lag=jnp.zeros(4, dtype),
        F_prev=jnp.zeros(4, dtype),
        meas_prev=jnp.zeros(12, dtype),
        started=jnp.asarray(False),
        count=jnp.zeros(4, jnp.int32),
        flags=jnp.zeros(4, bool),
        det_time=jnp.asarray(jnp.inf, dtype),
        det_rotor=jnp.asarray(0, jnp.int32),
        k_at_det=jnp.asarray(jnp.nan, dtype),
        t=jnp.asarray(0.0, dtype),
    )


UPPER = tuple((i, j) for i in range(2 * N_V) for j in range(i, 2 * N_V))
"""(row, column) of the 36 entries of the covariance's upper triangle, row by row."""


def _entries(P) -> list[list]:
    """The covariance (either form of `FDDState.P`) as 8 rows of 8 scalars."""
    if isinstance(P, (tuple, list)):
        rows = [[None] * (2 * N_V) for _ in range(2 * N_V)]
        for (i, j), v in zip(UPPER, P, strict=True):
            rows[i][j] = rows[j][i] = v
        return rows
    return [[P[i, j] for j in range(2 * N_V)] for i in range(2 * N_V)]


def covariance(st: FDDState) -> jnp.ndarray:
    """The estimate's covariance (8, 8), whichever form the state holds (`FDDState.P`)."""
    return jnp.stack([jnp.stack(row) for row in _entries(st.P)])


def input_matrix(nominal: Params, meas: jnp.ndarray) -> jnp.ndarray:
    """M (4, 4): accelerations of zd, thetad, phid, psid per newton of each rotor."""
    p = nominal
    tilt = jnp.cos(meas[8]) * jnp.cos(meas[6])
    one = jnp.ones((), meas.dtype)
    rows = [
        jnp.stack([one, one, one, one]) * tilt / p.m,
        jnp.stack([one, -one, 0 * one, 0 * one]) * p.l / p.Jx,
        jnp.stack([0 * one, 0 * one, one, -one]) * p.l / p.Jy,
        jnp.stack([one, one, -one, -one]) * p.c / p.Jz,
    ]
    return jnp.stack(rows)


def known_accel(nominal: Params, meas: jnp.ndarray) -> jnp.ndarray:
    """The force-free part b (4,) of the accelerations of zd, thetad, phid, psid (eq. 4-13)."""
    p = nominal
    v = meas[jnp.array(VEL_IDX)]
    drag = jnp.stack([p.dz, p.dtheta, p.dphi, p.dpsi])
    grav = jnp.stack([-p.g, 0.0 * p.g, 0.0 * p.g, 0.0 * p.g]).astype(meas.dtype)
    coup = jnp.concatenate([jnp.zeros(1, meas.dtype), gyro_coupling(p, meas)])
    return grav + coup - drag * v


def _kalman_matrix(x, P, G, b, y, q, r):
    """One predict-correct step of the filter, with matrices (module docstring).

    ``v+ = v + b + G eta``, ``A = [[I, G], [0, I]]``, ``P+ = A P A' + diag(q)``; then with
    the measured velocities (``C = [I, 0]``) ``S = C P C' + diag(r)``, ``K = P C' S^-1``,
    ``x = x + K (y - v)``, ``P = P - K C P``.
    """
    n = x.shape[0] - N_V
    A = jnp.block([[jnp.eye(N_V, dtype=x.dtype), G],
                   [jnp.zeros((n, N_V), x.dtype), jnp.eye(n, dtype=x.dtype)]])
    x_pred = jnp.concatenate([x[:N_V] + b + G @ x[N_V:], x[N_V:]])
    P_pred = A @ P @ A.T + jnp.diag(q)
    S = P_pred[:N_V, :N_V] + jnp.diag(r)
    PCt = P_pred[:, :N_V]
    K = jnp.linalg.solve(S, PCt.T).T  # P C' S^-1 (S symmetric)
    x_new = x_pred + K @ (y - x_pred[:N_V])
    P_new = P_pred - K @ PCt.T
    return x_new, 0.5 * (P_new + P_new.T)


def _cholesky_solve4(S, rhs):
    """x with S x = b for each b in `rhs`; S 4x4 SPD, all as nested lists of scalars."""
    L = [[None] * 4 for _ in range(4)]
    for j in range(4):
        d = S[j][j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, jnp.finfo(jnp.result_type(d)).tiny))
        for i in range(j + 1, 4):
            L[i][j] = (S[i][j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]

    def solve(b):
        z = []
        for i in range(4):
            z.append((b[i] - sum(L[i][k] * z[k] for k in range(i))) / L[i][i])
        x = [None] * 4
        for i in reversed(range(4)):
            x[i] = (z[i] - sum(L[k][i] * x[k] for k in range(i + 1, 4))) / L[i][i]
        return x

    return [solve(b) for b in rhs]


@jax.custom_vjp
def _kalman_step(x, P, G, b, y, q, r):
    """`_kalman_matrix` written out entry by entry: the same numbers to rounding.

    x (8,) is an array; P the 36 entries of the covariance's upper triangle (`UPPER`), G
    (4 rows of 4), b, y (4), q (8) and r (4) lists of scalars (`update` builds them entry
    by entry: stacked into small vectors, each became a batch-first array under the
    rollout's vmap, read back transposed). Returns x (8,) and the 36 entries of P.

    Under the rollout's vmap the matrix form's 8x8 products and `jnp.linalg.solve` become
    batch transposes, batched dots and one LAPACK LU call per vehicle, which on the CPU
    cost several times the arithmetic. Here the covariance is 36 distinct scalars and the
    4x4 innovation covariance is solved by an unrolled Cholesky factorisation: elementwise
    work that XLA fuses across the batch (3-4x faster at 1,000 vehicles). The reverse pass
    of that unrolled code is the slower one (about 3x at 4 vehicles), so the gradient is
    that of the matrix form (`jax.custom_vjp`: the backward pass re-runs `_kalman_matrix`
    from the saved inputs). Forward-mode derivatives are not defined.
    """
    n = x.shape[0]
    X = [x[i] for i in range(n)]
    Pm = _entries(tuple(P))
    Gm = G
    eta = X[N_V:]
    x_pred = [X[i] + b[i] + sum(Gm[i][k] * eta[k] for k in range(n - N_V))
              for i in range(N_V)] + eta
    AP = [[Pm[i][j] + sum(Gm[i][k] * Pm[N_V + k][j] for k in range(n - N_V))
           for j in range(n)] for i in range(N_V)] + Pm[N_V:]
    P_pred = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):  # symmetric: the upper triangle, mirrored
            v = AP[i][j]
            if j < N_V:
                v = v + sum(AP[i][N_V + k] * Gm[j][k] for k in range(n - N_V))
            if i == j:
                v = v + q[i]
            P_pred[i][j] = P_pred[j][i] = v
    S = [[P_pred[i][j] + (r[i] if i == j else 0.0) for j in range(N_V)] for i in range(N_V)]
    K = _cholesky_solve4(S, [row[:N_V] for row in P_pred])  # row i of K: S^-1 P[i, :4]'
    innov = [y[i] - x_pred[i] for i in range(N_V)]
    x_new = [x_pred[i] + sum(K[i][c] * innov[c] for c in range(N_V)) for i in range(n)]
    P_new = [(P_pred[i][j] - sum(K[i][c] * P_pred[j][c] for c in range(N_V))).astype(x.dtype)
             for i, j in UPPER]
    return jnp.stack(x_new).astype(x.dtype), P_new


def _kalman_step_fwd(*args):
    return _kalman_step(*args), args


def _kalman_step_bwd(args, cotangents):
    def matrix(x, P, G, b, y, q, r):
        x_new, P_new = _kalman_matrix(
            x, jnp.stack([jnp.stack(row) for row in _entries(P)]),
            jnp.stack([jnp.stack(g) for g in G]), jnp.stack(b), jnp.stack(y), jnp.stack(q),
            jnp.stack(r))
        return x_new, [P_new[i, j] for i, j in UPPER]

    return jax.vjp(matrix, *args)[1](cotangents)


_kalman_step.defvjp(_kalman_step_fwd, _kalman_step_bwd)


def update(prm: FDDParams, nominal: Params, st: FDDState, meas: jnp.ndarray, t, dt) -> FDDState:
    """One control period: predict with the last command, correct with the new measurement.

    Args:
        prm: estimator tuning.
        nominal: the controller's model parameters.
        st: state after the previous period (its `F_prev` is the command held since then).
        meas: (12,) measurement at time `t`.
        t: current time [s].
        dt: control period [s].

    Returns:
        The updated state; call `record_command` once the new command is known.
    """
    dtype = st.xhat.dtype
    p = nominal
    dt = jnp.asarray(dt, dtype)
    # Written on scalars, entry by entry, as the SMC law is (`smc_inputs`): vmapped over the
    # batch each is then one vector of the batch, where (4,) vectors became batch-first
    # arrays read back through transposes. The arithmetic is that of `input_matrix`,
    # `known_accel` and `relative_loss`, entry by entry.
    y = [meas[i] for i in VEL_IDX]

    # Rotor lag over the period for the held command (closed form, eq. 3-7).
    wdt = p.omega_act * dt
    decay = jnp.exp(-wdt)
    F_prev = [st.F_prev[i] for i in range(4)]
    F_lag0 = [st.F_lag[i] for i in range(4)]
    F_bar = [F_prev[i] + (F_lag0[i] - F_prev[i]) * (1.0 - decay) / wdt for i in range(4)]
    F_lag = [F_prev[i] + (F_lag0[i] - F_prev[i]) * decay for i in range(4)]

    # Model terms at the middle of the period; G = dt H (H = M diag(F_bar), module docstring).
    mid = {i: 0.5 * (st.meas_prev[i] + meas[i]) for i in (5, 6, 7, 8, 9, 11)}
    tilt = jnp.cos(mid[8]) * jnp.cos(mid[6])
    ax, ay, az = p.l / p.Jx, p.l / p.Jy, p.c / p.Jz
    zero = jnp.zeros((), dtype)
    M = [[tilt / p.m] * 4, [ax, -ax, zero, zero], [zero, zero, ay, -ay], [az, az, -az, -az]]
    G = [[dt * M[i][k] * F_bar[k] for k in range(4)] for i in range(N_V)]
    coup = _gyro_coupling(p, mid[7], mid[9], mid[11])
    known = [-p.g - p.dz * mid[5]] + [coup[i] - d * mid[j] for i, (d, j) in
                                      enumerate(((p.dtheta, 7), (p.dphi, 9), (p.dpsi, 11)))]
    b = [dt * v for v in known]
    q = [(prm.q_acc[i] * dt) ** 2 for i in range(N_V)] + [prm.q_eta**2 * dt] * N_V
    q = [jnp.asarray(v, dtype) for v in q]
    r = [jnp.asarray(prm.sigma_v[i] ** 2, dtype) for i in range(N_V)]
    Pm = _entries(st.P)
    x_new, P_new = _kalman_step(st.xhat, [Pm[i][j] for i, j in UPPER], G, b, y, q, r)

    # On the ground (or before the first measurement) the free-flight model does not hold:
    # keep eta, restart the velocity estimate from the measurement (entry by entry: under
    # the rollout's vmap `.at[].set` on the matrix became batch-first dynamic-update-slices).
    live = st.started & (meas[4] > prm.z_gate) & (st.meas_prev[4] > prm.z_gate)
    zero = jnp.zeros((), dtype)
    P_hold = [Pm[i][j] if i >= N_V else r[i] if i == j else zero for i, j in UPPER]
    P = tuple(jnp.where(live, new, hold) for new, hold in zip(P_new, P_hold, strict=True))
    if not isinstance(st.P, (tuple, list)):  # the state's form (`FDDState.P`)
        P = jnp.stack([jnp.stack(row) for row in _entries(P)])
    x_hold = y + [st.xhat[i] for i in range(N_V, 2 * N_V)]
    xhat = [jnp.where(live, x_new[i], x_hold[i]) for i in range(2 * N_V)]

    # Detection: threshold with persistence, latched per rotor, on the loss relative to the
    # healthiest rotor (a mass or thrust-constant error scales all four alike).
    k_hat = _relative_loss(xhat[N_V:])
    count, flags = [], []
    for i in range(4):
        over = live & (k_hat[i] > prm.threshold)
        count.append(jnp.where(over, st.count[i] + 1, 0))
        # A flag clears again once the estimate falls under half the threshold
        # (hysteresis): an intermittent fault that has gone, or a healthy rotor that the
        # transient of another rotor's abrupt loss dragged over the threshold.
        flags.append((st.flags[i] & ~(live & (k_hat[i] < 0.5 * prm.threshold)))
                     | (count[i] >= prm.persist))
    first = (flags[0] | flags[1] | flags[2] | flags[3]) & ~jnp.isfinite(st.det_time)
    # The first of the flagged rotors with the largest estimated loss (`jnp.argmax`).
    cand = [jnp.where(flags[i], k_hat[i], -jnp.inf) for i in range(4)]
    worst, k_worst = jnp.asarray(0, jnp.int32), cand[0]
    for i in range(1, 4):
        better = (cand[i] > k_worst) | (jnp.isnan(cand[i]) & ~jnp.isnan(k_worst))
        worst = jnp.where(better, i, worst)
        k_worst = jnp.where(better, cand[i], k_worst)
    k_at_worst = k_hat[0]
    for i in range(1, 4):
        k_at_worst = jnp.where(worst == i, k_hat[i], k_at_worst)
    return st._replace(
        xhat=jnp.stack(xhat), P=P, F_lag=jnp.stack(F_lag), meas_prev=meas,
        started=jnp.asarray(True), count=jnp.stack(count).astype(st.count.dtype),
        flags=jnp.stack(flags),
        det_time=jnp.where(first, jnp.asarray(t, dtype), st.det_time),
        det_rotor=jnp.where(first, (worst + 1).astype(jnp.int32), st.det_rotor),
        k_at_det=jnp.where(first, k_at_worst, st.k_at_det),
        t=jnp.asarray(t, dtype),
    )


def _gyro_coupling(p: Params, thd, phd, psd):
    """`qbjax.core.controllers.base.gyro_coupling` on scalar rates (3 scalars)."""
    return [(p.Jy - p.Jz) / p.Jx * phd * psd, (p.Jz - p.Jx) / p.Jy * thd * psd,
            (p.Jx - p.Jy) / p.Jz * thd * phd]


def _relative_loss(eta):
    """`relative_loss` on a list of four scalars."""
    top = jnp.maximum(jnp.maximum(jnp.maximum(jnp.maximum(eta[0], eta[1]), eta[2]), eta[3]),
                      0.1)
    return [1.0 - e / top for e in eta]


def record_command(nominal: Params, st: FDDState, F_cmd: jnp.ndarray) -> FDDState:
    """Remember the command sent this period, saturated as the rotors will saturate it."""
    return st._replace(F_prev=jnp.stack([jnp.clip(F_cmd[i], 0.0, nominal.F_max) for i in
                                         range(4)]).astype(st.F_prev.dtype))


def relative_loss(eta: jnp.ndarray) -> jnp.ndarray:
    """(4,) loss of each rotor relative to the most effective one, 1 - eta_i / max(eta)."""
    return 1.0 - eta / jnp.maximum(jnp.max(eta), 0.1)


def loss_estimate(st: FDDState) -> jnp.ndarray:
    """(4,) current estimated loss of effectiveness, relative to the healthiest rotor."""
    return relative_loss(st.xhat[N_V:])


def detected(st: FDDState) -> jnp.ndarray:
    """Whether a fault has been detected (latched at the first flag)."""
    return jnp.isfinite(st.det_time)


def known_loss(st: FDDState) -> jnp.ndarray:
    """(4,) the loss the controller should compensate: estimated on flagged rotors, else 0."""
    k = _relative_loss([st.xhat[N_V + i] for i in range(4)])  # entry by entry (`update`)
    return jnp.stack([jnp.where(st.flags[i], jnp.clip(k[i], 0.0, 1.0), 0.0)
                      for i in range(4)])


def diagnostics(st: FDDState) -> dict[str, jnp.ndarray]:
    """Per-rollout FDD record: detection time, isolated rotor, estimated losses.

    ``fdd_delay`` and ``fdd_false_alarm`` need the true onset, which the estimator never
    sees; the rollout computes them from these values and the scenario's fault
    (`detection_report`, through `qbjax.core.metrics.fdd_verdict`).
    """
    k_hat = loss_estimate(st)
    rotor = st.det_rotor
    k_iso = jnp.where(rotor > 0, k_hat[jnp.maximum(rotor - 1, 0)], jnp.nan)
    out = {
        "fdd_detected": jnp.isfinite(st.det_time),
        "fdd_time": st.det_time,
        "fdd_rotor": rotor,
        "fdd_k_at_det": st.k_at_det,
        "fdd_k": k_iso,
        "fdd_n_flagged": jnp.sum(st.flags.astype(jnp.int32)),
    }
    for i in range(4):
        out[f"fdd_k{i + 1}"] = k_hat[i]
        out[f"fdd_eta{i + 1}"] = st.xhat[N_V + i]
    return out


def detection_report(diag: dict[str, jnp.ndarray], fault) -> dict[str, jnp.ndarray]:
    """Delay and false alarm from FDD diagnostics and the true fault (batched or not).

    Args:
        diag: the ``fdd_*`` entries of a rollout's ``out["ctrl"]``.
        fault: the scenarios' `qbjax.core.scenario.Fault` (same batch shape).

    Returns:
        ``delay`` (detection - onset, NaN without a detection after onset),
        ``false_alarm`` (a detection before the onset; any detection without a fault),
        ``correct`` (detected after onset, on a rotor that has a loss).
    """
    t_det = diag["fdd_time"]
    onset = fault.onset
    detected = jnp.isfinite(t_det)
    false_alarm = detected & (t_det < onset)
    after = detected & (t_det >= onset)
    rotor = diag["fdd_rotor"]
    k_true = jnp.take_along_axis(
        jnp.atleast_2d(fault.k), jnp.atleast_1d(jnp.maximum(rotor - 1, 0))[..., None], axis=-1
    )[..., 0].reshape(jnp.shape(rotor))
    return {
        "delay": jnp.where(after, t_det - onset, jnp.nan),
        "false_alarm": false_alarm,
        "correct": after & (k_true > 0),
    }
