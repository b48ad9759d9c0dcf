# The thesis' Chapter 4 robustness simulations: "drag forces and gyroscopic effect Omega are
# added randomly, and so are the sensor noises" (§4.1.3), flown by FLC, SMC and BSC on the
# 0.4 m square. Drag coefficients are drawn around their assumed values, Omega varies in
# time, and every sensor channel is noisy.
name: noise
seed: 4
rollouts: 200
controllers: [flc, smc, bsc]
sim:
  duration: 84.0
  altitude: 0.4
  drag: true
uncertainty:
  drag: {dist: uniform, pct: 50}
noise:
  preset: default
disturbance:
  gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
  gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
  gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
  gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
success:
  crash_free: true
  max_err: 0.5
stats: {baseline: smc}
record: {rollouts: 20, every: 0.1}
output: results/noise
