"""Instruction embeddings from a local T5 encoder, as Cosmos-Predict2 and Cosmos Policy compute them.

The release encodes each instruction with the encoder of ``google-t5/t5-11b`` (T5-XXL, hidden width 1024): the
tokenizer pads to ``max_length`` = 512 tokens and truncates longer instructions, the encoder runs with that
attention mask, and its last hidden state is set to zero past each instruction's tokens (the attention mask's
sum, EOS included). That (512, 1024) tensor per instruction is what the policy cross-attends to, every position
of it (no text mask). The encoder and tokenizer come from one local directory through transformers
(``T5EncoderModel`` and ``AutoTokenizer``, ``local_files_only``): nothing downloads.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Sequence

import torch

from scvc_lightning.errors import SCVCError
from scvc_lightning.text.cache import EmbeddingCache, save_merged

log = logging.getLogger(__name__)

DEFAULT_MAX_LENGTH = 512  # Predict2's and Cosmos Policy's T5 token length
RELEASED_ENCODER = "google-t5/t5-11b"  # the encoder whose embeddings Cosmos Policy was trained on
ENCODER_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class TextEncoderError(SCVCError, ValueError):
    """The T5 encoder directory cannot be used; the message names the directory and what it needs."""


def _transformers() -> Any:
    try:
        import transformers
    except ImportError as exc:
        raise TextEncoderError('scvc embed --encoder needs transformers (the cosmos extra): pip install '
                               '"scvc-lightning[cosmos]"') from exc
    return transformers


def load_encoder(encoder_dir: str | Path, device: str | torch.device = "cpu", dtype: str = "float32"
                 ) -> tuple[Any, torch.nn.Module]:
    """The tokenizer and the ``T5EncoderModel`` (eval mode, on ``device``) of a local directory."""
    encoder_dir = Path(encoder_dir)
    if dtype not in ENCODER_DTYPES:
        raise TextEncoderError(f"encoder dtype must be one of {sorted(ENCODER_DTYPES)}, got {dtype!r}")
    if not (encoder_dir / "config.json").is_file():
        raise TextEncoderError(
            f"{encoder_dir} is not a T5 model directory (no config.json); pass a local directory with the encoder's "
            f"config.json, weights and tokenizer files, e.g. a local copy of {RELEASED_ENCODER}")
    transformers = _transformers()
    try:
        tokenizer = transformers.AutoTokenizer.from_pretrained(str(encoder_dir), local_files_only=True)
        model = transformers.T5EncoderModel.from_pretrained(str(encoder_dir), local_files_only=True,
                                                            dtype=ENCODER_DTYPES[dtype])
    except (OSError, ValueError) as exc:
        raise TextEncoderError(f"cannot load a T5 encoder and its tokenizer from {encoder_dir} "
                               f"({type(exc).__name__}: {str(exc).splitlines()[0][:300]}); the directory needs the "
                               "model's config.json and weights and the tokenizer's files") from None
    return tokenizer, model.to(device).eval()


@torch.inference_mode()
def encode(tokenizer: Any, model: torch.nn.Module, instructions: Sequence[str],
           max_length: int = DEFAULT_MAX_LENGTH, batch_size: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Embeddings (B, L, D) float32 on the CPU, zero past each instruction's tokens, and the token counts (B,)."""
    if max_length < 1 or batch_size < 1:
        raise TextEncoderError(f"max_length and batch_size must be >= 1, got {max_length} and {batch_size}")
    device = next(model.parameters()).device
    chunks, counts = [], []
    for start in range(0, len(instructions), batch_size):
        batch = list(instructions[start:start + batch_size])
        for text, ids in zip(batch, tokenizer(batch)["input_ids"]):
            if len(ids) > max_length:
                log.warning("instruction %r has %d tokens; truncated to max_length %d as the release does",
                            text, len(ids), max_length)
        tokens = tokenizer(batch, padding="max_length", max_length=max_length, truncation=True,
                           return_tensors="pt")
        mask = tokens["attention_mask"].to(device)
        hidden = model(input_ids=tokens["input_ids"].to(device), attention_mask=mask).last_hidden_state
        hidden = hidden.float() * mask[..., None].to(torch.float32)  # zero past each instruction's tokens
        chunks.append(hidden.cpu())
        counts.append(mask.sum(dim=1).cpu())
    return torch.cat(chunks), torch.cat(counts)


def embed_instructions(encoder_dir: str | Path, instructions: Sequence[str], max_length: int = DEFAULT_MAX_LENGTH,
                       batch_size: int = 8, device: str | torch.device = "cpu", dtype: str = "float32",
                       encoder_name: str | None = None) -> EmbeddingCache:
    """An :class:`EmbeddingCache` of ``instructions`` (duplicates once) from the encoder in ``encoder_dir``.

    ``encoder_name`` is what the cache records as its encoder (default: the directory's name)."""
    encoder_dir = Path(encoder_dir)
    unique = sorted(set(instructions))
    tokenizer, model = load_encoder(encoder_dir, device, dtype)
    width = int(model.config.d_model)
    name = encoder_name or encoder_dir.resolve().name
    source = {"kind": "t5-encoder", "encoder_dir": str(encoder_dir.resolve()), "encoder_dtype": dtype,
              "model_type": model.config.model_type, "num_layers": int(model.config.num_layers),
              "padding": "max_length, zero past each instruction's tokens"}
    if not unique:
        return EmbeddingCache({}, {}, name, width, max_length, source)
    emb, counts = encode(tokenizer, model, unique, max_length, batch_size)
    return EmbeddingCache({t: emb[i] for i, t in enumerate(unique)}, {t: int(counts[i]) for i, t in enumerate(unique)},
                          name, width, max_length, source)


def embed_into_cache(out: str | Path, encoder_dir: str | Path, instructions: Sequence[str], *,
                     overwrite: bool = False, max_length: int = DEFAULT_MAX_LENGTH, batch_size: int = 8,
                     device: str | torch.device = "cpu", dtype: str = "float32", encoder_name: str | None = None,
                     store_dtype: str = "bfloat16") -> tuple[EmbeddingCache, list[str]]:
    """Add the instructions the cache at ``out`` lacks (all of them with ``overwrite``), encoded by the encoder in
    ``encoder_dir``; returns the written cache and the instructions encoded. An existing cache of another encoder
    name or length is refused before anything is encoded."""
    out = Path(out)
    existing = None if overwrite or not out.exists() else EmbeddingCache.load(out)
    name = encoder_name or Path(encoder_dir).resolve().name
    if existing is not None:
        existing.check_compatible(name, None, max_length)
    todo = sorted(set(instructions) - set(existing.embeddings if existing is not None else ()))
    if existing is not None and not todo:
        return existing, []
    new = embed_instructions(encoder_dir, todo, max_length, batch_size, device, dtype, name)
    return save_merged(out, new, overwrite, store_dtype), todo
