# The calibrated-world twin of tune_pftc.yaml (qbjax tune configs/tune_pftc_flight.yaml): the
# same tuner, schedule, seeds, objective, bounds, starting gains (the hand-chosen defaults)
# and held-out checks, on fault15_flight.yaml, the calibrated variant of fault15.yaml (presets/flight.yaml),
# so that the world is the only difference. Output results/tuning_flight/pftc, installed as
# gains_flight/pftc.yaml, which the calibrated studies fly (gains_dir: gains_flight).
# The calm tuning's comments follow.
# Gradient tuning of the passive fault-tolerant SMC's gains (qbjax tune
# configs/tune_pftc.yaml) against the Chapter 5 fault study: 15 % loss of rotor 4 at 20 s
# under parameter uncertainty, sensor noise and a random gyroscopic disturbance. Each step
# flies a fresh batch of 4 of the study's scenarios over the full 84 s square; the first
# half of the steps replaces clip(s, -delta, delta) by its tanh surrogate, the second half
# differentiates the true law. Validation (64 scenarios every 5 steps: rare crash modes need
# a larger set) and the held-out test (the study's own 200 rollouts, never seen by the
# tuner) fly the true laws.
# Four flights a step, not more: for the same number of flights, four times the steps
# (FLC, 240 flights: validated loss 0.0082 -> 0.0029 with batches of 4; batches of 16 needed
# 480 flights to reach 0.0035).
study: fault15_flight.yaml
tune:
  controller: pftc
  steps: 120
  batch: 4
  seed: 2012
  # A stability margin: training and validation draw the actuator bandwidth within +-25 %
  # of nominal (the study: +-20 %), so that the tuner flies plants beyond the slowest the
  # test flies. Tuned on the study's own +-20 %, the gains sat on the slow rotors' stability
  # edge and crashed by tilt in 0.9 % (PFTC) and 1.9 % (AFTC) of the study's first 1000
  # flights (results/tuning/README.md).
  uncertainty: {omega_act: {dist: uniform, pct: 25}}
  lr: 0.1
  warmup: 2
  smooth: [[0.0, 1.0], [0.5, 0.0]]   # tanh(s / delta) first, then the true sat(s / delta)
  objective: {effort_weight: 0.02, envelope: 0.3, envelope_scale: 0.05, envelope_weight: 1.0,
              crash_weight: 1.0, aggregate: mean,
              rate_weight: 0.02}   # the ringing of an attitude loop near its edge: 0.02 m
                                   # per rad/s of RMS pitch and roll rate
  # Pitch and roll loops may slow down but not speed up: tuned without that limit, their
  # lam, kp, kps grew 1.2-1.5x and 1-1.5 % of held-out flights crashed by tilt, every one
  # with the study's slowest rotors (omega 12.1-12.3 of 15 rad/s), which the training
  # batches rarely fly and whose crash carries no gradient. delta may likewise not shrink.
  bounds:
    ratio: 10
    fields:
      lam: {lo: [0.2, 0.2, 0.4, 0.8, 0.8, 0.4], hi: [20, 20, 40, 8.008, 8.008, 40]}
      kp: {lo: [0.1, 0.1, 0.4, 2, 2, 0.2], hi: [10, 10, 40, 20.02, 20.02, 20]}
      kps: {lo: [0.030581, 0.030581, 0.4, 5, 5, 10], hi: [3.0581, 3.0581, 40, 50.05, 50.05, 1000]}
      delta: {lo: [0.0333333, 0.0333333, 0.0275906, 1.04519, 1.04519, 0.0392339],
              hi: [3.33333, 3.33333, 2.75906, 10.4624, 10.4624, 3.92339]}
  validation: {rollouts: 64, every: 5, seed: 2013}   # rare crash modes: a larger set
  test: {rollouts: 1000}   # rare crashes: the study's first 1000 flights, not 200
  baseline: {method: cmaes, batch: 1, sigma0: 0.5, seed: 2014}   # pycma defaults, 480 flights
  output: results/tuning_flight/pftc
  gains: gains_flight/pftc.yaml
