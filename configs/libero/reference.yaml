# The LIBERO reference policy (issue 20): one single-view multi-task policy for the six base tasks of
# configs/libero/demos.yaml, conditioned on the task's instruction (configs/libero/model.yaml). Overlays on the
# method config, as the Lift reference:
#   scvc demos --config configs/libero/demos.yaml --workers 2
#   scvc render --config configs/libero/render.yaml --workers 2
#   OMP_NUM_THREADS=1 scvc fit --config configs/method.yaml --config configs/libero/model.yaml --config configs/libero/reference.yaml
# The curve of success against step and what limits it: docs/results.md ("LIBERO scenes").
trainer:
  max_steps: 30000
  val_check_interval: 2500
  limit_val_batches: 8
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: libero_reference}
  callbacks:
    - class_path: scvc_lightning.callbacks.WarmupEMA
      init_args: {decay: 0.999}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, every_n_train_steps: 2500, save_top_k: -1}
model:
  lambda_cv: 0.0
  single_view: true
data:
  batch_size: 32
  num_workers: 1
