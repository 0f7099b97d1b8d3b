# The LIBERO reference with random shifts (issue 28, item 1): configs/libero/reference.yaml plus a shift of up to
# 4 pixels of each 64 px training image (replicate padding, one integer offset per sample and view, shared by the
# view's current and future image; scvc_lightning.augment.RandomShift), the augmentation of image-based imitation
# policies. Validation, the guard and the policy see the rendered images. Measured at step 10,000, nominal, states
# 0-9 of the six tasks (60 episodes): seed 0 12 against the plain reference's 22, seed 1 10; it lowers the action
# error under held-out cameras and raises it at the nominal one (docs/results.md, "Levers of the LIBERO
# reference"). An ablation, not a default.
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
