# Same-state pairs from LIBERO demonstration files (robomimic HDF5; docs/liberoplus.md says where to get them),
# rendered in the LIBERO-Plus environments (liberoplus extra) in LIBERO's image orientation, with the wrist camera
# for the 9-frame layout. Tasks come from the files; everything else works as configs/render.yaml.
#   scvc render --config configs/render_libero.yaml [--workers 2] [--shard-index I --num-shards N]
seed: 0
libero_demos:                     # one file per task, e.g. every file of a suite
  - datasets/libero_goal/put_the_bowl_on_top_of_the_cabinet_demo.hdf5
output_dir: shards_libero
work_dir: outputs/render_libero

render:
  image_size: 64
  wrist: true                     # eye-in-hand images: cosmos_wrist (9-frame) training

episodes:
  num_train: 45                   # demos 0..44 of each file -> training pairs
  num_heldout: 5                  # demos 45..49 -> held-out pairs (guard)
  num_rollout: 0                  # LIBERO tasks have no scripted expert

pairs:
  chunk: 16
  per_episode: 20
  episodes_per_shard: 5

cameras:
  carve: configs/protocol/carve.yaml
  jitter: 0.5
  heldout_which: heldout
