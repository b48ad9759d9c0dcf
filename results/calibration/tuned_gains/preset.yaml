# The calibrated world: `qbjax calibrate configs/calibrate_tuned_gains.yaml` (fit on SMC, Tables 4-1, 4-2, 4-3, gains: /work/wt/calib/configs/gains/smc.yaml).
# turb_xy = 0.200657 m/s^2
# turb_z = 0.375403 m/s^2
# turb_tau = 3.45295 s
# torque_rp = 0.873711 rad/s^2
# rotor_noise = 0.0826694 -
# sensor_xy = 0.00499927 m
# sensor_z = 0.00288348 m
noise:
  preset: default
  x: {sigma: 0.004999267868697643}
  y: {sigma: 0.004999267868697643}
  z: {sigma: 0.0028834843542426825}
disturbance:
  gyro_mean: {dist: uniform, low: -50.0, high: 50.0}
  gyro_amp: {dist: uniform, low: 0.0, high: 50.0}
  gyro_freq: {dist: uniform, low: 0.1, high: 1.0}
  gyro_phase: {dist: uniform, low: 0.0, high: 6.283185307179586}
  turb_force_sigma_x: 0.20065748691558838
  turb_force_sigma_y: 0.20065748691558838
  turb_force_sigma_z: 0.3754025399684906
  turb_force_tau: 3.452949285507202
  turb_torque_sigma_theta: 0.873711109161377
  turb_torque_sigma_phi: 0.873711109161377
  turb_torque_sigma_psi: 0.1
  turb_torque_tau: 0.1
  rotor_noise_sigma: 0.08266936987638474
  rotor_noise_tau: 0.05
  rotor_gain_std: 0.02
  ground_effect_radius: 0.127
  ground_effect_height: 0.15
