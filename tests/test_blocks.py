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


# ---- blocks beyond frames -----------------------------------------------------------------------------------------

import torch  # noqa: E402

from scvc_lightning.blocks import Block, BlockLayout  # noqa: E402


def test_cosmos3_policy_has_the_video_frames_and_an_invariant_action_block():
    spec = BlockSpec.preset("cosmos3_policy")
    assert [(f.name, f.role) for f in spec.frames] == [("scene", FrameRole.CONDITIONING),
                                                       ("future_scene", FrameRole.COVARIANT)]
    assert [(b.name, b.role, b.key) for b in spec.blocks] == [("action", FrameRole.INVARIANT, "actions")]
    assert [e.name for e in spec.entries] == ["scene", "future_scene", "action"]
    assert spec.sources() == {"scene", "future_scene", "action"}
    assert BlockSpec.from_yaml(spec.to_yaml()) == spec and BlockSpec.coerce(spec.to_dict()) == spec
    shaped = BlockSpec(frames=spec.frames, blocks=(Block("action", "invariant", "action", shape=[16, 7]),))
    assert shaped.to_dict()["blocks"][0]["shape"] == [16, 7] and BlockSpec.from_dict(shaped.to_dict()) == shaped


def test_a_frame_specs_dict_is_what_it_always_was():
    """No 'blocks' key for frames only, so every stored checkpoint's spec compares equal after the change."""
    for spec in (BlockSpec.cosmos_scene_only(), BlockSpec.cosmos_wrist("wrist_moves")):
        assert list(spec.to_dict()) == ["frames"] and spec.blocks == ()
        assert BlockSpec.from_dict({"frames": spec.to_dict()["frames"]}) == spec


def test_the_layout_packs_frames_then_blocks_and_unpacks_them_as_views():
    spec = BlockSpec(frames=BlockSpec.cosmos3_policy().frames,
                     blocks=(Block("action", "invariant", "action"), Block("value", "invariant", "value")))
    layout = BlockLayout.of(spec, (2, 3, 1), {"actions": (4, 5), "value": (1,)})
    assert [(s.name, s.start, s.stop) for s in layout.segments] == [("scene", 0, 6), ("future_scene", 6, 12),
                                                                    ("action", 12, 32), ("value", 32, 33)]
    assert layout.num_elements == 33 and layout.shape(4) == (4, 33)
    g = torch.Generator().manual_seed(0)
    frames, action, value = torch.randn(4, 2, 2, 3, 1, generator=g), torch.randn(4, 4, 5, generator=g), torch.randn(
        4, 1, generator=g)
    packed = layout.pack(frames, {"action": action, "value": value})
    assert torch.equal(packed, torch.cat([frames.flatten(1), action.flatten(1), value], 1))
    back, blocks = layout.unpack(packed)
    assert torch.equal(back, frames) and torch.equal(blocks["action"], action) and torch.equal(blocks["value"], value)
    assert back.data_ptr() == packed.data_ptr()  # a view
    assert layout.mask(["invariant"]).tolist() == [False] * 12 + [True] * 21
    assert layout.mask(["covariant"]).tolist() == [False] * 6 + [True] * 6 + [False] * 21
    assert layout.role_ids().tolist() == [0] * 6 + [2] * 6 + [1] * 21
    per_row = layout.per_element(torch.tensor([[True, False, False, True]]))
    assert per_row.shape == (1, 33) and per_row[0].tolist() == [True] * 6 + [False] * 26 + [True]


def test_a_frame_only_layout_packs_the_sequence_as_its_own_flattening():
    spec = BlockSpec.cosmos_scene_only()
    layout = BlockLayout.of(spec, (2, 2, 2), {})
    x = torch.randn(3, 7, 2, 2, 2)
    assert torch.equal(layout.pack(x, {}), x.flatten(1))
    assert torch.equal(layout.mask(["invariant"]), spec.mask(["invariant"]).repeat_interleave(8))


@pytest.mark.parametrize("build, message", [
    (lambda: Block("a", "invariant", "scene"), "block 'a': source 'scene' is not a vector source"),
    (lambda: Block("a", "sideways", "action"), "block 'a': role 'sideways'"),
    (lambda: Block("a", "invariant", "action", shape=(0, 7)), "shape must be positive sizes"),
    (lambda: BlockSpec(frames=(Frame("a", 0, "conditioning", "scene"),), blocks=(Block("a", "invariant", "action"),)),
     "block name 'a' is also a frame's"),
    (lambda: BlockSpec(frames=(Frame("s", 0, "conditioning", "scene"),), blocks=(Block("a", "covariant", "action"),)),
     "at least one frame must be invariant, or a block"),
    (lambda: BlockSpec(blocks=(Block("a", "invariant", "action"),)), "needs at least one frame"),
    (lambda: BlockSpec.from_dict({"frames": [], "extras": []}), "takes 'frames' and 'blocks', got also ['extras']"),
    (lambda: BlockLayout.of(BlockSpec.cosmos3_policy(), (2, 2, 2), {}), "no shape for block 'action'"),
    (lambda: BlockLayout(BlockSpec(frames=BlockSpec.cosmos3_policy().frames,
                                   blocks=(Block("action", "invariant", "action", shape=(16, 7)),)), (2, 2, 2), ((8, 7),)),
     "declared with shape (16, 7) but its data has shape (8, 7)"),
])
def test_malformed_blocks_and_layouts_are_named(build, message):
    with pytest.raises((ValueError, KeyError)) as err:
        build()
    assert message in str(err.value)


def test_pack_and_unpack_refuse_wrong_shapes():
    layout = BlockLayout.of(BlockSpec.cosmos3_policy(), (2, 2, 2), {"actions": (4, 3)})
    with pytest.raises(ValueError, match=r"block 'action' has shape \(2, 4, 4\), the layout \(2, \(4, 3\)\)"):
        layout.pack(torch.zeros(2, 2, 2, 2, 2), {"action": torch.zeros(2, 4, 4)})
    with pytest.raises(ValueError, match=r"expected packed \(B, 28\)"):
        layout.unpack(torch.zeros(2, 27))


def test_zero_rows_pack_and_unpack():
    """The perturbed branch of a batch without pairs has no rows."""
    layout = BlockLayout.of(BlockSpec.cosmos3_policy(), (2, 2, 2), {"actions": (4, 3)})
    packed = layout.pack(torch.zeros(0, 2, 2, 2, 2), {"action": torch.zeros(0, 4, 3)})
    assert packed.shape == (0, 28) and layout.unpack(packed)[1]["action"].shape == (0, 4, 3)
