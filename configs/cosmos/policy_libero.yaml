# The paper's post-training recipe of the released Cosmos Policy LIBERO checkpoint (Sec. VI-A): start from the
# converted checkpoint, bf16, FSDP per transformer block, gradient checkpointing, EMA, AdamW at 5e-5 with warm-up,
# effective batch 720 (8 GPUs x 30 x 3 accumulated), 10,000 steps, on the pairs of configs/cosmos/render_libero.yaml
# with the instructions' T5 embeddings and the released action / proprio statistics. Add after configs/method.yaml,
# then the scene-only reference or an arm overlay:
#   COSMOS_PREDICT2=/models/Cosmos-Predict2-2B-Video2World scvc fit --config configs/method.yaml \
#       --config configs/cosmos/policy_libero.yaml --config configs/cosmos/policy_libero_reference.yaml
#   ... --config configs/cosmos/policy_libero.yaml --config configs/cosmos/policy_libero_arm.yaml [--config configs/arms/control.yaml]
# Inputs (docs/cosmos.md, in order): models/cosmos_policy_libero (scvc convert cosmos-policy), text/libero_t5.safetensors
# (scvc embed), Cosmos-Policy-LIBERO-Predict2-2B/libero_dataset_statistics.json (the release), the Wan 2.1 VAE of a
# diffusers Predict2 directory in COSMOS_PREDICT2. Memory and time per step: an estimate, python -m
# scvc_lightning.cosmos_estimate (never measured here: no GPU). Nothing is downloaded by the package.
trainer:
  accelerator: gpu
  devices: 8
  precision: bf16-mixed
  max_steps: 10000
  accumulate_grad_batches: 3        # 8 devices x data.batch_size 30 x 3 = effective batch 720
  gradient_clip_val: 1.0
  val_check_interval: 1000
  limit_val_batches: 4
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: cosmos-libero-${model.frames}-${model.noise}-${model.pairing}-lambda${model.lambda_cv}
  strategy:
    class_path: lightning.pytorch.strategies.FSDPStrategy
    init_args:
      sharding_strategy: FULL_SHARD
      auto_wrap_policy:             # one FSDP unit per transformer block of the 28
        - diffusers.models.transformers.transformer_cosmos.CosmosTransformerBlock
      state_dict_type: full         # one checkpoint file, loadable with weights_only=True
  callbacks:
    - class_path: scvc_lightning.callbacks.WarmupEMA
      init_args:
        decay: 0.999                # the paper's arms use EMA; the released LIBERO config trained with EMA off
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        every_n_train_steps: 1000
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: scvc_lightning.callbacks.CovariantGuard
model:
  block_spec: cosmos_wrist          # the release's 9 frames (the reference overlay takes the 7 scene-only ones)
  num_sample_steps: 5               # num_denoising_steps_action 5
  sample_sigma_min: 4.0             # the inference config's HybridEDMSDE sigma_min 4, sigma_max 80
  sample_sigma_max: 80.0
  sampler: euler                    # the release: 4 second-order Adams-Bashforth steps + a clean step (docs)
  val_action_batches: 2
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.00005
      weight_decay: 0.1
      betas: [0.9, 0.99]
  scheduler:
    class_path: scvc_lightning.schedules.WarmupSchedule
    init_args:
      warmup_steps: 1000
      decay: constant
  codec:
    class_path: scvc_lightning.wan.WanVAECodec
    init_args:
      pretrained: ${oc.env:COSMOS_PREDICT2}
      subfolder: vae
      local_files_only: true
  denoiser:
    class_path: scvc_lightning.denoisers.CosmosPredict2Denoiser
    init_args:
      frame_channels: null          # the converted transformer's (16, the Wan VAE's latent channels)
      pretrained: models/cosmos_policy_libero   # scvc convert cosmos-policy ... --out models/cosmos_policy_libero
      subfolder: null
      local_files_only: true
      fps: null                     # trained with RoPE FPS modulation off (rope_enable_fps_modulation False)
      missing_text: error           # the T5 embeddings come from data.text_cache
      gradient_checkpointing: true  # recompute each block in the backward pass
      preconditioning:
        class_path: scvc_lightning.preconditioning.RectifiedFlowPreconditioning
data:
  shards: data/cosmos_libero_pairs
  batch_size: 30                    # per device, the release's local batch
  heldout_batch_size: 8
  num_workers: 8
  shuffle_buffer: 2000
  include_wrist: true
  text_cache: text/libero_t5.safetensors
  normalization: Cosmos-Policy-LIBERO-Predict2-2B/libero_dataset_statistics.json
