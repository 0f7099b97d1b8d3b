# Closed-loop Lift at the nominal camera for the positive control (docs/results.md): 50 episodes, 8 of each
# 16-action chunk executed before replanning (measured better than the full chunk, docs/results.md).
#   scvc eval --config configs/lift/eval_nominal.yaml --ckpt runs/lift_reference/version_0/checkpoints/last.ckpt \
#             --out evals/lift_reference/last
tasks: [Lift]
buckets: [nominal]
trials: 50
seed: 0
max_steps: {Lift: 150}
num_execute_steps: 8
weights: ema
workers: 1
batch_size: 10
