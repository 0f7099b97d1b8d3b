# Same-state pairs from the scripted LIBERO demonstrations (configs/libero/demos.yaml; issue 20), rendered in the
# LIBERO-Plus environments at 64 px (128 px: render.image_size 128 and the denoiser's frame size), under the carve's
# training cameras; held-out pairs from held-out demos under held-out cameras; rollout rows from the LIBERO expert
# with noise, as for Lift. The leak guard runs before any training shard is written.
#   scvc demos --config configs/libero/demos.yaml --workers 2
#   scvc render --config configs/libero/render.yaml --workers 2
seed: 0
libero_demos:
  - data/libero_demos/libero_object/pick_up_the_chocolate_pudding_and_place_it_in_the_basket_demo.hdf5
  - data/libero_demos/libero_object/pick_up_the_ketchup_and_place_it_in_the_basket_demo.hdf5
  - data/libero_demos/libero_object/pick_up_the_tomato_sauce_and_place_it_in_the_basket_demo.hdf5
  - data/libero_demos/libero_object/pick_up_the_milk_and_place_it_in_the_basket_demo.hdf5
  - data/libero_demos/libero_spatial/pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate_demo.hdf5
  - data/libero_demos/libero_spatial/pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate_demo.hdf5
output_dir: data/libero_pairs
work_dir: data/libero_pairs_work

render:
  image_size: 64
  wrist: false                    # scene-only layout (the paper's mechanism experiments are scene-only)

episodes:
  num_train: 50                   # demos 0..49 of each file -> training pairs
  num_heldout: 5                  # demos 50..54 -> held-out pairs (validation action metric, guard)
  num_rollout: 10                 # noisy-expert rollouts per task -> single-view rows (actions as conditioning)
  rollout_noise_std: 0.2
  max_steps: 400
  num_hold_steps: 5

pairs:
  chunk: 16
  per_episode: 40                 # timesteps per demo (mean demo length 158-211 steps per task, docs/results.md)
  rollout_per_episode: 10
  episodes_per_shard: 5

cameras:
  carve: configs/protocol/carve.yaml
  jitter: 0.5
  heldout_which: heldout
