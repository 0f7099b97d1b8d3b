# Additive config: Cosmos3-Nano's transformer with its action heads as the denoiser, loaded with diffusers'
# from_pretrained from the local directory in the environment variable COSMOS3_NANO: a diffusers pipeline layout with
# transformer/ and text_tokenizer/ (e.g. a local copy of nvidia/Cosmos3-Nano, or a policy post-trained from it).
# Nothing downloads (local_files_only). What it needs (docs/cosmos3.md):
#   - a GPU: about 15 B parameters (diffusers' default Cosmos3OmniTransformer configuration counts 15.2 B with
#     action_dim 64), so ESTIMATED, not measured: 30 GB for the bf16 weights alone, about 16 bytes per trained
#     parameter with AdamW under bf16-mixed (about 240 GB for all of them: FSDP over 4 or more 80 GB GPUs,
#     configs/scale/fsdp.yaml), plus activations;
#   - the Wan 2.2 VAE's latents (48 channels, 16 x spatial): set model.codec to a codec that makes them. The package's
#     WanVAECodec wraps the Wan 2.1 VAE and refuses Wan 2.2's, so this config does not set one; with the default
#     space-to-depth codec the denoiser refuses the latent channels, naming them.
#   COSMOS3_NANO=/models/Cosmos3-Nano scvc fit --config configs/method.yaml --config configs/cosmos3/nano.yaml \
#       --config configs/scale/bf16.yaml --config YOUR_CODEC.yaml
model:
  block_spec: cosmos3_policy
  denoiser:
    class_path: scvc_lightning.denoisers.Cosmos3Denoiser
    init_args:
      frame_channels: null          # from the pretrained transformer (latent_channel, 48)
      pretrained: ${oc.env:COSMOS3_NANO}
      subfolder: transformer
      tokenizer: ${oc.env:COSMOS3_NANO}/text_tokenizer
      local_files_only: true
      domain_id: 5                  # libero; 8 is DROID (Cosmos3-Nano-Policy-DROID)
      fps: 20.0
      view_point: third_person_view
      gradient_checkpointing: true  # recompute each of the decoder layers in the backward pass
      preconditioning:
        class_path: scvc_lightning.preconditioning.RectifiedFlowPreconditioning
