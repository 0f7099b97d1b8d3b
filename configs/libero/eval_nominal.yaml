# The LIBERO reference at the nominal camera (issue 20): its six base tasks, every official initial state (trial k
# = the benchmark's initial state k, with the scene the benchmark's own evaluation builds), 8 of each 16-action
# chunk executed before replanning (as the Lift reference), one lock-step lane per task.
#   scvc eval --config configs/libero/eval_nominal.yaml --ckpt runs/libero_reference/version_0/checkpoints/last.ckpt --out evals/libero_reference
benchmark: liberoplus
suites: [libero_object, libero_spatial]
base_tasks:
  - pick_up_the_chocolate_pudding_and_place_it_in_the_basket
  - pick_up_the_ketchup_and_place_it_in_the_basket
  - pick_up_the_tomato_sauce_and_place_it_in_the_basket
  - pick_up_the_milk_and_place_it_in_the_basket
  - pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate
  - pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate
buckets: [nominal]
trials: 50
seed: 0
max_steps: {libero_object: 280, libero_spatial: 220}
num_execute_steps: 8
weights: ema
workers: 1
batch_size: 6
