# The recipe of the SCVC authors' reference implementation (issue 19), as an overlay on configs/method.yaml:
# lambda 0.1 ramped over 10% of training, AdamW (weight decay 0.1, betas 0.9 / 0.99) at the paper's arm rate 5e-5
# warmed up linearly from zero over 1,000 steps, every batch half demo pairs and half single-view rollout rows
# (render enough rollouts: configs/lift/render_dart_rollouts.yaml), and photometric augmentation drawn
# independently for each view. Their sweep also ran lambda 0.5 and 2.0 with a 2% ramp.
#   scvc fit --config configs/method.yaml --config configs/recipes/authors.yaml
model:
  lambda_cv: 0.1
  ramp_fraction: 0.1
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.00005
      weight_decay: 0.1
      betas: [0.9, 0.99]
  scheduler:
    class_path: scvc_lightning.schedules.WarmupSchedule
    init_args:
      warmup_steps: 1000
      decay: constant
  augmentation:
    class_path: scvc_lightning.augment.PhotometricAugmentation
data:
  rollout_fraction: 0.5
