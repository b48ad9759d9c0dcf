# FLC with its calm-tuned (configs/gains/flc.yaml) and its flight-tuned (configs/gains_flight/flc.yaml) gains,
# paired on the same 1000 scenarios of noise.yaml (calm world).
# Written by `python studies/gains_by_world.py write`.
name: noise_flc
seed: 4
rollouts: 1000
controllers:
- {name: flc, label: flc_calm, gains: ../gains/flc.yaml}
- {name: flc, label: flc_flight, gains: ../gains_flight/flc.yaml}
sim: {duration: 84.0, altitude: 0.4, drag: true}
uncertainty:
  drag: {dist: uniform, pct: 50}
noise: {preset: default}
disturbance:
  gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
  gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
  gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
  gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
success: {crash_free: true, max_err: 0.5}
stats: {baseline: flc_calm}
record: {rollouts: 0}
output: results/gains_by_world/noise_flc
