# The positive control (docs/results.md): a single-view reference policy on the DART Lift shards.
# Overlay on the method config (the model, denoiser and callbacks come from there):
#   scvc render --config configs/lift/render_dart.yaml --workers 2
#   OMP_NUM_THREADS=1 scvc fit --config configs/method.yaml --config configs/lift/reference.yaml
# OMP_NUM_THREADS=1 because on a 2-core machine shared with the loader worker, torch's second thread spins and
# slows the step several-fold (measured, docs/results.md).
trainer:
  max_steps: 8000
  val_check_interval: 500
  limit_val_batches: 8
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: lift_reference}
  callbacks:
    - class_path: scvc_lightning.callbacks.WarmupEMA
      init_args: {decay: 0.999}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, every_n_train_steps: 500, save_top_k: -1}
model:
  lambda_cv: 0.0
  single_view: true
  denoiser:
    init_args:
      vector_sigma_data: 0.05
data:
  shards: data/lift_dart
  batch_size: 32
  num_workers: 1
  shuffle_buffer: 1000
