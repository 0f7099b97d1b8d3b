# The pilot of power before running (issue 28): the control and lambda 2 of the Lift grid's paper_lr stage
# (configs/experiment/grid_lift_paper_lr.yaml, job for job: 1,000 arm steps at 5e-5 from the shipped reference,
# seeds 0-2, evaluated at steps 500 and 1,000 on the nominal camera and every carve bucket). Its records give the
# spread between seeds, cells and initial states that `scvc experiment power` turns into a design
# (docs/experiment.md, "Power before running"):
#   scvc render --config configs/lift/render_dart.yaml --workers 2            # data/lift_dart
#   scvc experiment run configs/experiment/pilot_lift.yaml --out runs/pilot_lift
#   scvc experiment power configs/experiment/pilot_lift.yaml --out runs/pilot_lift --arm-steps 10000
# Paths are relative to this file.
data:
  dart: {shards: ../../data/lift_dart}                        # the reference's own shards (2% rollout rows)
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
  variants:
    paper_lr:                   # the paper's arm learning rate 5e-5, everything else the shipped method config
      overlays: [../recipes/paper_lr.yaml]
      lambdas: [0.0, 2.0]
      data: dart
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
