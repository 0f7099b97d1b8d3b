# The LIBERO model and data (issue 20), shared by the reference (configs/libero/reference.yaml) and the arms of the
# LIBERO experiment (configs/experiment/grid_libero.yaml): the reference denoiser of configs/method.yaml with one
# learned embedding per training instruction (any other instruction is refused by name), on the pairs rendered by
# configs/libero/render.yaml.
model:
  denoiser:
    init_args:
      vector_sigma_data: 0.05
      instructions:
        - pick up the chocolate pudding and place it in the basket
        - pick up the ketchup and place it in the basket
        - pick up the tomato sauce and place it in the basket
        - pick up the milk and place it in the basket
        - pick up the black bowl next to the ramekin and place it on the plate
        - pick up the black bowl on the ramekin and place it on the plate
data:
  shards: data/libero_pairs
  shuffle_buffer: 1000
