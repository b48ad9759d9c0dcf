# The thesis' Chapter 5 scenario (§5.2): a 15 % loss of effectiveness of rotor 4 at t = 20 s,
# on the 0.5 m square, flown by all five controllers under parameter uncertainty, sensor
# noise and a random gyroscopic disturbance. Every controller flies the same 1,000 sampled
# scenarios; `--n 10000` for the paper-size study.
name: fault15
seed: 2011
rollouts: 1000
controllers: [flc, smc, bsc, pftc, aftc]   # aftc: fault knowledge from the FDD
sim:
  duration: 84.0
  altitude: 0.5                  # Chapter 5 flights
  drag: true
uncertainty:                     # the true plant around the nominal (Tables 3-1, 3-2)
  m: {dist: uniform, pct: 10}
  Jx: {dist: uniform, pct: 10}
  Jy: {dist: uniform, pct: 10}
  Jz: {dist: uniform, pct: 10}
  l: {dist: uniform, pct: 5}
  omega_act: {dist: uniform, pct: 20}
  c: {dist: identified}          # spread of the identified yaw gain p10 (Tables 3-9..3-11)
  Jr: {dist: uniform, pct: 50}
  drag: {dist: uniform, pct: 50}
noise:
  preset: default                # qbjax.core.scenario.DEFAULT_SENSOR_SIGMA: motion capture + IMU
disturbance:                     # gyroscopic Omega, "added randomly" (§4.1.2)
  gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
  gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
  gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
  gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
fault:
  rotor: 4
  magnitude: 0.15
  onset: 20.0
  shape: abrupt
success:
  crash_free: true
  max_err: 0.5                   # m: within a third of the square's side at all times
stats: {baseline: smc}
# The error envelope of every rollout (record.envelope, on by default), and the whole
# trajectories of 20 scenarios, not the default 1,000: at 1,000 rollouts x 5 controllers
# those made the quick start peak at 3.8 GiB (1.7 GiB with 20) and its folder 772 MiB.
record: {rollouts: 20, every: 0.1}
output: results/fault15
