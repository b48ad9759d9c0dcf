study:
  name: calibrate
  seed: 4
  controllers:
  - smc
  sim:
    duration: 84.0
    altitude: 0.4
    drag: true
  uncertainty:
    drag:
      dist: uniform
      pct: 50
  noise:
    preset: default
  disturbance:
    gyro_mean:
      dist: uniform
      low: -50.0
      high: 50.0
    gyro_amp:
      dist: uniform
      low: 0.0
      high: 50.0
    gyro_freq:
      dist: uniform
      low: 0.1
      high: 1.0
    gyro_phase:
      dist: uniform
      low: 0.0
      high: 6.283185307179586
    turb_force_sigma_x: 0.05
    turb_force_sigma_y: 0.05
    turb_force_sigma_z: 0.03
    turb_force_tau: 0.5
    turb_torque_sigma_theta: 0.3
    turb_torque_sigma_phi: 0.3
    turb_torque_sigma_psi: 0.1
    turb_torque_tau: 0.1
    rotor_noise_sigma: 0.02
    rotor_noise_tau: 0.05
    rotor_gain_std: 0.02
    ground_effect_radius: 0.127
    ground_effect_height: 0.15
  success:
    crash_free: true
    max_err: 0.5
calibrate:
  controller: smc
  gains: gains/smc.yaml
  tables:
  - 4-1
  - 4-2
  - 4-3
  duration: 75.0
  steps: 16
  batch: 8
  seed: 4101
  lr: 0.08
  warmup: 0
  final_lr: 0.1
  clip: 1.0
  average: 0.25
  weights:
    variance: 1.0
    offset: 0.25
    prior: 0.02
  params:
    turb_xy:
      keys:
      - disturbance.turb_force_sigma_x
      - disturbance.turb_force_sigma_y
      kind: value
      init: 0.11017012596130371
      lo: 0.001
      hi: 3.0
      unit: m/s^2
    turb_z:
      keys:
      - disturbance.turb_force_sigma_z
      kind: value
      init: 0.15890344977378845
      lo: 0.001
      hi: 3.0
      unit: m/s^2
    turb_tau:
      keys:
      - disturbance.turb_force_tau
      kind: value
      init: 5.318755626678467
      lo: 0.02
      hi: 10.0
      unit: s
      prior:
        median: 0.5
        log_sd: 1.5
    torque_rp:
      keys:
      - disturbance.turb_torque_sigma_theta
      - disturbance.turb_torque_sigma_phi
      kind: value
      init: 0.28284990787506104
      lo: 0.001
      hi: 30.0
      unit: rad/s^2
    rotor_noise:
      keys:
      - disturbance.rotor_noise_sigma
      kind: value
      init: 0.042850397527217865
      lo: 0.001
      hi: 0.3
      unit: '-'
    sensor_xy:
      keys:
      - noise.x.sigma
      - noise.y.sigma
      kind: value
      init: 0.002784359036013484
      lo: 0.0002
      hi: 0.02
      unit: m
      prior:
        median: 0.002
        log_sd: 0.7
    sensor_z:
      keys:
      - noise.z.sigma
      kind: value
      init: 0.0015922336606308818
      lo: 0.0002
      hi: 0.02
      unit: m
      prior:
        median: 0.002
        log_sd: 0.7
  checkpoint_every: 5
  output: results/calibration/tuned_gains
  preset: presets/flight_tuned_gains.yaml
  studies: []
  report:
    rollouts: 200
