# The calibrated-world twin of tune_smc.yaml (qbjax tune configs/tune_smc_flight.yaml): the
# same tuner, schedule, seeds, objective, bounds, starting gains (the hand-chosen defaults)
# and held-out checks, on flight.yaml, the calibrated variant of noise.yaml (presets/flight.yaml),
# so that the world is the only difference. Output results/tuning_flight/smc, installed as
# gains_flight/smc.yaml, which the calibrated studies fly (gains_dir: gains_flight).
# The calm tuning's comments follow.
# Gradient tuning of the SMC's gains (qbjax tune configs/tune_smc.yaml) against the Chapter 4
# noise study: random drag, gyroscopic disturbance and noise on every sensor channel. Each
# step flies a fresh batch of 4 of the study's scenarios (training seed) over the full 84 s
# square; the first half of the steps replaces the boundary layers sat(s / delta) by
# tanh(s / delta), the second half differentiates the true law. Validation (every 5 steps)
# and the held-out test fly the true laws. The test set is the study's own 200 rollouts,
# which the tuner never sees.
# Four flights a step, not more: for the same number of flights, four times the steps
# (FLC, 240 flights: validated loss 0.0082 -> 0.0029 with batches of 4; batches of 16 needed
# 480 flights to reach 0.0035).
study: flight.yaml
tune:
  controller: smc
  steps: 120
  batch: 4
  seed: 104
  lr: 0.1
  warmup: 2
  smooth: [[0.0, 1.0], [0.5, 0.0]]   # tanh(s / delta) first, then the true sat(s / delta)
  objective: {effort_weight: 0.02, envelope: 0.3, envelope_scale: 0.05, envelope_weight: 1.0,
              crash_weight: 1.0, aggregate: mean}
  bounds: {ratio: 10}
  validation: {rollouts: 32, every: 5, seed: 204}
  test: {rollouts: 200}
  baseline: {method: cmaes, batch: 1, sigma0: 0.5, seed: 304}   # pycma defaults, 480 flights
  output: results/tuning_flight/smc
  gains: gains_flight/smc.yaml
