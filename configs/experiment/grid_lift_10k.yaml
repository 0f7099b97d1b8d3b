# The paper's step budget on Lift (issue 28, item 5), with the design chosen before any evaluation by
# `scvc experiment power` from the pilot configs/experiment/pilot_lift.yaml (docs/results.md, "The pilot and power
# before running"): the paper_lr recipe's control, lambda 0.1 and lambda 2 for 10,000 arm steps from the shipped
# reference, 3 seeds, evaluated at steps 5,000 and 10,000 on the nominal camera and every carve bucket with 16
# official tuples x 20 initial states per cell. Expected half-width on c2_azimuth/extrap 8.9 points (target 8 not
# reachable within 12 hours), about 10.9 hours on 2 cores at the pilot's job costs. Every job resumes
# where it stopped, so the run spans sessions: run the same command again after an interruption.
#   scvc experiment run configs/experiment/grid_lift_10k.yaml --out runs/grid_lift_10k
# Paths are relative to this file.
data:
  dart: {shards: ../../data/lift_dart}                        # the reference's own shards (2% rollout rows)
reference:
  init: ../../checkpoints/lift_reference.ckpt
arms:
  base: ../method.yaml
  steps: 10000
  checkpoints: [5000, 10000]
  checkpoint_every: 1000        # a fit cut off resumes from at most 1,000 steps back (about 5 minutes)
  batch_size: 16                # pairs: 32 rows, as the reference's batch of 32 single views
  val_every: 5000
  limit_val_batches: 8
  guard_max_batches: 8
  ema_decay: 0.999
  num_workers: 0                # two fits side by side on 2 cores: no loader process each
  threads: 1
grid:
  seeds: [0, 1, 2]
  variants:
    paper_lr:                   # the paper's arm learning rate 5e-5, everything else the shipped method config
      overlays: [../recipes/paper_lr.yaml]
      lambdas: [0.0, 0.1, 2.0]
      data: dart
eval:
  base: ../eval.yaml
  suites: [nominal, buckets]
  nominal_trials: 30            # the nominal camera: 30 initial states
  settings:                     # every carve bucket: 16 official tuples x 20 trials, initial states per cell
    tasks: [Lift]
    buckets: all
    tuples_per_bucket: 16        # every tuple of a bucket with fewer
    trials: 20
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
