# The LIBERO reference with FiLM from the instruction (issue 28, item 1): configs/libero/reference.yaml plus
# text_film, the instruction's learned token scaling and shifting the residual stream before every transformer
# block (learned from zero: the run starts as the plain reference). The two libero_spatial tasks share a scene and
# differ only in the instruction; the plain reference moves the wrong bowl (docs/results.md, "LIBERO scenes").
# Measured against the plain reference on the same seeds and initial states in docs/results.md.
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
