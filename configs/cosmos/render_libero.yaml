# Same-state pairs from the LIBERO-Cosmos-Policy demonstrations (the release's LIBERO demos regenerated at 256 px:
# `hf download nvidia/LIBERO-Cosmos-Policy --repo-type dataset --local-dir LIBERO-Cosmos-Policy`, docs/cosmos.md),
# rendered in the LIBERO-Plus environments with Cosmos Policy's image convention, for the scene-only reference
# and both arms of configs/cosmos/policy_libero.yaml:
#   scvc render --config configs/cosmos/render_libero.yaml --workers 8 [--shard-index I --num-shards N]
# Each setting below is the release's (NVlabs/cosmos-policy; the file each comes from is in docs/cosmos.md).
seed: 0
libero_demos:                     # one file per task, <task>_demo.hdf5 (the LIBERO-Cosmos-Policy layout); a pattern
  - LIBERO-Cosmos-Policy/success_only/*/*_demo.hdf5
output_dir: data/cosmos_libero_pairs
work_dir: data/cosmos_libero_pairs_work

render:
  image_size: 224                 # the model's images: COSMOS_IMAGE_SIZE
  source_size: 256                # rendered at 256 px (IMAGE_RESOLUTION / env_img_res), resized to 224 (PIL)
  orientation: upright            # the release's np.flipud of the GL read-out (flip_images True)
  jpeg_quality: 95                # the demonstrations' JPEG bytes (jpeg_encode_image(frame, quality=95))
  wrist: true                     # eye-in-hand images: the 9-frame layout (the scene-only reference ignores them)
  proprio: cosmos_policy          # robot_states: gripper qpos (2), eef position (3), eef quaternion x-y-z-w (4)

episodes:
  num_train: 40                   # demos 0..39 of each file -> training pairs (a file keeps its successful replays)
  num_heldout: 4                  # demos 40..43 -> held-out pairs (validation action metric, covariant guard)
  num_rollout: 0                  # the LIBERO scripted expert covers pick-and-place tasks only

pairs:
  chunk: 16                       # NUM_ACTIONS_CHUNK = 16; the future frame is t + 16 (clamped to the episode)
  per_episode: 40
  episodes_per_shard: 5

cameras:
  carve: configs/protocol/carve.yaml
  jitter: 0.5
  heldout_which: heldout
