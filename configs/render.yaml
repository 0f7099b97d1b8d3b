# The default shipped dataset: `scvc render --config configs/render.yaml --workers 2` builds shards/ from scratch
# (scripted Lift episodes under outputs/render/, then same-state pair shards + index.json + manifest.jsonl).
# Sized for a few-minute CPU training run and the 25 MB repository budget: 600 training pairs, 100 single-view
# rollout rows and 100 held-out pairs, at ~29 kB per pair (four 64 px PNGs plus tar headers).
seed: 0
tasks: [Lift]
output_dir: shards
work_dir: outputs/render          # episodes (.npz) and per-shard manifest parts; not shipped

render:
  image_size: 64
  msaa: false                     # MSAA and reflections each roughly halve the CPU frame rate (method-notes)
  reflections: false
  wrist: false                    # true adds eye-in-hand images for the 9-frame layout

episodes:
  num_train: 30                   # demo episodes 0..29 -> training pairs
  num_heldout: 5                  # demo episodes 30..34 -> held-out pairs (guard), never trained on
  num_rollout: 10                 # noisy-expert episodes -> single-view training rows
  rollout_noise_std: 0.2          # per arm action dim, in action units
  max_steps: 200
  num_hold_steps: 5

pairs:
  chunk: 16                       # K
  per_episode: 20                 # timesteps per demo episode (Lift demos run ~40 steps)
  rollout_per_episode: 10
  episodes_per_shard: 5           # 6 training shards (~115 samples each) + 1 held-out shard

cameras:
  carve: configs/protocol/carve.yaml   # training cameras: official-marginal density minus held-out regions
  jitter: 0.5
  heldout_which: heldout               # held-out pairs use official cameras the carve does not train
