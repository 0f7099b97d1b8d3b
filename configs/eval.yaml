# Closed-loop bucketed evaluation (paper Sec. V-C): the pre-registered primary endpoints (C2 azimuth
# interpolation and extrapolation) plus the nominal camera for in-distribution competence, 10 trials per
# (task, camera) cell as in the paper's bucketed comparisons (LIBERO-Plus itself runs 1 trial per variant).
#   scvc eval --config configs/eval.yaml --ckpt checkpoints/lift_reference.ckpt --out evals/reference
# Keys not listed keep the defaults documented in scvc_lightning.evaluation.config.EvalConfig.
tasks: [Lift]
buckets: [nominal, c2_azimuth/interp, c2_azimuth/extrap]
tuples_per_bucket: 5          # official camera tuples per bucket, spread over its range; null = all of them
official_tasks: null          # LIBERO-Plus task_classification.json; null = the packaged copy
trials: 10
seed: 0                       # initial states: identical for every camera and every checkpoint (paired arms)
# 20 Hz control steps; the Lift expert needs ~34 (its demos in shards/manifest.jsonl: 36-43 steps with 5 hold steps)
max_steps: {Lift: 150, Stack: 300, PickPlaceCan: 300}
num_execute_steps: null       # open-loop actions per chunk; null = the full chunk (K = 16)
weights: ema                  # ema | current
mask: null                    # masking audit (Sec. VI-B): scene | wrist
fill: black                   # black | gray | noise
workers: 1
batch_size: 8                 # episodes per worker in lock-step, one batched sampler call per replanning step
videos: 0
