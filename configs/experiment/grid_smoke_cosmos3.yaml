# The grid experiment's wiring on Cosmos3 with native action tokens (configs/cosmos3/tiny.yaml: a tiny random
# Cosmos3OmniTransformer, the video latents and the action block), at smoke size: the shipped Lift shards adopted,
# a 2-step single-view reference fit, two arms (lambda 0, the control, and lambda 2, the method) x 3 seeds of
# 2 steps each from it, one evaluation of each on one held-out carve bucket, the report. Its numbers mean nothing;
# it checks that the experiment engine runs on a backbone whose invariant block is not a frame
# (tests/experiment/test_cosmos3_grid.py runs it):
#   scvc experiment run configs/experiment/grid_smoke_cosmos3.yaml --out runs/grid_smoke_cosmos3
# Paths are relative to this file.
data:
  lift:
    shards: ../../shards
reference:                      # fitted here: base + these overlays, nominal view alone
  overlays: [../cosmos3/tiny.yaml, ../arms/control.yaml]
  steps: 2
arms:
  base: ../method.yaml
  steps: 2
  checkpoints: [2]
  batch_size: 4
  val_every: 2
  limit_val_batches: 1
  guard_max_batches: 1
  ema_decay: 0.9
  num_workers: 0
grid:
  seeds: [0, 1, 2]
  variants:
    cosmos3: {overlays: [../cosmos3/tiny.yaml], lambdas: [0.0, 2.0]}
eval:
  base: ../eval.yaml
  suites: [buckets]
  settings: {tasks: [Lift], buckets: [c2_azimuth/extrap], tuples_per_bucket: 1, trials: 2, max_steps: {Lift: 16},
             num_sample_steps: 2, batch_size: 2, init_states: per_cell}
  parts: 1
endpoints:
  primary: [c2_azimuth/extrap]
stats: {resamples: 200, seed: 0}
executor: {kind: local, max_parallel: 1}
