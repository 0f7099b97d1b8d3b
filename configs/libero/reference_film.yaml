# The LIBERO reference with FiLM from the instruction (issue 28, item 1): configs/libero/reference.yaml plus
# text_film, the instruction's learned token scaling and shifting the residual stream before every transformer
# block (learned from zero: the run starts as the plain reference). The two libero_spatial tasks share a scene and
# differ only in the instruction; the plain reference moves the wrong bowl (docs/results.md, "LIBERO scenes").
# Measured at step 10,000, nominal, states 0-9 of the six tasks (60 episodes): seed 0 19 against the plain
# reference's 22, seed 1 18; it solves more of the two shared-scene tasks (16 of 40 over both seeds, the plain
# seed 0 2 of 20) and fewer of the four others (docs/results.md, "Levers of the LIBERO reference"). An ablation,
# not a default.
#   OMP_NUM_THREADS=1 scvc fit --config configs/method.yaml --config configs/libero/model.yaml \
#       --config configs/libero/reference.yaml --config configs/libero/reference_film.yaml
trainer:
  max_steps: 10000
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: libero_reference_film}
model:
  denoiser:
    init_args:
      text_film: true
