"""Constants of the LIBERO-Plus tests (a module of its own: test conftest names collide across folders)."""

# One official task per suite of the camera track: the four camera families and three scene types between them.
ONE_PER_SUITE = {
    "libero_spatial": "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
                      "_view_11_15_100_0_0_initstate_0",  # elevation + azimuth, tabletop
    "libero_object": "pick_up_the_alphabet_soup_and_place_it_in_the_basket_view_0_0_100_2_350_initstate_0",  # floor
    "libero_goal": "put_the_bowl_on_top_of_the_cabinet_view_0_0_100_10_6_initstate_0",  # endpoint, tabletop
    "libero_10": "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_view_0_0_125_0_0_initstate_0",  # dolly
}
