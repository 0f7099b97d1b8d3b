# The released Cosmos Policy LIBERO checkpoint itself on the LIBERO-Plus camera track, with the wrist-dominance
# audit (paper Sec. VI-B): the first thing to run once the released files are there (docs/cosmos.md, step 3).
#   scvc eval --config configs/cosmos/eval_released.yaml --ckpt models/cosmos_policy_libero.ckpt --out evals/released
#   ... --mask scene --out evals/released_mask_scene      # the scene camera blanked
#   ... --mask wrist --out evals/released_mask_wrist      # the wrist camera blanked
# As configs/cosmos/eval_liberoplus.yaml, plus the test-time centre crop of a model trained with the release's
# random crops (trained_with_image_aug True: 90 % of the area).
benchmark: liberoplus
suites: [libero_spatial, libero_object, libero_goal, libero_10]
buckets: all
tuples_per_bucket: null
trials: 1
seed: 0
max_steps: {libero_spatial: 220, libero_object: 280, libero_goal: 300, libero_10: 520}
num_wait_steps: 10
num_execute_steps: 16
num_sample_steps: 5
text_cache: text/libero_t5.safetensors
image_orientation: upright
image_source_size: 256
jpeg_quality: 95
center_crop: 0.9
proprio_layout: cosmos_policy
weights: current                 # one set of weights (the converter's choice, scvc_conversion.json): "single"
workers: 1
videos: 0
