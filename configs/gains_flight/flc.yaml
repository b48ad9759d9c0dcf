meta:
  controller: flc
  tuned_by: qbjax tune
  config: configs/tune_flc_flight.yaml
  run_hash: b8eb24b9ff8b0c69
  steps: 120
  rollouts: 480
  skipped_steps: 0
  rollbacks: 0
  best_step: 119
  val_loss_start: 1.278944969177246
  val_loss: 0.0990881621837616
  val_rollouts: 32
  tuning_duration: 84.0
  config_sha256: 1cd3416428fe3d40b2bf5fb1869c096f7eaf7d990d79b16339925cf25caef7ea
  world: flight
  study: configs/flight.yaml
  study_sha256: 48c06d6dc51181d432b6ca2fa84b8be06ee111188169fbbcd2b4d1b0b1646dc7
  preset: configs/presets/flight.yaml
  preset_sha256: 64c8709e236505e2a2acdce95e4eacacc5c95c889b482854bd6c6016d0b64299
  start: default (hand-chosen gains, as the calm tuning configs/tune_flc.yaml)
  calm_twin: configs/gains/flc.yaml
  heldout: {rollouts: 200, crash_start: 0.0, crash_tuned: 0.0}
  installed_by: qbjax tune configs/tune_flc_flight.yaml --install
  tuned_at: '2026-12-15T23:47:26Z'
k:
- [15.99055004119873, 31.677818298339844, 223.61129760742188, 108.13187408447266]
- [15.557385444641113, 31.693683624267578, 227.08511352539062, 106.16365814208984]
- [4.255533695220947, 54.01725769042969, 142.08340454101562, 383.4598693847656]
k_psi: [2.2533860206604004, 2.586519956588745]
