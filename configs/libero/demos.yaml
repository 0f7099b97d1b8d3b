# Scripted demonstrations of the six LIBERO base tasks of the LIBERO experiment (issue 20), in LIBERO's own HDF5
# layout: 50 per task from fresh placements (never an official initial state), DART noise 0.1 on the executed arm
# actions with the expert's own actions as labels. Chosen so that azimuth interpolation, extrapolation and
# in-distribution each have at least 9 official camera tuples among them (docs/liberoplus.md, "Training on LIBERO
# scenes"):
#   libero_object: chocolate pudding (azimuth interp 9), ketchup (extrap 12), tomato sauce (extrap 13), milk (in-dist 14)
#   libero_spatial: the black bowl next to the ramekin (interp 9, in-dist 5), on the ramekin (extrap 12, in-dist 2)
#   scvc demos --config configs/libero/demos.yaml --workers 2       # data/libero_demos/<suite>/<task>_demo.hdf5
#   scvc demos --config configs/libero/demos.yaml --measure         # each expert on the 50 official init states
out: data/libero_demos
work: data/libero_demos_work
seed: 0
noise_std: 0.1
max_steps: 400
num_demos: 55                   # 50 training + 5 held-out demos per task (configs/libero/render.yaml)
measure_states: 50
tasks:
  - pick_up_the_chocolate_pudding_and_place_it_in_the_basket
  - pick_up_the_ketchup_and_place_it_in_the_basket
  - pick_up_the_tomato_sauce_and_place_it_in_the_basket
  - pick_up_the_milk_and_place_it_in_the_basket
  - pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate
  - pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate
