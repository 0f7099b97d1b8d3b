# An arm of the paper's comparison (Table II), post-trained from the scene-only reference
# (configs/cosmos/policy_libero_reference.yaml) with the weights and statistics of its last checkpoint. With
# configs/method.yaml's lambda 2 this is the method; add configs/arms/control.yaml after it for the control:
#   COSMOS_PREDICT2=... scvc fit --config configs/method.yaml --config configs/cosmos/policy_libero.yaml \
#       --config configs/cosmos/policy_libero_arm.yaml [--config configs/arms/control.yaml]
model:
  block_spec: cosmos_scene_only
  init_weights: runs/cosmos_libero_reference/version_0/checkpoints/last.ckpt
data:
  include_wrist: false
