"""PairDataModule's two Cosmos Policy options: text embeddings from an ``scvc embed`` cache by each row's instruction,
and the released statistics file as the action and proprio normalisation."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from scvc_testing import write_synthetic_shards, write_text_cache

from scvc_lightning.data import schema
from scvc_lightning.data.datamodule import PairDataModule
from scvc_lightning.data.text import TextEmbeddingAttacher
from scvc_lightning.latents import StatisticsFileError, VectorNormalizer, released_statistics
from scvc_lightning.text.cache import EmbeddingCache, MissingInstructionError

LANGUAGE = "lift the red cube"  # every row of the synthetic shards


def write_cache(path: Path, texts: dict[str, int]) -> EmbeddingCache:
    return write_text_cache(path, texts, length=8, width=4, seed=1)


def first_batch(data: PairDataModule) -> dict:
    data.setup("fit")
    return next(iter(data.train_dataloader()))


def test_batches_carry_each_rows_embedding_and_padding_mask(tmp_path):
    shards = write_synthetic_shards(tmp_path / "shards")
    cache = write_cache(tmp_path / "text.safetensors", {LANGUAGE: 3, "other": 5})
    batch = first_batch(PairDataModule(str(shards), batch_size=4, num_workers=0, shuffle_buffer=0,
                                       text_cache=str(tmp_path / "text.safetensors")))
    emb, mask = batch[schema.TEXT_EMBEDDINGS], batch[schema.TEXT_MASK]
    assert emb.shape == (4, 8, 4) and emb.dtype == torch.float32 and mask.dtype == torch.bool
    for row in range(4):
        assert torch.equal(emb[row], cache.embeddings[batch[schema.LANGUAGE][row]])
    assert mask.tolist() == [[True] * 3 + [False] * 5] * 4
    plain = first_batch(PairDataModule(str(shards), batch_size=4, num_workers=0, shuffle_buffer=0))
    assert schema.TEXT_EMBEDDINGS not in plain


def test_the_embeddings_reach_batches_from_worker_processes(tmp_path):
    shards = write_synthetic_shards(tmp_path / "shards")
    write_cache(tmp_path / "text.safetensors", {LANGUAGE: 2})
    batch = first_batch(PairDataModule(str(shards), batch_size=4, num_workers=1, shuffle_buffer=0,
                                       text_cache=str(tmp_path / "text.safetensors")))
    assert batch[schema.TEXT_EMBEDDINGS].shape == (4, 8, 4)
    attacher = pickle.loads(pickle.dumps(TextEmbeddingAttacher(tmp_path / "text.safetensors")))
    assert attacher.cache.instructions == [LANGUAGE]


def test_an_instruction_missing_from_the_cache_is_named_with_the_command(tmp_path):
    shards = write_synthetic_shards(tmp_path / "shards")
    write_cache(tmp_path / "text.safetensors", {"stack the cubes": 2})
    data = PairDataModule(str(shards), batch_size=4, num_workers=0, shuffle_buffer=0,
                          text_cache=str(tmp_path / "text.safetensors"))
    with pytest.raises(MissingInstructionError, match=r"\['lift the red cube'\].*scvc embed --encoder .*"
                                                      r"--instruction 'lift the red cube'"):
        first_batch(data)
    # with a manifest, setup names it before any batch
    (shards / "manifest.jsonl").write_text(json.dumps({"key": "k", "language": LANGUAGE, "split": "train"}) + "\n")
    with pytest.raises(MissingInstructionError, match="lift the red cube"):
        data.setup("fit")


def released_stats_file(path: Path) -> dict:
    """A file with the release's fields (cosmos_policy/datasets/dataset_utils.py calculate_dataset_statistics)."""
    rng = np.random.default_rng(0)
    stats = {}
    for field, dim in (("actions", 7), ("proprio", 9)):
        low = rng.uniform(-2, -0.5, dim)
        high = rng.uniform(0.5, 2, dim)
        stats.update({f"{field}_min": low.tolist(), f"{field}_max": high.tolist(),
                      f"{field}_mean": ((low + high) / 3).tolist(), f"{field}_std": np.ones(dim).tolist(),
                      f"{field}_median": np.zeros(dim).tolist()})
    path.write_text(json.dumps(stats))
    return stats


def test_the_released_statistics_normalise_as_the_release_does(tmp_path):
    stats = released_stats_file(tmp_path / "libero_dataset_statistics.json")
    shards = write_synthetic_shards(tmp_path / "shards")
    data = PairDataModule(str(shards), num_workers=0, normalization=str(tmp_path / "libero_dataset_statistics.json"))
    normalizer = VectorNormalizer(data.normalization_stats())
    rng = np.random.default_rng(1)
    actions = rng.uniform(-2, 2, (16, 7)).astype(np.float32)
    low, high = np.asarray(stats["actions_min"]), np.asarray(stats["actions_max"])
    expected = 2 * ((actions - low) / (high - low)) - 1  # the release's rescale_data, written out
    got = normalizer.normalize(schema.ACTIONS, torch.from_numpy(actions)[None])[0].numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    back = normalizer.denormalize(schema.ACTIONS, torch.from_numpy(expected).float()[None])[0].numpy()
    np.testing.assert_allclose(back, 0.5 * (expected + 1) * (high - low) + low, rtol=1e-5, atol=1e-5)  # unnormalize
    proprio = rng.uniform(-1, 1, 9).astype(np.float32)
    for key in (schema.PROPRIO, schema.PROPRIO_FUTURE):  # both with the proprio statistics
        plow, phigh = np.asarray(stats["proprio_min"]), np.asarray(stats["proprio_max"])
        np.testing.assert_allclose(normalizer.normalize(key, torch.from_numpy(proprio)[None])[0].numpy(),
                                   2 * (proprio - plow) / (phigh - plow) - 1, rtol=1e-5, atol=1e-5)
    assert normalizer.normalize(schema.VALUE, torch.tensor([[0.3]])).item() == pytest.approx(0.3)
    np.testing.assert_allclose(normalizer.mean[schema.ACTIONS].numpy(), stats["actions_mean"], rtol=1e-6)
    with pytest.raises(ValueError, match="'proprio' has 8 features but its statistics have 9.*cosmos_policy"):
        normalizer.normalize(schema.PROPRIO, torch.zeros(1, 8))


def test_a_statistics_file_without_the_releases_fields_is_refused(tmp_path):
    (tmp_path / "stats.json").write_text(json.dumps({"actions_min": [0.0], "actions_max": [1.0]}))
    with pytest.raises(StatisticsFileError, match=r"lacks \['proprio_min', 'proprio_max'\]"):
        released_statistics(str(tmp_path / "stats.json"))
    with pytest.raises(StatisticsFileError, match="does not exist"):
        released_statistics(str(tmp_path / "missing.json"))
