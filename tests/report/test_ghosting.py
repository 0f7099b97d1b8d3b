"""`scvc report ghosting`: decoded future scenes of two real checkpoints under both views, laid out as Fig. 4."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from scvc_lightning.report import ghosting as Gh
from scvc_lightning.commands.report import main as report_main


@pytest.fixture(scope="module")
def modules(tiny_runs):
    from scvc_lightning.module import SCVCModule

    return [SCVCModule.load_for_inference(str(tiny_runs[arm]["ckpt"])) for arm in ("selective", "wrong")]


def test_png_has_the_documented_pixel_size_and_the_truth_in_its_first_tile(tiny_runs, tmp_path, capsys):
    out = tmp_path / "ghost.png"
    args = ["ghosting", "--ckpt", str(tiny_runs["selective"]["ckpt"]), "--ckpt", str(tiny_runs["wrong"]["ckpt"]),
            "--pairs", str(tiny_runs["shards"]), "--out", str(out), "--num-pairs", "2", "--scale", "2",
            "--select", "first"]
    assert report_main(args) == 0
    with Image.open(out) as image:
        pixels = np.asarray(image.convert("RGB"))
    # 16x16 images at scale 2: tiles of 32; width 6*32 + 4 gaps of 4 + one group gap of 16, height 54 + 2*32 + 4
    assert pixels.shape == (54 + 2 * 32 + 4, 6 * 32 + 4 * 4 + 16, 3)
    batch = Gh.heldout_pairs(tiny_runs["shards"], 2, select="first")
    truth_a = batch["image_future"][0, 0].permute(1, 2, 0).numpy().repeat(2, 0).repeat(2, 1)
    np.testing.assert_array_equal(pixels[54:54 + 32, 0:32], truth_a)
    x_b = 3 * 32 + 2 * 4 + 16  # first column of the view-B group
    truth_b = batch["image_future"][1, 1].permute(1, 2, 0).numpy().repeat(2, 0).repeat(2, 1)
    np.testing.assert_array_equal(pixels[54 + 32 + 4:54 + 64 + 4, x_b:x_b + 32], truth_b)
    assert "invariant_and_covariant, lambda 0.5" in capsys.readouterr().out


def test_shared_noise_makes_predictions_depend_only_on_the_checkpoint(tiny_runs, modules):
    batch = Gh.heldout_pairs(tiny_runs["shards"], 3)
    same = Gh.ghosting_predictions([modules[0], modules[0]], batch, sigma=0.5, seed=3)
    np.testing.assert_array_equal(same.predictions[0], same.predictions[1])
    both = Gh.ghosting_predictions(modules, batch, sigma=0.5, seed=3)
    assert both.predictions[0].shape == (3, 2, 3, 16, 16) and both.predictions[0].dtype == np.uint8
    assert not np.array_equal(both.predictions[0], both.predictions[1])
    np.testing.assert_array_equal(both.predictions[0], same.predictions[0])  # same draw for every checkpoint
    assert not np.array_equal(both.predictions[0], Gh.predict_future_scenes(modules[0], batch, sigma=0.5, seed=4))
    sampled = Gh.ghosting_predictions(modules, batch, mode="sampler", seed=3, num_steps=2)
    assert "sampler, 2 steps" in sampled.description
    np.testing.assert_array_equal(sampled.predictions[0],
                                  Gh.predict_future_scenes(modules[0], batch, mode="sampler", seed=3, num_steps=2))


def test_one_step_prediction_at_tiny_sigma_returns_the_truth(tiny_runs, modules):
    """x0 = c_skip x + c_out F with c_out -> 0 as sigma -> 0, so the decoded prediction is the noisy-free target."""
    batch = Gh.heldout_pairs(tiny_runs["shards"], 2)
    pred = Gh.predict_future_scenes(modules[0], batch, sigma=1e-6, seed=0)
    assert np.abs(pred.astype(int) - batch["image_future"].numpy().astype(int)).max() <= 1


def test_largest_selection_picks_the_most_different_pairs(tiny_runs):
    everything = Gh.heldout_pairs(tiny_runs["shards"], 8, select="first")
    future = everything["image_future"].float()
    difference = (future[:, 0] - future[:, 1]).pow(2).flatten(1).sum(-1)
    chosen = Gh.heldout_pairs(tiny_runs["shards"], 2, select="largest")
    expected = {everything["key"][i] for i in difference.argsort(descending=True)[:2].tolist()}
    assert set(chosen["key"]) == expected


def test_bad_arguments_are_named(tiny_runs, tmp_path, capsys):
    ckpt = str(tiny_runs["selective"]["ckpt"])
    assert report_main(["ghosting", "--ckpt", ckpt, "--pairs", str(tiny_runs["shards"]), "--out", "x.png"]) == 2
    assert "exactly two checkpoints" in capsys.readouterr().err
    assert report_main(["ghosting", "--ckpt", ckpt, "--ckpt", str(tmp_path / "nope.ckpt"), "--pairs",
                        str(tiny_runs["shards"]), "--out", "x.png"]) == 2
    assert "not found" in capsys.readouterr().err
    assert report_main(["ghosting", "--ckpt", ckpt, "--ckpt", ckpt, "--pairs", str(tiny_runs["shards"]),
                        "--out", str(tmp_path / "x.png"), "--num-pairs", "50"]) == 2
    assert "fewer than --num-pairs" in capsys.readouterr().err
    assert report_main(["nonsense"]) == 2
