# The shuffled-state control: the perturbed branch is deranged among the batch's demo pairs. An overlay on the
# method:  scvc fit --config configs/method.yaml --config configs/arms/derangement.yaml
model:
  pairing: derangement
