# The grid experiment at smoke size: the jobs of configs/experiment/grid_lift.yaml, each as small as it can be
# while the report is still complete (CI: tests/test_readme_commands.py, about a minute on 2 CPU cores). Its numbers
# mean nothing; it checks the wiring through submitit's local executor: render, a reference fit, 3 seeds x 2
# lambdas of 4-step arm fits, one evaluation of each on every carve bucket, the report. The kinds of job it leaves
# out run in tests/experiment/test_job_kinds.py on the shipped data: adopting shards and a reference checkpoint,
# evaluations in two parts and their merge, and A/A control seeds.
#   scvc experiment run configs/experiment/grid_smoke.yaml --out runs/grid_smoke
# Paths are relative to this file.
data:
  tiny:
    render: ../render.yaml
    workers: 1
    settings:                   # deep-merged into the render config
      episodes: {num_train: 2, num_heldout: 1, num_rollout: 1, max_steps: 120}
      pairs: {per_episode: 6, rollout_per_episode: 4, episodes_per_shard: 1}
reference:                      # fitted here (a real experiment adopts one: reference.init)
  overlays: [../arms/control.yaml]
  steps: 2
arms:
  base: ../method.yaml          # every arm: scvc fit --config base [--config overlay ...] + the grid's settings
  steps: 4
  checkpoints: [4]              # the real experiment evaluates two or more
  batch_size: 4
  val_every: 2
  ema_decay: 0.9
  num_workers: 0
grid:
  seeds: [0, 1, 2]
  variants:
    paper_lr: {overlays: [../recipes/paper_lr.yaml], lambdas: [0.0, 2.0]}
eval:
  base: ../eval.yaml
  suites: [buckets]
  settings: {tasks: [Lift], buckets: all, tuples_per_bucket: 1, trials: 1, max_steps: {Lift: 16},
             num_sample_steps: 2, batch_size: 4, init_states: per_cell}
  parts: 1
endpoints:
  primary: [c2_azimuth/interp, c2_azimuth/extrap]
  interactions:
    c2_azimuth: {held_out: c2_azimuth/extrap, in_dist: c2_azimuth/in_dist}
stats: {resamples: 500, seed: 0}
executor: {kind: local, max_parallel: 2}
