# The independent-noise ablation: a second (sigma, n) for the perturbed branch (Proposition 3). An overlay on the
# method:  scvc fit --config configs/method.yaml --config configs/arms/independent_noise.yaml
model:
  noise: independent
