# The positive control (docs/results.md): a single-view reference policy on the DART Lift shards.
# Overlay on the method config (the model, denoiser and callbacks come from there):
#   scvc render --config configs/lift/render_dart.yaml --workers 2
#   scvc fit --config configs/method.yaml --config configs/lift/reference.yaml
# Threads: on 2 idle cores, torch's 2 threads beside the one loader worker run this step in 0.73 of the time of 1
# thread (141 against 194 ms, `python -m scvc_lightning.benchmarks.step_options`, docs/benchmarks.md); on cores
# shared with other jobs the second thread competes, and OMP_NUM_THREADS=1 is faster. The shipped
# checkpoints/lift_reference.ckpt was trained with OMP_NUM_THREADS=1: its bytes are reproduced only with that
# (another thread count sums in another order, checkpoints/README.md).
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
