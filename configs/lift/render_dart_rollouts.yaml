# The positive-control dataset with ten times the rollouts (issue 19, the authors' recipe): the same 200 DART demos,
# 20 held-out demos and the first 20 noisy-expert rollouts as configs/lift/render_dart.yaml, plus 180 more
# rollouts, so that half of every batch of 16 can be single-view rollout rows (data.rollout_fraction: 0.5) without
# cycling a few hundred rows a hundred times.
#   scvc render --config configs/lift/render_dart_rollouts.yaml --workers 2
seed: 0
tasks: [Lift]
output_dir: data/lift_dart_rollouts           # relative to the working directory
work_dir: data/lift_dart_rollouts_work        # episodes (.npz) and per-shard manifest parts

render:
  image_size: 64
  msaa: false
  reflections: false
  wrist: false

episodes:
  num_train: 200                     # demo episodes 0..199 -> training pairs
  num_heldout: 20                    # demo episodes 200..219 -> held-out pairs (validation action metric, guard)
  num_rollout: 200                   # noisy-expert episodes -> single-view rows: enough for half of every batch
  rollout_noise_std: 0.2
  demo_noise_std: 0.1                # DART: executed action = intended + N(0, 0.1^2); the label is the intended one
  max_steps: 200
  num_hold_steps: 5

pairs:
  chunk: 16                          # K
  per_episode: 64                    # timesteps per demo episode: every step of a ~40-step Lift demo
  rollout_per_episode: 10
  episodes_per_shard: 10

cameras:
  carve: configs/protocol/carve.yaml
  jitter: 0.5
  heldout_which: heldout
