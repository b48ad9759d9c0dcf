values: {turb_xy: 0.11017012596130371, turb_z: 0.15890344977378845, turb_tau: 5.318755626678467,
  torque_rp: 0.28284990787506104, rotor_noise: 0.042850397527217865, sensor_xy: 0.002784359036013484,
  sensor_z: 0.0015922336606308818}
units: {turb_xy: m/s^2, turb_z: m/s^2, turb_tau: s, torque_rp: rad/s^2, rotor_noise: '-',
  sensor_xy: m, sensor_z: m}
controller: smc
gains: default
tables: [4-1, 4-2, 4-3]
steps: 50
batch: 8
rollouts: 400
averaged_steps: 15
run_hash: 1257aa2fc946c97c
config: configs/calibrate.yaml
final_loss: 1.5965847969055176
