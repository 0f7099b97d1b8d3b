# The held-out viewpoint experiment (paper Sec. V-C, Table II), sized for a 2-core CPU machine (41 min measured;
# at most three): render the carved manifest and held-out pairs, train the nominal single-view reference, train
# the control (lambda 0) and the method (lambda 2) from it on the identical manifest, evaluate both on every
# bucket with matched seeds, paired task bootstrap, report.
#   scvc experiment run configs/experiment/heldout.yaml --out runs/experiment_heldout
# Sizing (measured on the smoke run, docs/experiment.md): training dominates at ~1-3 s per batch-16 step on two
# shared cores; a failing 150-step Lift episode costs ~3 s. Lift only: a second task (Stack, PickPlaceCan) would
# double rendering and evaluation and its expert episodes are 4x longer. Paths are relative to this file.
seed: 0
official_tasks: null            # null = the packaged copy of LIBERO-Plus's task_classification.json

render:
  base: ../render.yaml
  workers: 2
  settings:                     # deep-merged into the base render config
    tasks: [Lift]
    episodes: {num_train: 24, num_heldout: 4, num_rollout: 8, max_steps: 200}
    pairs: {per_episode: 20, rollout_per_episode: 10, episodes_per_shard: 4}   # 480 pairs + 80 rows; 80 held out
    cameras: {carve: ../protocol/carve.yaml}

train:
  base: ../method.yaml          # every fit: scvc fit --config base [--config overlay ...]
  reference: ../arms/control.yaml  # overlay on base; run with model.single_view true: nominal view only
  control: ../arms/control.yaml
  method: null                  # the base alone
  reference_steps: 200
  arm_steps: 200                # the same budget for both arms
  batch_size: 16
  val_every: 50                 # validation + covariant guard: 4 points per run on the dashboard
  checkpoint_every: 50
  limit_val_batches: 3          # 48 held-out pairs for val/loss
  guard_max_batches: 3          # ... and for the guard
  ema_decay: 0.99               # a ~100-step horizon for a 200-step run (the shipped 0.995 suits 300+)
  num_workers: 0

eval:
  base: ../eval.yaml
  settings:
    buckets: all                # nominal + the 12 carve buckets
    tuples_per_bucket: 2
    trials: 5
    max_steps: {Lift: 150}
    workers: 2

compare:
  resamples: 10000
  seed: 0
