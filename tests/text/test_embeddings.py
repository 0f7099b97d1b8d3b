"""``scvc embed``: T5 embeddings of instructions into a cache, the released pickle imported, and the lookup.

The encoder is a tiny random T5 built from a config and saved with a Unigram tokenizer built from a word list
(``tests/cosmos_release_fixtures.py``): nothing downloads. The padding convention is checked against the encoder
itself: an instruction encoded alone, without padding, gives the same embeddings on its tokens as in the padded
batch (T5's attention mask hides the padding), and the padded positions are zero, as Predict2 writes them.
"""

from __future__ import annotations

import hashlib
import re
import shlex
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

from cosmos_release_fixtures import (  # noqa: E402
    released_embedding, write_released_embeddings_pickle, write_tiny_t5)

from scvc_lightning.cli import main  # noqa: E402
from scvc_lightning.errors import SCVCError  # noqa: E402
from scvc_lightning.text.cache import EmbeddingCache, EmbeddingCacheError, MissingInstructionError  # noqa: E402
from scvc_lightning.text.released import import_released_pickle  # noqa: E402
from scvc_lightning.text.t5 import embed_instructions, embed_into_cache  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
INSTRUCTIONS = ["put the red bowl on the plate", "open the top drawer", "pick up the black bowl"]
WORDS = "put the red bowl on plate open top drawer pick up black lift cube".split()
MAX_LENGTH = 12


@pytest.fixture(scope="module")
def t5_dir(tmp_path_factory):
    return write_tiny_t5(tmp_path_factory.mktemp("t5") / "tiny-t5", WORDS)


@pytest.fixture(autouse=True)
def offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")


def encode_alone(t5_dir: Path, text: str) -> torch.Tensor:
    """The encoder's output for one instruction with no padding at all: (tokens, D)."""
    from transformers import AutoTokenizer, T5EncoderModel

    tokenizer = AutoTokenizer.from_pretrained(t5_dir, local_files_only=True)
    model = T5EncoderModel.from_pretrained(t5_dir, local_files_only=True).eval()
    ids = tokenizer([text], return_tensors="pt")["input_ids"]
    with torch.no_grad():
        return model(input_ids=ids).last_hidden_state[0]


def test_embeddings_are_padded_and_zeroed_as_predict2_does(t5_dir):
    cache = embed_instructions(t5_dir, INSTRUCTIONS + INSTRUCTIONS[:1], max_length=MAX_LENGTH, batch_size=2)
    assert cache.instructions == sorted(INSTRUCTIONS)
    assert (cache.encoder, cache.width, cache.max_length) == ("tiny-t5", 16, MAX_LENGTH)
    for text in INSTRUCTIONS:
        alone = encode_alone(t5_dir, text)
        n = cache.lengths[text]
        assert n == alone.shape[0] == len(text.split()) + 1  # words + EOS with this tokenizer
        emb = cache.embeddings[text]
        assert emb.shape == (MAX_LENGTH, 16)
        torch.testing.assert_close(emb[:n], alone, rtol=1e-5, atol=1e-5)
        assert torch.all(emb[n:] == 0) and torch.all(emb[:n].abs().sum(-1) > 0)


def test_lookup_gives_a_batch_and_the_padding_mask(t5_dir, tmp_path):
    path = tmp_path / "cache.safetensors"
    embed_instructions(t5_dir, INSTRUCTIONS, max_length=MAX_LENGTH).save(path, dtype="float32")
    cache = EmbeddingCache.load(path)
    batch = [INSTRUCTIONS[2], INSTRUCTIONS[0], INSTRUCTIONS[2]]
    emb, mask = cache.lookup(batch)
    assert emb.dtype == torch.float32 and emb.shape == (3, MAX_LENGTH, 16)
    assert mask.dtype == torch.bool and mask.shape == (3, MAX_LENGTH)
    for row, text in enumerate(batch):
        n = len(text.split()) + 1
        assert mask[row].tolist() == [True] * n + [False] * (MAX_LENGTH - n)
        torch.testing.assert_close(emb[row, :n], encode_alone(t5_dir, text), rtol=1e-5, atol=1e-5)
        assert torch.all(emb[row][~mask[row]] == 0)


def test_a_missing_instruction_is_named_with_the_command_that_adds_it(t5_dir, tmp_path, capsys):
    path = tmp_path / "cache.safetensors"
    assert main(["embed", "--encoder", str(t5_dir), "--instruction", INSTRUCTIONS[0], "--out", str(path),
                 "--max-length", str(MAX_LENGTH)]) == 0
    cache = EmbeddingCache.load(path)
    wanted = "lift the red cube"
    with pytest.raises(MissingInstructionError, match="lift the red cube") as caught:
        cache.lookup([INSTRUCTIONS[0], wanted])
    assert isinstance(caught.value, SCVCError) and caught.value.missing == [wanted]
    command = re.search(r"(scvc embed .*)$", str(caught.value)).group(1)
    assert f"--out {shlex.quote(str(path))}" in command and "--instruction 'lift the red cube'" in command
    # the named command, with the encoder filled in, adds it
    argv = shlex.split(command.replace("T5_ENCODER_DIR", str(t5_dir)))[1:] + ["--max-length", str(MAX_LENGTH)]
    assert main(argv) == 0
    assert "+ lift the red cube" in capsys.readouterr().out
    emb, mask = EmbeddingCache.load(path).lookup([INSTRUCTIONS[0], wanted])
    assert mask.sum(1).tolist() == [len(INSTRUCTIONS[0].split()) + 1, 5]


def test_adding_keeps_existing_entries_and_refuses_another_encoder_setting(t5_dir, tmp_path):
    path = tmp_path / "cache.safetensors"
    first, added = embed_into_cache(path, t5_dir, INSTRUCTIONS[:2], max_length=MAX_LENGTH, store_dtype="float32")
    assert added == sorted(INSTRUCTIONS[:2])
    before = first.embeddings[INSTRUCTIONS[0]].clone()
    cache, added = embed_into_cache(path, t5_dir, INSTRUCTIONS, max_length=MAX_LENGTH, store_dtype="float32")
    assert added == [INSTRUCTIONS[2]] and len(cache) == 3
    assert torch.equal(EmbeddingCache.load(path).embeddings[INSTRUCTIONS[0]], before)
    with pytest.raises(EmbeddingCacheError, match=r"max_length: 12 here, 16 new"):
        embed_into_cache(path, t5_dir, ["open the drawer"], max_length=16)
    with pytest.raises(EmbeddingCacheError, match=r"encoder: 'tiny-t5' here, 'other-t5' new"):
        embed_into_cache(path, t5_dir, ["open the drawer"], max_length=MAX_LENGTH, encoder_name="other-t5")
    replaced, _ = embed_into_cache(path, t5_dir, ["open the drawer"], max_length=16, overwrite=True)
    assert replaced.instructions == ["open the drawer"] and EmbeddingCache.load(path).max_length == 16


def test_the_cache_records_the_encoder_and_stores_bfloat16_by_default(t5_dir, tmp_path):
    from safetensors import safe_open

    path = tmp_path / "cache.safetensors"
    assert main(["embed", "--encoder", str(t5_dir), "--from-shards", str(REPO / "shards"), "--out", str(path),
                 "--max-length", str(MAX_LENGTH)]) == 0
    with safe_open(str(path), framework="pt") as f:
        assert list(f.keys()) == ["lift the red cube"]  # the shipped shards' one instruction, one entry
        meta = f.metadata()
        assert f.get_tensor("lift the red cube").dtype == torch.bfloat16
    assert (meta["encoder"], meta["width"], meta["max_length"]) == ("tiny-t5", "16", str(MAX_LENGTH))
    exact = embed_instructions(t5_dir, ["lift the red cube"], max_length=MAX_LENGTH).embeddings["lift the red cube"]
    torch.testing.assert_close(EmbeddingCache.load(path).embeddings["lift the red cube"].float(), exact,
                               rtol=1e-2, atol=1e-2)  # bfloat16's 8 bits of mantissa


def test_the_embed_command_reads_an_instruction_file_and_refuses_without_instructions(t5_dir, tmp_path):
    listing = tmp_path / "instructions.txt"
    listing.write_text("\n".join(INSTRUCTIONS) + "\n\n")
    path = tmp_path / "cache.safetensors"
    assert main(["embed", "--encoder", str(t5_dir), "--instructions", str(listing), "--out", str(path),
                 "--max-length", str(MAX_LENGTH)]) == 0
    assert EmbeddingCache.load(path).instructions == sorted(INSTRUCTIONS)
    with pytest.raises(SystemExit):
        main(["embed", "--encoder", str(t5_dir), "--out", str(path)])
    assert main(["embed", "--encoder", str(tmp_path), "--instruction", "x", "--out", str(path)]) == 2


# ---- the released pickle -----------------------------------------------------------------------------------------
def released_pickle(tmp_path: Path) -> tuple[Path, dict[str, torch.Tensor]]:
    data = {"put the bowl on the plate": released_embedding(6, seed=1),
            "open the drawer": released_embedding(4, seed=2)}
    return write_released_embeddings_pickle(tmp_path / "libero_t5_embeddings.pkl", data), data


def test_the_released_pickle_is_imported_with_its_lengths_and_sha256(tmp_path, capsys):
    path, data = released_pickle(tmp_path)
    out = tmp_path / "cache.safetensors"
    assert main(["embed", "--import-released-pickle", str(path), "--out", str(out)]) == 0
    assert "2 instructions (imported), encoder google-t5/t5-11b, width 8, max_length 16" in capsys.readouterr().out
    cache = EmbeddingCache.load(out)
    assert cache.lengths == {"put the bowl on the plate": 6, "open the drawer": 4}
    assert cache.source["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    emb, mask = cache.lookup(["open the drawer", "put the bowl on the plate"])
    assert torch.equal(emb[0], data["open the drawer"][0].float()) and mask.sum(1).tolist() == [4, 6]


def test_the_released_pickle_can_be_extended_with_the_encoder_under_its_name(t5_dir, tmp_path):
    path, _ = released_pickle(tmp_path)
    out = tmp_path / "cache.safetensors"
    import_released_pickle(path).save(out)
    with pytest.raises(EmbeddingCacheError, match="encoder: 'google-t5/t5-11b' here, 'tiny-t5' new"):
        embed_into_cache(out, t5_dir, ["pick up the black bowl"], max_length=16)


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "unpickled"))


def test_a_pickle_with_anything_but_tensors_is_refused_unrun(tmp_path):
    import pickle

    marker = tmp_path / "marker"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"open the drawer": released_embedding(3), "x": _Payload(marker)}))
    with pytest.raises(EmbeddingCacheError, match="refused"):
        import_released_pickle(path)
    assert not marker.exists()
