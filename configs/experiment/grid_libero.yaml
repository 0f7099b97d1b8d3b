# The held-out experiment on real LIBERO scenes (issue 20): lambda 0 against the best lambda of the Lift grid
# (docs/results.md), 3 training seeds each, from the shipped LIBERO reference (configs/libero/reference.yaml on the
# six base tasks of libero_object and libero_spatial, single view), evaluated through the benchmark's own build on
# the base tasks (nominal camera, the benchmark's initial states) and on their official camera tasks in every
# measurable bucket.
#   scvc demos --config configs/libero/demos.yaml --workers 2
#   scvc render --config configs/libero/render.yaml --workers 2              # data/libero_pairs
#   scvc experiment plan configs/experiment/grid_libero.yaml --out runs/grid_libero
#   scvc experiment run configs/experiment/grid_libero.yaml --out runs/grid_libero
# Every job resumes where it stopped. Paths are relative to this file.
data:
  libero: {shards: ../../data/libero_pairs}
reference:                      # the shipped LIBERO reference (checkpoints/libero_reference.json), adopted as is;
  init: ../../checkpoints/libero_reference.ckpt
  # to fit it here as the first job instead (about 40 min for 20,000 steps on 2 cores, estimated from the 0.12 s a
  # step the reference fit measured: docs/results.md, "LIBERO scenes"), replace init with:
  #   overlays: [../libero/model.yaml, ../libero/reference.yaml]
  #   steps: 20000
  #   batch_size: 32              # the reference's batch of 32 single views (the arms: 16 pairs)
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
  num_workers: 0
  threads: 1
grid:
  seeds: [0, 1, 2]
  variants:
    paper_lr:                   # the Lift grid's best (variant, lambda): docs/results.md
      overlays: [../libero/model.yaml, ../recipes/paper_lr.yaml]
      lambdas: [0.0, 0.1]
      data: libero
eval:
  base: ../libero/eval_nominal.yaml
  suites: [nominal, buckets]
  nominal_trials: 10            # the base tasks' official initial states 0-9
  settings:                     # every bucket with a tuple among the six base tasks: one per base task, 3 states
    buckets: all
    tuples_per_bucket: 1
    tuples_per: base_task
    trials: 3
  parts: 1
endpoints:                      # fixed before any evaluation, reported whatever they show
  primary: [c2_azimuth/interp, c2_azimuth/extrap]
  interactions:                 # also within each base task with tuples on both sides (the report)
    c2_azimuth: {held_out: c2_azimuth/extrap, in_dist: c2_azimuth/in_dist}
    c2_azimuth_interp: {held_out: c2_azimuth/interp, in_dist: c2_azimuth/in_dist}
    c1_dolly: {held_out: c1_dolly/extrap, in_dist: c1_dolly/in_dist}
stats: {resamples: 10000, seed: 0}
executor: {kind: local, max_parallel: 2}
