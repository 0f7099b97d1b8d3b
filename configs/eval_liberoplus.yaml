# Closed-loop evaluation on the real LIBERO-Plus camera track (docs/liberoplus.md; needs the liberoplus extra).
#   scvc eval --config configs/eval_liberoplus.yaml --ckpt runs/.../last.ckpt --out evals/method [--workers 2]
# A SLURM job array runs parts (--shard-index I --num-shards N) and one --merge step writes the run directory.
# Keys not listed keep the defaults documented in scvc_lightning.evaluation.liberoplus.LiberoEvalConfig.
benchmark: liberoplus
suites: [libero_spatial, libero_object, libero_goal, libero_10]
buckets: all                  # nominal (the 40 base tasks) + every carve bucket (the 1,599 camera tasks)
tuples_per_bucket: null       # null = every official task of each bucket
official_tasks: null          # null = the packaged copy of the benchmark's task_classification.json
trials: 1                     # LIBERO-Plus: 1 trial per task (initial state 0); the paper's buckets use 10
seed: 0                       # sampler noise per (task, trial): identical for every camera and checkpoint
max_steps: {libero_spatial: 220, libero_object: 280, libero_goal: 300, libero_10: 520}
num_wait_steps: 10            # LIBERO's no-op steps after each initial state
num_execute_steps: null       # open-loop actions per chunk; null = the full chunk (K = 16)
weights: ema
workers: 1
videos: 0
