# A Cosmos Policy checkpoint (the reference or an arm of configs/cosmos/policy_libero.yaml) on the LIBERO-Plus camera
# track with the released evaluation's conventions (NVlabs/cosmos-policy experiments/robot/libero/run_libero_eval.py
# and cosmos_utils.py; docs/cosmos.md):
#   scvc eval --config configs/cosmos/eval_liberoplus.yaml --ckpt runs/.../last.ckpt --out evals/cosmos_method
benchmark: liberoplus
suites: [libero_spatial, libero_object, libero_goal, libero_10]
buckets: all
tuples_per_bucket: null
trials: 1
seed: 0
max_steps: {libero_spatial: 220, libero_object: 280, libero_goal: 300, libero_10: 520}   # TASK_MAX_STEPS
num_wait_steps: 10                # NUM_STEPS_WAIT
num_execute_steps: 16             # num_open_loop_steps 16 of chunk_size 16
num_sample_steps: 5               # num_denoising_steps_action 5 (the checkpoint's sigma range 4..80)
text_cache: text/libero_t5.safetensors
image_orientation: upright        # flip_images True: np.flipud of the read-out
image_source_size: 256            # env_img_res 256, resized to the checkpoint's 224
jpeg_quality: 95                  # use_jpeg_compression True, quality 95
proprio_layout: cosmos_policy     # gripper qpos, eef position, eef quaternion (prepare_observation)
weights: ema
workers: 1
videos: 0
