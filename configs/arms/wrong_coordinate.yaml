# The wrong-coordinate ablation: consistency also on the covariant future scene, which ghosts it toward
# 1/(1+4 lambda) (Proposition 2). An overlay on the method:
#   scvc fit --config configs/method.yaml --config configs/arms/wrong_coordinate.yaml
model:
  frames: invariant_and_covariant
