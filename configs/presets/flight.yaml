# The calibrated world: `qbjax calibrate configs/calibrate.yaml` (fit on SMC, Tables 4-1, 4-2, 4-3, gains: hand-chosen defaults).
# turb_xy = 0.11017 m/s^2
# turb_z = 0.158903 m/s^2
# turb_tau = 5.31876 s
# torque_rp = 0.28285 rad/s^2
# rotor_noise = 0.0428504 -
# sensor_xy = 0.00278436 m
# sensor_z = 0.00159223 m
noise:
  preset: default
  x: {sigma: 0.002784359036013484}
  y: {sigma: 0.002784359036013484}
  z: {sigma: 0.0015922336606308818}
disturbance:
  gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
  gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
  gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
  gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
  turb_force_sigma_x: 0.11017012596130371
  turb_force_sigma_y: 0.11017012596130371
  turb_force_sigma_z: 0.15890344977378845
  turb_force_tau: 5.318755626678467
  turb_torque_sigma_theta: 0.28284990787506104
  turb_torque_sigma_phi: 0.28284990787506104
  turb_torque_sigma_psi: 0.1
  turb_torque_tau: 0.1
  rotor_noise_sigma: 0.042850397527217865
  rotor_noise_tau: 0.05
  rotor_gain_std: 0.02
  ground_effect_radius: 0.127
  ground_effect_height: 0.15
