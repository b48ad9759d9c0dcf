meta:
  controller: pftc
  tuned_by: qbjax tune
  config: configs/tune_pftc_flight.yaml
  run_hash: aa39e8af8f1c074e
  steps: 120
  rollouts: 480
  skipped_steps: 0
  rollbacks: 0
  best_step: 119
  val_loss_start: 0.03187176585197449
  val_loss: 0.019987644627690315
  val_rollouts: 64
  tuning_duration: 84.0
  config_sha256: 73a4279dbe5c3410b1a743947c01cb8fe78896df6fbd33eef4554f45ad4d3983
  world: flight
  study: configs/fault15_flight.yaml
  study_sha256: 61bbaf4d7f5eec2bceef7da1aebcb9c639c136efbae1dbb1273969de568441f7
  preset: configs/presets/flight.yaml
  preset_sha256: 64c8709e236505e2a2acdce95e4eacacc5c95c889b482854bd6c6016d0b64299
  start: default (hand-chosen gains, as the calm tuning configs/tune_pftc.yaml)
  calm_twin: configs/gains/pftc.yaml
  heldout: {rollouts: 1000, crash_start: 0.0, crash_tuned: 0.0}
  installed_by: qbjax tune configs/tune_pftc_flight.yaml --install
  tuned_at: '2026-12-15T23:20:53Z'
lam: [1.222408413887024, 1.372958779335022, 11.2744779586792, 8.007652282714844, 8.007545471191406,
  0.840304434299469]
kp: [3.400956630706787, 3.156933069229126, 10.58084487915039, 20.005189895629883, 20.012331008911133,
  0.6143487691879272]
kps: [0.3517429530620575, 0.29702770709991455, 10.601609230041504, 50.0479736328125, 50.04766082763672,
  37.94795608520508]
delta: [0.2756762206554413, 0.3485907018184662, 0.7276080846786499, 1.8055553436279297, 2.0105977058410645,
  0.4069273769855499]
