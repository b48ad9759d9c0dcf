# The thesis' Chapter 5 scenario (configs/fault15.yaml: 15 % loss of rotor 4 at 20 s, under
# parameter uncertainty, sensor noise and a random gyroscopic disturbance), flown by the
# SMC and by a controller that lives outside qbjax, examples/mylab's LQR:
#   PYTHONPATH=examples/mylab qbjax sweep examples/lqr_vs_smc.yaml
name: lqr_vs_smc
seed: 2011
rollouts: 20
controllers:
  - smc
  - {name: "mylab.lqr:CONTROLLER"}      # module:attribute; label: mylab_lqr (its name)
sim: {duration: 84.0, altitude: 0.5, drag: true}
uncertainty:
  m: {dist: uniform, pct: 10}
  Jx: {dist: uniform, pct: 10}
  Jy: {dist: uniform, pct: 10}
  Jz: {dist: uniform, pct: 10}
  l: {dist: uniform, pct: 5}
  omega_act: {dist: uniform, pct: 20}
  c: {dist: identified}
  Jr: {dist: uniform, pct: 50}
  drag: {dist: uniform, pct: 50}
noise: {preset: default}
disturbance:
  gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
  gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
  gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
  gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
fault: {rotor: 4, magnitude: 0.15, onset: 20.0, shape: abrupt}
success: {crash_free: true, max_err: 0.5}
stats: {baseline: smc}
output: results/lqr_vs_smc
