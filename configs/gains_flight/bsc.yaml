meta:
  controller: bsc
  tuned_by: qbjax tune
  config: configs/tune_bsc_flight.yaml
  run_hash: 8a0ab484d72e2891
  steps: 120
  rollouts: 480
  skipped_steps: 0
  rollbacks: 0
  best_step: 119
  val_loss_start: 0.3312222361564636
  val_loss: 0.007419610396027565
  val_rollouts: 32
  tuning_duration: 84.0
  config_sha256: 9fb0b6dc7d0e39504668c50fc028eeba80fe4d7ea8abfc2d3a4563a57f973e4c
  world: flight
  study: configs/flight.yaml
  study_sha256: 08f714dca19e5d3ba01bb6856b29e8d99a583856a35b32e97a9079ebc46512c0
  preset: configs/presets/flight.yaml
  preset_sha256: 64c8709e236505e2a2acdce95e4eacacc5c95c889b482854bd6c6016d0b64299
  start: default (hand-chosen gains, as the calm tuning configs/tune_bsc.yaml)
  calm_twin: configs/gains/bsc.yaml
  heldout: {rollouts: 200, crash_start: 0.0, crash_tuned: 0.0}
  installed_by: qbjax tune configs/tune_bsc_flight.yaml --install
  tuned_at: '2026-12-15T22:30:48Z'
alpha1: [4.736947536468506, 4.6994948387146, 12.249300956726074, 15.192708969116211, 15.496622085571289,
  2.0013275146484375]
alpha2: [4.7369489669799805, 4.6994948387146, 12.249300956726074, 15.192708969116211, 15.496622085571289,
  2.0013275146484375]
