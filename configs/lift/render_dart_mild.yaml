# The mild-camera variant of configs/lift/render_dart.yaml (issue 19, item 9): the same episodes, timesteps and
# held-out pairs, but every training pair's perturbed camera is an azimuth orbit of at most 15 degrees (elevation
# 8 in the azimuth+elevation family), no dolly and no endpoint reorientation: the cameras under which the control's
# two views agree best on the action (docs/results.md, "Where the premise holds better"). The carve, its leak
# guard and the evaluation buckets stay the paper's. The episodes are seeded as render_dart.yaml's, so they can be
# copied from its work_dir instead of recorded again (docs/results.md gives the commands):
#   scvc render --config configs/lift/render_dart_mild.yaml --workers 2
seed: 0
tasks: [Lift]
output_dir: data/lift_dart_mild      # relative to the working directory
work_dir: data/lift_dart_mild_work   # episodes (.npz) and per-shard manifest parts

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
  train_families: [azimuth, azimuth+elevation]   # official proportions of the two, renormalised
  train_max_offset: {azimuth: 15}                # |azimuth| <= 15 degrees
