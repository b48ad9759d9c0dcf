values: {turb_xy: 0.20065748691558838, turb_z: 0.3754025399684906, turb_tau: 3.452949285507202,
  torque_rp: 0.873711109161377, rotor_noise: 0.08266936987638474, sensor_xy: 0.004999267868697643,
  sensor_z: 0.0028834843542426825}
units: {turb_xy: m/s^2, turb_z: m/s^2, turb_tau: s, torque_rp: rad/s^2, rotor_noise: '-',
  sensor_xy: m, sensor_z: m}
controller: smc
gains: /work/wt/calib/configs/gains/smc.yaml
tables: [4-1, 4-2, 4-3]
steps: 16
scheduled_steps: 16
batch: 8
rollouts: 128
averaged_steps: 4
run_hash: 8cba0ff826382a5c
config: configs/calibrate_tuned_gains.yaml
final_loss: 0.6123476028442383
