# FLC with its calm-tuned (configs/gains/flc.yaml) and its flight-tuned (configs/gains_flight/flc.yaml) gains,
# paired on the same 1000 scenarios of flight.yaml (flight world).
# Written by `python studies/gains_by_world.py write`.
name: flight_flc
seed: 4
rollouts: 1000
controllers:
- {name: flc, label: flc_calm, gains: ../gains/flc.yaml}
- {name: flc, label: flc_flight, gains: ../gains_flight/flc.yaml}
sim: {duration: 84.0, altitude: 0.4, drag: true}
uncertainty:
  drag: {dist: uniform, pct: 50}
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
success: {crash_free: true, max_err: 0.5}
stats: {baseline: flc_calm}
record: {rollouts: 0}
output: results/gains_by_world/flight_flc
