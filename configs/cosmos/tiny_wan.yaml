# Additive config over configs/cosmos/tiny.yaml: the tiny, randomly initialised Wan VAE (diffusers'
# AutoencoderKLWan) as the frame codec, 16-channel latent frames at 1/8 of the image size, each image repeated 4
# times into its latent frame (docs/cosmos.md). Running the VAE at every step is slow on CPU, so store the latents
# in the shards once and train on them:
#   scvc render --config configs/render.yaml --latents configs/cosmos/tiny_wan.yaml
#   scvc fit --config configs/method.yaml --config configs/cosmos/tiny.yaml --config configs/cosmos/tiny_wan.yaml
model:
  codec:
    class_path: scvc_lightning.wan.WanVAECodec
    init_args:
      seed: 0
  denoiser:
    init_args:
      frame_channels: 16
