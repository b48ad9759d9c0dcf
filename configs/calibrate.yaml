# Calibration of the simulated world to the thesis' flight tests (`qbjax calibrate
# configs/calibrate.yaml`): turbulence, rotor thrust noise and sensor parameters fitted by
# gradient through the rollout so that the SMC's simulated position scatter and mean offsets
# in the constant-reference windows of Tables 4-1..4-3 match the flights'. FLC, BSC (Tables
# 4-1..4-3) and PFTC, AFTC (Tables 5-1..5-3) are held out. The thesis does not state the gains
# it flew: the SMC flies its hand-chosen defaults (`--gains configs/gains/smc.yaml` refits
# with the tuned ones).
#
# The study is the Chapter 4 robustness world of `noise.yaml` (drag +-50 %, gyroscopic
# disturbance, sensor noise) with the disturbances of a real indoor flight added; the fitted
# parameters start at the values below, the others are held at them.
study:
  name: calibrate
  seed: 4
  controllers: [smc]
  sim: {duration: 84.0, altitude: 0.4, drag: true}
  uncertainty:
    drag: {dist: uniform, pct: 50}
  noise:
    preset: default
  disturbance:
    gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
    gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
    gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
    gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
    turb_force_sigma_x: 0.05       # fitted (turb_xy)
    turb_force_sigma_y: 0.05
    turb_force_sigma_z: 0.03       # fitted (turb_z)
    turb_force_tau: 0.5            # fitted (turb_tau)
    turb_torque_sigma_theta: 0.3   # fitted (torque_rp)
    turb_torque_sigma_phi: 0.3
    turb_torque_sigma_psi: 0.1     # held: yaw does not reach the position at psi = 0
    turb_torque_tau: 0.1           # held: a wake's time scale (qbjax.core.scenario.ROUGH_DEFAULTS)
    rotor_noise_sigma: 0.02        # fitted (rotor_noise)
    rotor_noise_tau: 0.05          # held: motor and blade fluctuations, faster than the lag
    rotor_gain_std: 0.02           # held: 2 % spread of the rotors' thrust constants
    ground_effect_radius: 0.127    # held: the Qball-X4's 10-inch propellers
    ground_effect_height: 0.15
  success: {crash_free: true, max_err: 0.5}
calibrate:
  controller: smc
  gains: default
  tables: [4-1, 4-2, 4-3]
  duration: 75.0                   # the last fitted window ends at 75 s
  steps: 50
  batch: 8
  seed: 4101
  lr: 0.15
  warmup: 3
  final_lr: 0.1
  clip: 1.0
  average: 0.3
  weights: {variance: 1.0, offset: 0.25, prior: 0.02}
  params:
    turb_xy: {keys: [disturbance.turb_force_sigma_x, disturbance.turb_force_sigma_y],
              kind: value, init: 0.05, lo: 1.0e-3, hi: 3.0, unit: m/s^2}
    turb_z: {keys: [disturbance.turb_force_sigma_z], kind: value, init: 0.03, lo: 1.0e-3,
             hi: 3.0, unit: m/s^2}
    turb_tau: {keys: [disturbance.turb_force_tau], kind: value, init: 0.5, lo: 0.02,
               hi: 10.0, unit: s, prior: {median: 0.5, log_sd: 1.5}}
    torque_rp: {keys: [disturbance.turb_torque_sigma_theta, disturbance.turb_torque_sigma_phi],
                kind: value, init: 0.3, lo: 1.0e-3, hi: 30.0, unit: rad/s^2}
    rotor_noise: {keys: [disturbance.rotor_noise_sigma], kind: value, init: 0.02, lo: 1.0e-3,
                  hi: 0.3, unit: "-"}
    # Motion capture: a few mm at most; the prior keeps the fit from explaining every
    # scatter as sensor noise (which the data alone could not rule out).
    sensor_xy: {keys: [noise.x.sigma, noise.y.sigma], kind: value, init: 0.002, lo: 2.0e-4,
                hi: 0.02, unit: m, prior: {median: 0.002, log_sd: 0.7}}
    sensor_z: {keys: [noise.z.sigma], kind: value, init: 0.002, lo: 2.0e-4, hi: 0.02,
               unit: m, prior: {median: 0.002, log_sd: 0.7}}
    # No sensor bias: the controller tracks the measured position, so a motion-capture
    # bias never shows in the logged (measured) offsets; the tables cannot see it.
  checkpoint_every: 5
  output: results/calibration
  preset: presets/flight.yaml
  studies:
    - {base: noise.yaml, name: flight, file: flight.yaml, controllers: [flc, smc, bsc, flc_att]}
    - {base: fault15.yaml, name: fault15_flight, file: fault15_flight.yaml}
  report: {rollouts: 200}
