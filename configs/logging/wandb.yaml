# Log to Weights & Biases instead of CSV/TensorBoard. Add after the arm's config:
#   scvc fit --config configs/method.yaml --config configs/logging/wandb.yaml
# Without a network set WANDB_MODE=offline and sync later with `wandb sync runs/wandb/offline-run-*`.
# The guard panel (guard/covariant_ratio against step, with its 1/(1+4 lambda) reference) is defined by the
# CovariantGuard callback through wandb.define_metric, so it appears on the run's dashboard.
trainer:
  logger:
    - class_path: lightning.pytorch.loggers.WandbLogger
      init_args:
        project: scvc
        save_dir: runs
        log_model: false
