# The calibrated-world twin of tune_aftc.yaml (qbjax tune configs/tune_aftc_flight.yaml): the
# same tuner, schedule, seeds, objective, bounds, starting gains (the hand-chosen defaults)
# and held-out checks, on fault15_flight.yaml, the calibrated variant of fault15.yaml (presets/flight.yaml),
# so that the world is the only difference. Output results/tuning_flight/aftc, installed as
# gains_flight/aftc.yaml, which the calibrated studies fly (gains_dir: gains_flight).
# The calm tuning's comments follow.
# Gradient tuning of the active fault-tolerant SMC (qbjax tune configs/tune_aftc.yaml), the
# variant that learns the fault from its own detector (FDD), against the Chapter 5 fault
# study: 15 % loss of rotor 4 at 20 s under parameter uncertainty, sensor noise and a random
# gyroscopic disturbance. Tuned: the nominal SMC's gains (flown until the fault is flagged)
# and the reconfigured SMC's; the detector's thresholds act through discrete events and stay
# as designed (qbjax.tune.NOT_TUNED). Each step flies a fresh batch of 4 of the study's
# scenarios over the full 84 s square; the first half of the steps replaces the boundary
# layers by their tanh surrogate, the second half differentiates the true law. Validation
# (64 scenarios every 5 steps: rare crash modes need a larger set) and the held-out test
# (the study's own 200 rollouts, never seen by the tuner) fly the true laws.
# Four flights a step, not more: for the same number of flights, four times the steps
# (FLC, 240 flights: validated loss 0.0082 -> 0.0029 with batches of 4; batches of 16 needed
# 480 flights to reach 0.0035).
study: fault15_flight.yaml
tune:
  controller: aftc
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
  # lam, kp, ks grew 8 % (delta shrank 7 %) and 1.5 % of held-out flights crashed by tilt,
  # every one with the study's slowest rotors (omega 12.1-12.3 of 15 rad/s), which the
  # training batches rarely fly and whose crash carries no gradient.
  bounds:
    ratio: 10
    fields:
      fdd: {fixed: true}
      k_max: {fixed: true}
      nominal.lam: {lo: [0.2, 0.2, 0.4, 0.8, 0.8, 0.4], hi: [20, 20, 40, 8.008, 8.008, 40]}
      nominal.kp: {lo: [0.05, 0.05, 0.2, 0.8, 0.8, 0.2], hi: [5, 5, 20, 8.008, 8.008, 20]}
      nominal.ks: {lo: [0.003, 0.003, 0.2, 2, 2, 2], hi: [0.3, 0.3, 20, 20.02, 20.02, 200]}
      nominal.delta: {lo: [0.01, 0.01, 0.05, 0.4995, 0.4995, 0.02], hi: [1, 1, 5, 5, 5, 2]}
      reconf.lam: {lo: [0.2, 0.2, 0.4, 0.8, 0.8, 0.4], hi: [20, 20, 40, 8.008, 8.008, 40]}
      reconf.kp: {lo: [0.1, 0.1, 0.4, 2, 2, 0.2], hi: [10, 10, 40, 20.02, 20.02, 20]}
      reconf.ks: {lo: [0.0101937, 0.0101937, 0.110363, 5.23118, 5.23118, 3.92339],
                  hi: [1.01937, 1.01937, 11.0363, 52.3641, 52.3641, 392.339]}
      reconf.delta: {lo: [0.0333333, 0.0333333, 0.0275906, 1.04519, 1.04519, 0.0392339],
                     hi: [3.33333, 3.33333, 2.75906, 10.4624, 10.4624, 3.92339]}
  validation: {rollouts: 64, every: 5, seed: 2013}   # rare crash modes: a larger set
  test: {rollouts: 1000}   # rare crashes: the study's first 1000 flights, not 200
  baseline: {method: cmaes, batch: 1, sigma0: 0.5, seed: 2014}   # pycma defaults, 480 flights
  output: results/tuning_flight/aftc
  gains: gains_flight/aftc.yaml
