"""When a flight ends as a crash, and why (`CRASH_CAUSES`).

The rules are checked by the rollout once per control period (`cause`), with the impact
checks of each physics substep (`impact`); `record` freezes the verdict into the metric
accumulators. The crashed vehicle is then frozen where it crashed, so no NaN or runaway
reaches the metrics.
"""

from __future__ import annotations

import jax.numpy as jnp

from qbjax.core import plant

CRASH_CAUSES = ("none", "tilt", "touchdown", "flyaway", "nonfinite", "nonfinite_command")
"""Names of the ``crash_cause`` codes (the code is the index; codes are never renumbered,
new causes are appended). A crash ends the flight at the end of the control period in which
it is seen; the vehicle is frozen there and its metrics cover what it flew before.

0 ``none``: no crash.
1 ``tilt``: |pitch| or |roll| beyond `SimConfig.tilt_crash` after any physics step,
  checked before the ground contact levels the vehicle, so touching down tipped over is a
  tilt crash however slowly it lands.
2 ``touchdown``: the ground reached faster than `SimConfig.touchdown_crash` (sink rate).
3 ``flyaway``: the position error beyond `SimConfig.flyaway` (a lost vehicle).
4 ``nonfinite``: the plant state turned inf or NaN under finite rotor commands (the
  physics blew up, e.g. a sampled mass of zero).
5 ``nonfinite_command``: the controller commanded an inf or NaN rotor force while the
  measured state was finite (a division by zero or a NaN gain in the control law). The
  command of that period enters neither the effort nor the saturation time.

When several hold in one period the first of nonfinite_command, nonfinite, tilt,
touchdown, flyaway is recorded (a bad command is why the state went bad).
"""


def impact(x_new, tilt_crash: float, touchdown_crash: float):
    """(hard, tipped) of a state (16, B) just stepped, before the ground contact acts.

    Tilt is checked before the ground contact levels the vehicle: a tipped landing is a
    crash however slowly it lands.
    """
    hard = (x_new[plant.Z] < 0.0) & (x_new[plant.ZD] < -touchdown_crash)
    tipped = jnp.maximum(jnp.abs(x_new[plant.TH]), jnp.abs(x_new[plant.PH])) > tilt_crash
    return hard, tipped


def cause(cmd_ok, x_new, tipped, hard, away):
    """The `CRASH_CAUSES` code (B,) of one control period, 0 for none (first that holds of
    nonfinite_command, nonfinite, tilt, touchdown, flyaway)."""
    bad = ~jnp.all(jnp.isfinite(x_new), axis=0)
    return jnp.where(~cmd_ok, 5, jnp.where(bad, 4, jnp.where(
        tipped, 1, jnp.where(hard, 2, jnp.where(away, 3, 0)))))


def record(acc, code, t_end):
    """The accumulators `acc` (`qbjax.core.metrics.Acc`) with a crash of this period, ending
    at `t_end`, recorded for the vehicles that were still flying.

    The code is computed once, into a buffer the three updates read: left to XLA, each of
    them re-derived it (and the impact checks of every substep, from the RK4 stages).
    """
    code, _ = plant.computed_once(code, acc.crash_cause)
    crash_now = ~acc.crashed & (code > 0)
    return acc._replace(
        crashed=acc.crashed | crash_now,
        crash_time=jnp.where(crash_now, t_end, acc.crash_time),
        crash_cause=jnp.where(crash_now, code, acc.crash_cause),
    )
