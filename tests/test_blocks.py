import pytest

from scvc_lightning.blocks import BlockSpec, Frame, FrameRole


def test_scene_only_layout_matches_cosmos_policy():
    spec = BlockSpec.cosmos_scene_only()
    assert [f.name for f in spec.frames] == ["blank", "proprio", "scene", "action", "future_proprio",
                                              "future_scene", "value"]
    assert spec.conditioning == (0, 1, 2)
    assert spec.invariant == (3, 4, 6)
    assert spec.covariant == (5,)


@pytest.mark.parametrize("pair_type, wrist_role", [("third_person", FrameRole.INVARIANT),
                                                   ("wrist_moves", FrameRole.COVARIANT)])
def test_wrist_layout_pair_type_decides_future_wrist_role(pair_type, wrist_role):
    spec = BlockSpec.cosmos_wrist(pair_type)
    assert spec.num_frames == 9
    assert spec.frame("future_wrist").role is wrist_role
    assert spec.frame("wrist").role is FrameRole.CONDITIONING
    assert spec.covariant == ((7,) if pair_type == "third_person" else (6, 7))


def test_round_trips_through_yaml_and_dict():
    for spec in (BlockSpec.cosmos_scene_only(), BlockSpec.cosmos_wrist("wrist_moves")):
        assert BlockSpec.from_yaml(spec.to_yaml()) == spec
        assert BlockSpec.coerce(spec.to_dict()) == spec


def test_masks_and_role_ids():
    spec = BlockSpec.cosmos_scene_only()
    assert spec.mask(["invariant"]).tolist() == [False, False, False, True, True, False, True]
    assert spec.role_ids().tolist() == [0, 0, 0, 1, 1, 2, 1]


def frames_of(*specs):
    return [Frame(*s) for s in specs]


@pytest.mark.parametrize("frames, message", [
    (frames_of(("a", 0, "conditioning", "blank"), ("b", 0, "invariant", "action")), "share index 0"),
    (frames_of(("a", 0, "conditioning", "blank"), ("a", 1, "invariant", "action")), "'a' appears twice"),
    (frames_of(("a", 0, "conditioning", "blank"), ("b", 2, "invariant", "action")), "missing [1]"),
    (frames_of(("a", 0, "conditioning", "blank"), ("b", 1, "covariant", "future_scene")), "at least one frame must be invariant"),
    (frames_of(("a", 0, "invariant", "blank"), ("b", 1, "invariant", "action")), "frame 'a': a blank frame"),
])
def test_malformed_specs_raise_errors_naming_the_frame(frames, message):
    with pytest.raises(ValueError) as err:
        BlockSpec(frames=tuple(frames))
    assert message in str(err.value)


def test_bad_role_and_source_are_named():
    with pytest.raises(ValueError, match="frame 'x': role 'sideways'"):
        Frame("x", 0, "sideways", "action")
    with pytest.raises(ValueError, match="frame 'x': source 'lidar'"):
        Frame("x", 0, "invariant", "lidar")
    with pytest.raises(ValueError, match="unknown BlockSpec preset 'nope'"):
        BlockSpec.preset("nope")


def test_the_presets_follow_the_released_frame_order():
    """The release's latent frame order (NVlabs/cosmos-policy run_libero_eval.py and libero_dataset.py), typed here
    as the facts they are; the scene-only layout drops the two wrist frames."""
    from scvc_lightning.blocks import SOURCES

    released = ["blank", "proprio", "wrist", "scene", "action", "future_proprio", "future_wrist", "future_scene",
                "value"]
    wrist = BlockSpec.cosmos_wrist()
    assert [f.source for f in wrist.frames] == released
    assert wrist.conditioning == (0, 1, 2, 3)  # min/max_num_conditional_frames = 4 (1 blank + 3)
    scene_only = BlockSpec.cosmos_scene_only()
    assert [f.source for f in scene_only.frames] == [s for s in released if "wrist" not in s]
    assert scene_only.conditioning == (0, 1, 2)
    assert all(f.source in SOURCES for f in wrist.frames)
