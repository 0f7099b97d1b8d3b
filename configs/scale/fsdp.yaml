# Additive config: shard a large denoiser with FSDP, in bf16 mixed precision (see docs/scaling.md).
#   scvc fit --config configs/method.yaml --config configs/scale/fsdp.yaml --trainer.devices 8
# FSDP needs CUDA GPUs (Lightning refuses accelerator=cpu). Each TransformerEncoderLayer of the reference
# denoiser becomes one FSDP unit and is recomputed in the backward pass (activation checkpointing), which is
# what makes a 2B-parameter Cosmos-style backbone fit; swap the layer class for your denoiser's block class.
# Checkpoints are written "full" (one file, loadable with weights_only=True by SCVCModule.load_for_inference);
# use state_dict_type: sharded for very large models and consolidate before evaluation.
trainer:
  accelerator: gpu
  precision: bf16-mixed
  strategy:
    class_path: lightning.pytorch.strategies.FSDPStrategy
    init_args:
      sharding_strategy: FULL_SHARD
      auto_wrap_policy:
        - torch.nn.TransformerEncoderLayer
      activation_checkpointing_policy:
        - torch.nn.TransformerEncoderLayer
      state_dict_type: full
