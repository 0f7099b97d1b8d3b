# The held-out viewpoint experiment with power (issue 10, item 8): both arms start from the shipped competent Lift
# reference (checkpoints/lift_reference.ckpt, 82 of 100 at the nominal camera) and train on the shards it was
# trained on. First render them (scvc render --config configs/lift/render_dart.yaml --workers 2), then
#   scvc experiment run configs/experiment/heldout_powered.yaml --out runs/experiment_powered
# Sizing on 2 CPU cores: each arm 1,000 two-view steps of 16 pairs; evaluation of every bucket, 8 official tuples
# per bucket and 10 trials per cell (970 episodes per arm), 2 workers. Every stage resumes where it stopped.
# Paths are relative to this file.
seed: 0
official_tasks: ../../src/scvc_lightning/protocol/data/liberoplus_task_classification.json.gz  # the packaged copy

render:
  shards: ../../data/lift_dart  # adopt the positive control's shards (configs/lift/render_dart.yaml); leak-checked
  workers: 2

train:
  base: ../method.yaml
  reference: ../lift/reference.yaml   # recorded only: the reference is adopted from reference_init
  reference_init: ../../checkpoints/lift_reference.ckpt   # the shipped step-7,000 reference (checkpoints/lift_reference.json)
  control: ../arms/control.yaml
  method: null                  # the base alone: lambda 2
  reference_steps: 1000         # unused when reference_init is given
  arm_steps: 1000               # the same budget for both arms
  batch_size: 16                # pairs (32 rows, as the reference's batch of 32 single views)
  val_every: 250
  checkpoint_every: 250
  limit_val_batches: 8
  guard_max_batches: 8
  ema_decay: 0.999
  num_workers: 1

eval:
  base: ../eval.yaml
  settings:
    buckets: all                # nominal + the 12 carve buckets
    tuples_per_bucket: 8
    trials: 10
    max_steps: {Lift: 150}
    num_execute_steps: 8        # as the positive control (configs/lift/eval_nominal.yaml)
    batch_size: 10
    workers: 2

compare:
  resamples: 10000
  seed: 0
