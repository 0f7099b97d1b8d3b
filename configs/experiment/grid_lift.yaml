# Why the method hurts at this scale (issue 19): seeds x lambdas x recipes on Lift, from the shipped competent
# reference (checkpoints/lift_reference.ckpt, 82 of 100 at the nominal camera), evaluated at two checkpoints on the
# nominal camera and on every carve bucket. Results, costs and what they say: docs/results.md.
#   scvc render --config configs/lift/render_dart.yaml --workers 2            # data/lift_dart
#   scvc render --config configs/lift/render_dart_rollouts.yaml --workers 2   # data/lift_dart_rollouts
#   scvc experiment plan configs/experiment/grid_lift.yaml --out runs/grid_lift
#   scvc experiment run configs/experiment/grid_lift.yaml --out runs/grid_lift
# Every job resumes where it stopped; run the same command again after an interruption. Paths are relative to this
# file.
data:
  dart: {shards: ../../data/lift_dart}                        # the reference's own shards (2% rollout rows)
  dart_rollouts: {shards: ../../data/lift_dart_rollouts}      # the same demos with 10x the rollouts
reference:
  init: ../../checkpoints/lift_reference.ckpt
arms:
  base: ../method.yaml
  steps: 1000
  checkpoints: [500, 1000]
  checkpoint_every: 500
  batch_size: 16                # pairs: 32 rows, as the reference's batch of 32 single views
  val_every: 500
  limit_val_batches: 8
  guard_max_batches: 8
  ema_decay: 0.999
  num_workers: 0                # two fits side by side on 2 cores: no loader process each
  threads: 1
grid:
  seeds: [0, 1, 2]
  aa_seeds: [3, 4, 5]           # three more paper_lr controls: the A/A comparison of the control against itself
  variants:
    paper_lr:                   # the paper's arm learning rate 5e-5, everything else the shipped method config
      overlays: [../recipes/paper_lr.yaml]
      lambdas: [0.0, 0.1, 0.5, 2.0]
      data: dart
    lr3e-4:                     # the method config's 3e-4, the rate of the earlier powered experiment
      overlays: []
      lambdas: [0.0, 0.1]
      data: dart
    authors:                    # the authors' reference implementation (configs/recipes/authors.yaml)
      overlays: [../recipes/authors.yaml]
      lambdas: [0.0, 0.1]
      data: dart_rollouts
eval:
  base: ../eval.yaml
  suites: [nominal, buckets]
  nominal_trials: 30            # the nominal camera: 30 initial states
  settings:                     # every carve bucket: 4 official tuples x 5 trials, initial states per cell
    tasks: [Lift]
    buckets: all
    tuples_per_bucket: 4
    trials: 5
    init_states: per_cell
    max_steps: {Lift: 150}
    num_execute_steps: 8        # as the reference was evaluated (configs/lift/eval_nominal.yaml)
    batch_size: 10
  parts: 1                      # one job per evaluation here; on a cluster, more parts make a job array
endpoints:                      # fixed before any evaluation, reported whatever they show
  primary: [c2_azimuth/interp, c2_azimuth/extrap]
  interactions:
    c2_azimuth: {held_out: c2_azimuth/extrap, in_dist: c2_azimuth/in_dist}
    c1_dolly: {held_out: c1_dolly/extrap, in_dist: c1_dolly/in_dist}
stats: {resamples: 10000, seed: 0}
executor: {kind: local, max_parallel: 2}
