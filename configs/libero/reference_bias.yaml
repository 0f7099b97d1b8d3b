# The LIBERO reference with the instruction on every token (issue 20): configs/libero/reference.yaml plus
# instruction_bias, a learned per-instruction vector added to every frame token as the noise level is, beside the
# one instruction token. The two libero_spatial tasks share a scene with two black bowls and differ only in the
# instruction; the plain reference moved the wrong bowl (docs/results.md, "LIBERO scenes"). Measured at step 5,000,
# nominal, 60 episodes: seed 0 7 against the plain reference's 21, seed 1 11 against 8; not resolved by two seeds
# (the seed moves the plain recipe more than the option does). An ablation, not a default.
#   OMP_NUM_THREADS=1 scvc fit --config configs/method.yaml --config configs/libero/model.yaml \
#       --config configs/libero/reference.yaml --config configs/libero/reference_bias.yaml
trainer:
  max_steps: 10000
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: libero_reference_bias}
model:
  denoiser:
    init_args:
      instruction_bias: true
