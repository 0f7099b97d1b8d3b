# The LIBERO reference with random shifts (issue 28, item 1): configs/libero/reference.yaml plus a shift of up to
# 4 pixels of each 64 px training image (replicate padding, one integer offset per sample and view, shared by the
# view's current and future image; scvc_lightning.augment.RandomShift), the augmentation of image-based imitation
# policies. Validation, the guard and the policy see the rendered images. Measured against the plain reference on
# the same seeds and initial states in docs/results.md ("LIBERO scenes").
#   OMP_NUM_THREADS=1 scvc fit --config configs/method.yaml --config configs/libero/model.yaml \
#       --config configs/libero/reference.yaml --config configs/libero/reference_shift.yaml
trainer:
  max_steps: 10000
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args: {save_dir: runs, name: libero_reference_shift}
model:
  use_stored_latents: false
  augmentation:
    class_path: scvc_lightning.augment.RandomShift
    init_args: {pad: 4}
