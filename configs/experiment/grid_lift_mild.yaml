# The paper_lr grid (configs/experiment/grid_lift_paper_lr.yaml) trained on mild-camera pairs (issue 19, item 9):
# every arm's training pairs perturb the camera by an azimuth orbit of at most 15 degrees (elevation 8 in about
# half), where the control's two views agree best on the action; everything else, the evaluation buckets
# included, is the paper_lr grid's. lambda {0, 0.1, 0.5, 2} x seeds 0-2, 1,000 steps at 5e-5 from the shipped
# reference, evaluated at steps 500 and 1,000. Results: docs/results.md, "The method under mild training cameras".
#   mkdir -p data/lift_dart_mild_work && cp -al data/lift_dart_work/episodes data/lift_dart_mild_work/  # optional:
#                                                 # the same seeded episodes as render_dart.yaml, not recorded again
#   scvc render --config configs/lift/render_dart_mild.yaml --workers 2       # data/lift_dart_mild
#   scvc experiment run configs/experiment/grid_lift_mild.yaml --out runs/grid_lift_mild
# Every job resumes where it stopped; run the same command again after an interruption. Paths are relative to this
# file.
data:
  mild: {shards: ../../data/lift_dart_mild}   # configs/lift/render_dart_mild.yaml (the reference's episodes)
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
    mild:                       # the paper_lr variant on mild-camera pairs
      overlays: [../recipes/paper_lr.yaml]
      lambdas: [0.0, 0.1, 0.5, 2.0]
      data: mild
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
