# Additive config: bf16 mixed precision (autocast; parameters, optimizer state and the EMA stay float32).
#   scvc fit --config configs/method.yaml --config configs/scale/bf16.yaml
# On CUDA (Ampere or newer) this halves activation memory and uses the tensor cores; it also runs on CPU
# (slower there than float32 on most CPUs, useful to check a config before a GPU run). The loss, the
# consistency term and the guard are reduced in float32 by autocast.
trainer:
  precision: bf16-mixed
