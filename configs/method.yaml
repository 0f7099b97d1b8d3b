# SCVC, the method arm (paper Eq. (1)): consistency on the invariant frames only, lambda 2.0 ramped over 2% of
# steps, one shared (sigma, n) per pair, matched same-state pairs. Trains the reference denoiser on the shipped
# shards on CPU in a few minutes:  scvc fit --config configs/method.yaml
# The other arms are overlays that change only `# arm` lines (the run name follows them), e.g.
#   scvc fit --config configs/method.yaml --config configs/arms/control.yaml
# with control, wrong_coordinate, independent_noise or derangement (configs/arms/).
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 300
  log_every_n_steps: 10
  val_check_interval: 100
  check_val_every_n_epoch: null
  gradient_clip_val: 1.0
  default_root_dir: runs
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: ${model.frames}-${model.noise}-${model.pairing}-lambda${model.lambda_cv}
    - class_path: lightning.pytorch.loggers.TensorBoardLogger
      init_args:
        save_dir: runs
        name: ${model.frames}-${model.noise}-${model.pairing}-lambda${model.lambda_cv}
  callbacks:
    - class_path: scvc_lightning.callbacks.WarmupEMA
      init_args:
        decay: 0.995
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        every_n_train_steps: 100
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: scvc_lightning.callbacks.CovariantGuard
model:
  block_spec: cosmos_scene_only
  lambda_cv: 2.0          # arm
  ramp_fraction: 0.02     # arm
  frames: invariant       # arm
  noise: shared           # arm
  pairing: matched        # arm
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.0003
      weight_decay: 0.01
      foreach: true       # one kernel per step for all parameters: 0.97 of the step time on 2 CPU cores, the same
                          # parameters to float rounding (docs/benchmarks.md, tests/test_step_equivalence.py);
                          # fused (0.95) would refuse trainer.gradient_clip_val under bf16-mixed (configs/scale)
  denoiser:
    class_path: scvc_lightning.denoisers.ReferenceDenoiser
    init_args:
      num_frames: 7
      frame_channels: 192
      frame_height: 8
      frame_width: 8
      patch_size: 4
      dim: 128
      depth: 4
      num_heads: 4
data:
  shards: shards
  batch_size: 16
  num_workers: 1
  shuffle_buffer: 256
