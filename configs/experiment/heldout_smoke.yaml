# The held-out viewpoint experiment at smoke size: every stage of configs/experiment/heldout.yaml, each as small
# as it can be while still producing a complete, well-formed report (CI: tests/test_experiment.py, a few minutes
# on 2 CPU cores). Its numbers mean nothing; it checks the wiring.
#   scvc experiment run configs/experiment/heldout_smoke.yaml --out runs/experiment_smoke
# Paths are relative to this file.
seed: 0
official_tasks: null            # null = the packaged copy of LIBERO-Plus's task_classification.json

render:
  base: ../render.yaml
  workers: 2
  settings:                     # deep-merged into the base render config
    tasks: [Lift]
    episodes: {num_train: 2, num_heldout: 1, num_rollout: 0, max_steps: 120}
    pairs: {per_episode: 6, episodes_per_shard: 1}
    cameras: {carve: ../protocol/carve.yaml}

train:
  base: ../method.yaml          # every fit: scvc fit --config base [--config overlay ...]
  reference: ../arms/control.yaml  # overlay on base; run with model.single_view true: nominal view only
  control: ../arms/control.yaml
  method: null                  # the base alone
  reference_steps: 4
  arm_steps: 4
  batch_size: 4
  val_every: 2                  # validation + covariant guard every 2 steps
  checkpoint_every: 2
  ema_decay: 0.9
  num_workers: 0

eval:
  base: ../eval.yaml
  settings:
    buckets: all                # nominal + the 12 carve buckets
    tuples_per_bucket: 1
    trials: 1
    max_steps: {Lift: 16}       # one action chunk
    num_sample_steps: 2
    workers: 2

compare:
  resamples: 200
  seed: 0
