# The positive-control dataset (docs/results.md, "Positive control"): 200 scripted Lift demos with DART noise
# (each executed arm action perturbed, N(0, 0.1^2) per dimension, the intended action kept as the label), 20
# held-out demos and 20 noisy-expert rollouts, 64 px: 8,465 training rows and 836 held-out pairs, 263 MB. With 2
# workers on 2 shared CPU cores it rendered in 5 min 51 s at commit b522a5a (load not recorded; docs/results.md, "The
# shipped reference policy") and in 15.8 min the first time, at ab5774f, at load 2-5 ("Positive control").
#   scvc render --config configs/lift/render_dart.yaml --workers 2
seed: 0
tasks: [Lift]
output_dir: data/lift_dart           # relative to the working directory
work_dir: data/lift_dart_work        # episodes (.npz) and per-shard manifest parts

render:
  image_size: 64
  msaa: false
  reflections: false
  wrist: false

episodes:
  num_train: 200                     # demo episodes 0..199 -> training pairs
  num_heldout: 20                    # demo episodes 200..219 -> held-out pairs (validation action metric, guard)
  num_rollout: 20                    # noisy-expert episodes -> single-view rows (actions as conditioning)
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
