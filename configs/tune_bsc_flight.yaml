# The calibrated-world twin of tune_bsc.yaml (qbjax tune configs/tune_bsc_flight.yaml): the
# same tuner, schedule, seeds, objective, bounds, starting gains (the hand-chosen defaults)
# and held-out checks, on flight.yaml, the calibrated variant of noise.yaml (presets/flight.yaml),
# so that the world is the only difference. Output results/tuning_flight/bsc, installed as
# gains_flight/bsc.yaml, which the calibrated studies fly (gains_dir: gains_flight).
# The calm tuning's comments follow.
# Gradient tuning of the backstepping controller's gains alpha1, alpha2 (qbjax tune
# configs/tune_bsc.yaml) against the Chapter 4 noise study: random drag, gyroscopic
# disturbance and noise on every sensor channel. Each step flies a fresh batch of 4 of the
# study's scenarios over the full 84 s square; validation (every 5 steps) and the held-out
# test (the study's own 200 rollouts, never seen by the tuner) fly the same law.
# Four flights a step, not more: for the same number of flights, four times the steps
# (FLC, 240 flights: validated loss 0.0082 -> 0.0029 with batches of 4; batches of 16 needed
# 480 flights to reach 0.0035).
study: flight.yaml
tune:
  controller: bsc
  steps: 120
  batch: 4
  seed: 104
  lr: 0.1
  warmup: 2
  smooth: [[0.0, 0.0]]           # the law has no switching: nothing to smooth
  objective: {effort_weight: 0.02, envelope: 0.3, envelope_scale: 0.05, envelope_weight: 1.0,
              crash_weight: 1.0, aggregate: mean}
  bounds: {ratio: 10}
  validation: {rollouts: 32, every: 5, seed: 204}
  test: {rollouts: 200}
  baseline: {method: cmaes, batch: 1, sigma0: 0.5, seed: 304}   # pycma defaults, 480 flights
  output: results/tuning_flight/bsc
  gains: gains_flight/bsc.yaml
