# Additive config: Cosmos3 with native action tokens (diffusers' Cosmos3OmniTransformer, action_gen, the cosmos
# extra), tiny and randomly initialised, on the cosmos3_policy block spec: the video latents (current scene clean,
# future scene covariant) and the action chunk (16 x 7) as an invariant block of its own, beside the video instead of
# injected into a frame. Flow matching as Cosmos3's pipeline runs it (rectified flow in sigma), over the default
# space-to-depth codec (64 x 64 images -> 192 x 8 x 8 latent frames). Trains on CPU on the shipped shards (CI runs it):
#   scvc fit --config configs/method.yaml --config configs/cosmos3/tiny.yaml
# Compose with an arm overlay (configs/arms/*.yaml) like any other backbone. Nothing is read or downloaded: the
# weights are drawn from `seed`, instructions are hashed words (a pretrained model takes its tokenizer: nano.yaml).
model:
  block_spec: cosmos3_policy
  denoiser:
    class_path: scvc_lightning.denoisers.Cosmos3Denoiser
    init_args:
      frame_channels: 192
      domain_id: 5                  # libero's action projections
      fps: 20.0                     # robosuite's control frequency: one action token per control step
      gradient_checkpointing: false
      preconditioning:
        class_path: scvc_lightning.preconditioning.RectifiedFlowPreconditioning
      seed: 0
