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
import numpy as np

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
        P: (8, 8) its covariance.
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
    P0 = jnp.diag(jnp.concatenate([jnp.asarray(prm.sigma_v, dtype) ** 2,
                                   jnp.full(4, 0.05**2, dtype)]))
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
    Pm = [[P[i, j] for j in range(n)] for i in range(n)]
    Gm = [[G[i, j] for j in range(n - N_V)] for i in range(N_V)]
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
    P_new = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            P_new[i][j] = P_new[j][i] = P_pred[i][j] - sum(K[i][c] * P_pred[j][c]
                                                            for c in range(N_V))
    return (jnp.stack(x_new).astype(x.dtype),
            jnp.stack([jnp.stack(row) for row in P_new]).astype(P.dtype))


def _kalman_step_fwd(*args):
    return _kalman_step(*args), args


def _kalman_step_bwd(args, cotangents):
    return jax.vjp(_kalman_matrix, *args)[1](cotangents)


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
    y = jnp.stack([meas[i] for i in VEL_IDX])

    # Rotor lag over the period for the held command (closed form, eq. 3-7).
    wdt = p.omega_act * dt
    decay = jnp.exp(-wdt)
    F_bar = st.F_prev + (st.F_lag - st.F_prev) * (1.0 - decay) / wdt
    F_lag = st.F_prev + (st.F_lag - st.F_prev) * decay

    # Model terms at the middle of the period; G = dt H (H = M diag(F_bar), module docstring).
    mid = 0.5 * (st.meas_prev + meas)
    G = dt * input_matrix(p, mid) * F_bar[None, :]
    b = dt * known_accel(p, mid)
    q = jnp.concatenate([(prm.q_acc * dt) ** 2 * jnp.ones(N_V, dtype),
                         prm.q_eta**2 * dt * jnp.ones(N_V, dtype)]).astype(dtype)
    r = (prm.sigma_v**2).astype(dtype)
    x_new, P_new = _kalman_step(st.xhat, st.P, G, b, y, q, r)

    # On the ground (or before the first measurement) the free-flight model does not hold:
    # keep eta, restart the velocity estimate from the measurement. (Selects on constant
    # masks, not `.at[].set`: under the rollout's vmap those became batch-first
    # dynamic-update-slices, transposing the whole covariance every period.)
    live = st.started & (meas[4] > prm.z_gate) & (st.meas_prev[4] > prm.z_gate)
    vel = np.arange(8) < N_V
    P_hold = jnp.where(np.eye(8, dtype=bool) & vel, jnp.concatenate([r, jnp.zeros(4, dtype)]),
                       jnp.where(vel[:, None] | vel[None, :], jnp.zeros((), dtype), st.P))
    x_hold = jnp.concatenate([y, st.xhat[N_V:]])
    xhat = jnp.where(live, x_new, x_hold)
    P = jnp.where(live, P_new, P_hold)

    # Detection: threshold with persistence, latched per rotor, on the loss relative to the
    # healthiest rotor (a mass or thrust-constant error scales all four alike).
    k_hat = relative_loss(xhat[N_V:])
    over = live & (k_hat > prm.threshold)
    count = jnp.where(over, st.count + 1, 0)
    # A flag clears again once the estimate falls under half the threshold (hysteresis): an
    # intermittent fault that has gone, or a healthy rotor that the transient of another
    # rotor's abrupt loss dragged over the threshold.
    flags = (st.flags & ~(live & (k_hat < 0.5 * prm.threshold))) | (count >= prm.persist)
    first = jnp.any(flags) & ~jnp.isfinite(st.det_time)
    worst = jnp.argmax(jnp.where(flags, k_hat, -jnp.inf))
    return st._replace(
        xhat=xhat, P=P, F_lag=F_lag, meas_prev=meas, started=jnp.asarray(True),
        count=count, flags=flags,
        det_time=jnp.where(first, jnp.asarray(t, dtype), st.det_time),
        det_rotor=jnp.where(first, (worst + 1).astype(jnp.int32), st.det_rotor),
        k_at_det=jnp.where(first, k_hat[worst], st.k_at_det),
        t=jnp.asarray(t, dtype),
    )


def record_command(nominal: Params, st: FDDState, F_cmd: jnp.ndarray) -> FDDState:
    """Remember the command sent this period, saturated as the rotors will saturate it."""
    return st._replace(F_prev=jnp.clip(F_cmd, 0.0, nominal.F_max).astype(st.F_prev.dtype))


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
    return jnp.where(st.flags, jnp.clip(loss_estimate(st), 0.0, 1.0), 0.0)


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
