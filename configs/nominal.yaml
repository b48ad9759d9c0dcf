# The thesis' Chapter 4 nominal simulations (§4.1.3, §4.2.3, §4.3.3): the 0.4 m square with
# no drag, no disturbance and no sensor noise. Deterministic, so one rollout per controller;
# the table layout of Tables 4-1..4-3 comes from the per-window columns.
name: nominal
seed: 0
rollouts: 1
controllers: [flc, smc, bsc]
sim:
  duration: 84.0
  altitude: 0.4
  drag: false                    # "ignoring all the drag forces"
success:
  crash_free: true
  max_err: 0.5
record: {rollouts: 1, every: 0.05}
output: results/nominal
