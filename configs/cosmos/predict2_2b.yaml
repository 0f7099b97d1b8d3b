# Additive config: Cosmos-Predict2-2B (Video2World) as the denoiser and its Wan 2.1 VAE as the codec, loaded with
# diffusers' from_pretrained from the directory (or hub id) in the environment variable COSMOS_PREDICT2, a
# diffusers pipeline layout with transformer/ and vae/ (e.g. a local copy of nvidia/Cosmos-Predict2-2B-Video2World;
# a hub id downloads on your machine, set local_files_only: true to forbid it). Nothing is ever downloaded by the
# package itself. Needs a GPU, precomputed T5 text embeddings in the batch (`text_embeddings`, (B, L, 1024)) and
# images whose sides are multiples of 16:
#   COSMOS_PREDICT2=/models/Cosmos-Predict2-2B-Video2World scvc fit --config configs/method.yaml \
#       --config configs/cosmos/predict2_2b.yaml --config configs/scale/bf16.yaml
# Store the latents in the shards first (scvc render --config ... --latents configs/cosmos/predict2_2b.yaml), so
# training does not run the VAE at every step. Cosmos Policy's training levels (the module's default
# HybridSchedule) and Predict2's rectified-flow parameterisation, as Cosmos Policy post-trains Predict2.
model:
  codec:
    class_path: scvc_lightning.wan.WanVAECodec
    init_args:
      pretrained: ${oc.env:COSMOS_PREDICT2}
      subfolder: vae
      local_files_only: false
  denoiser:
    class_path: scvc_lightning.denoisers.CosmosPredict2Denoiser
    init_args:
      frame_channels: null           # from the pretrained transformer (16, the Wan VAE's)
      pretrained: ${oc.env:COSMOS_PREDICT2}
      subfolder: transformer
      local_files_only: false
      missing_text: error            # Predict2 was trained on T5 embeddings of the prompt: supply them
      gradient_checkpointing: true   # recompute each of the 28 blocks in the backward pass
      fps: 16.0                      # diffusers' pipeline passes 16 (24/16 RoPE rescale); Cosmos Policy's weights
                                     # need null (trained without FPS modulation): configs/cosmos/policy_libero.yaml
      preconditioning:
        class_path: scvc_lightning.preconditioning.RectifiedFlowPreconditioning
