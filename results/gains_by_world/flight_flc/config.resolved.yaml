name: flight_flc
seed: 4
rollouts: 1000
controllers:
- {name: flc, label: flc_calm, gains: gains/flc_calm.yaml}
- {name: flc, label: flc_flight, gains: gains/flc_flight.yaml}
sim: {duration: 84.0, physics_rate: 400.0, control_rate: 200.0, altitude: 0.4, drag: true,
  dtype: float32, integrator: rk4, tilt_crash: 60.0, touchdown_crash: 1.0, flyaway: 3.0,
  recovery_tol: 0.05}
params: {}
uncertainty:
  dx: {dist: uniform, low: 0.025, high: 0.07500000000000001}
  dy: {dist: uniform, low: 0.025, high: 0.07500000000000001}
  dz: {dist: uniform, low: 0.025, high: 0.07500000000000001}
  dtheta: {dist: uniform, low: 0.025, high: 0.07500000000000001}
  dphi: {dist: uniform, low: 0.025, high: 0.07500000000000001}
  dpsi: {dist: uniform, low: 0.025, high: 0.07500000000000001}
noise:
  delay: 0.0
  x: {sigma: 0.002784359036013484, bias: 0.0}
  xd: {sigma: 0.01, bias: 0.0}
  y: {sigma: 0.002784359036013484, bias: 0.0}
  yd: {sigma: 0.01, bias: 0.0}
  z: {sigma: 0.0015922336606308818, bias: 0.0}
  zd: {sigma: 0.01, bias: 0.0}
  theta: {sigma: 0.005, bias: 0.0}
  thetad: {sigma: 0.02, bias: 0.0}
  phi: {sigma: 0.005, bias: 0.0}
  phid: {sigma: 0.02, bias: 0.0}
  psi: {sigma: 0.005, bias: 0.0}
  psid: {sigma: 0.02, bias: 0.0}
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
initial: {}
fault: null
success: {crash_free: true, max_err: 0.5, rmse: null, pf_rmse: null, pf_max_err: null,
  recovery_time: null}
groups: []
stats: {confidence: 0.95, bootstrap: 2000, baseline: flc_calm}
record: {rollouts: 0, every: 0.1}
execution: {chunk: 1000}
output: results/gains_by_world/flight_flc
gains_dir: /work/main/configs/gains
