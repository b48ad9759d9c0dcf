meta:
  controller: smc
  tuned_by: qbjax tune
  config: configs/tune_smc_flight.yaml
  run_hash: a9313a14b6ee1227
  steps: 120
  rollouts: 480
  skipped_steps: 44
  rollbacks: 2
  best_step: 34
  val_loss_start: 0.022964129224419594
  val_loss: 0.006056278944015503
  val_rollouts: 32
  tuning_duration: 84.0
  config_sha256: 154a1a0bb9796fe4d512643b99250f75948b33041e3b3bde5b5752952e4cfe05
  world: flight
  study: configs/flight.yaml
  study_sha256: 08f714dca19e5d3ba01bb6856b29e8d99a583856a35b32e97a9079ebc46512c0
  preset: configs/presets/flight.yaml
  preset_sha256: 64c8709e236505e2a2acdce95e4eacacc5c95c889b482854bd6c6016d0b64299
  start: default (hand-chosen gains, as the calm tuning configs/tune_smc.yaml)
  calm_twin: configs/gains/smc.yaml
  heldout: {rollouts: 200, crash_start: 0.0, crash_tuned: 0.0}
  installed_by: qbjax tune configs/tune_smc_flight.yaml --install
  tuned_at: '2026-12-15T21:53:48Z'
lam: [3.422401189804077, 3.5774271488189697, 10.179874420166016, 17.925256729125977, 18.728864669799805,
  2.2950141429901123]
kp: [0.8837066888809204, 1.255089521408081, 5.196514129638672, 12.687518119812012, 13.19283390045166,
  0.9630836248397827]
ks: [0.04621525853872299, 0.052033860236406326, 5.198934555053711, 44.56839370727539, 46.55672836303711,
  9.822047233581543]
delta: [0.05762550234794617, 0.06160788610577583, 0.19228994846343994, 0.2284201830625534, 0.22773712873458862,
  0.4529038667678833]
