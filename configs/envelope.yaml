# Survival envelope: a loss of effectiveness of 0-60 % on a random rotor, starting anywhere
# between 10 s and 70 s, under the uncertainty and noise of fault15.yaml. The summary has
# success rates (Wilson intervals) per magnitude bin, per onset bin, per magnitude x onset
# cell and per rotor, for all five controllers on the same scenarios.
name: envelope
seed: 60
rollouts: 400
controllers: [flc, smc, bsc, pftc, aftc]
sim:
  duration: 84.0
  altitude: 0.5
  drag: true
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
noise:
  preset: default
disturbance:
  gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
  gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
  gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
  gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
fault:
  rotor: random
  magnitude: {dist: uniform, low: 0.0, high: 0.6}
  onset: {dist: uniform, low: 10.0, high: 70.0}
  shape: abrupt
success:
  crash_free: true
  max_err: 0.5
groups:
  - {by: fault_k, bins: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]}
  - {by: fault_onset, bins: [10.0, 25.0, 40.0, 55.0, 70.0]}
  - {by: [fault_k, fault_onset], bins: [[0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [10.0, 25.0, 40.0, 55.0, 70.0]]}
  - {by: fault_rotor}
stats: {baseline: smc}
record: {rollouts: 20, every: 0.1}
output: results/envelope
