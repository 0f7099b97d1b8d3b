# The scene-only reference of the paper (Sec. V-C): the released checkpoint post-trained on nominal LIBERO data in
# the 7-frame scene-only layout the paper derives from the release's 9 frames (the wrist frames dropped), one view,
# no consistency term. Add after configs/method.yaml and configs/cosmos/policy_libero.yaml:
#   COSMOS_PREDICT2=... scvc fit --config configs/method.yaml --config configs/cosmos/policy_libero.yaml \
#       --config configs/cosmos/policy_libero_reference.yaml
# Both arms start from its last checkpoint (configs/cosmos/policy_libero_arm.yaml).
trainer:
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: cosmos_libero_reference
model:
  block_spec: cosmos_scene_only
  lambda_cv: 0.0
  single_view: true
data:
  include_wrist: false
