# Additive config: Cosmos-Predict2's transformer (diffusers' CosmosTransformer3DModel, the cosmos extra), tiny and
# randomly initialised, with Predict2's rectified-flow parameterisation, over the default space-to-depth codec
# (64 x 64 images -> 192 x 8 x 8 latent frames). Trains on CPU on the shipped shards (CI runs it):
#   scvc fit --config configs/method.yaml --config configs/cosmos/tiny.yaml
# Compose with configs/cosmos/tiny_wan.yaml for the tiny Wan VAE codec, configs/scale/bf16.yaml, or an arm config.
# Nothing is read or downloaded: the weights are drawn from `seed`.
model:
  denoiser:
    class_path: scvc_lightning.denoisers.CosmosPredict2Denoiser
    init_args:
      frame_channels: 192
      missing_text: zeros           # the shipped shards carry no text embeddings
      gradient_checkpointing: false # true recomputes each transformer block in the backward pass
      preconditioning:
        class_path: scvc_lightning.preconditioning.RectifiedFlowPreconditioning
      seed: 0
