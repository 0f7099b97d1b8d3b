"""The text embedding cache: each instruction's encoder output, computed once, looked up by the instruction.

Cosmos-Predict2 and Cosmos Policy cross-attend to T5-XXL embeddings of the instruction, tokenised to L = 512 tokens
(padded to that length, longer instructions truncated) and zeroed past the instruction's tokens; the released
policy attends to all L positions (its text mask is all ones), so the zeros are what it was trained on.

On disk one safetensors file: one tensor per instruction, named by the instruction itself, (L, D) as the encoder
gave it (stored in bfloat16 by default, as the release stores its embeddings), and string metadata::

    scvc_format     "text-embeddings"          format_version  "1"
    encoder         the encoder's name         width           D        max_length  L
    lengths         JSON {instruction: number of tokens before the zero padding (EOS included)}
    source          JSON: how the entries were made (encoder directory, or the imported file and its sha256)

:meth:`EmbeddingCache.lookup` gives a batch: embeddings (B, L, D) float32 and the padding mask (B, L) bool (True on
an instruction's tokens), the mask a denoiser that masks its cross-attention needs; Predict2's transformer takes the
embeddings alone. An instruction that is not in the cache raises :class:`MissingInstructionError`, which names it
and the ``scvc embed`` command that adds it.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import write_atomic

FORMAT = "text-embeddings"
FORMAT_VERSION = "1"
STORE_DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32, "float16": torch.float16}


class EmbeddingCacheError(SCVCError, ValueError):
    """A cache file that cannot be read or merged; the message names the problem and the fix."""


class MissingInstructionError(SCVCError, LookupError):
    """Instructions not in the cache; the message names them and the ``scvc embed`` command that adds them."""

    def __init__(self, message: str, missing: Sequence[str]) -> None:
        super().__init__(message)
        self.missing = list(missing)


def add_command(path: str | Path, instructions: Sequence[str], encoder: str = "T5_ENCODER_DIR") -> str:
    """The ``scvc embed`` command line that adds ``instructions`` to the cache at ``path``."""
    wanted = " ".join(f"--instruction {shlex.quote(i)}" for i in instructions)
    return f"scvc embed --encoder {shlex.quote(str(encoder))} --out {shlex.quote(str(path))} {wanted}"


@dataclass
class EmbeddingCache:
    """Instruction -> (L, D) text embedding, with the encoder that made them.

    Args:
        embeddings: instruction -> (L, D) tensor, zero past the instruction's tokens.
        lengths: instruction -> number of tokens before the zero padding.
        encoder: the encoder's name (e.g. ``google-t5/t5-11b``, Cosmos Policy's T5-XXL).
        width: D, the encoder's hidden width (1024 for T5-XXL).
        max_length: L, the padded token length (512 in Predict2 and Cosmos Policy).
        source: how the entries were made, as JSON-able data.
        path: the file it was read from or written to, for messages.
    """

    embeddings: dict[str, torch.Tensor]
    lengths: dict[str, int]
    encoder: str
    width: int
    max_length: int
    source: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def __post_init__(self) -> None:
        for text, emb in self.embeddings.items():
            if tuple(emb.shape) != (self.max_length, self.width):
                raise EmbeddingCacheError(f"the embedding of {text!r} is {tuple(emb.shape)}, but the cache holds "
                                          f"(L, D) = ({self.max_length}, {self.width})")
        if set(self.lengths) != set(self.embeddings):
            raise EmbeddingCacheError("every instruction of the cache needs its token length (lengths), and only "
                                      "those; rebuild the cache with scvc embed")

    # ---- contents ---------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.embeddings)

    def __contains__(self, instruction: object) -> bool:
        return instruction in self.embeddings

    @property
    def instructions(self) -> list[str]:
        return sorted(self.embeddings)

    def lookup(self, instructions: Sequence[str], device: torch.device | str | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Embeddings (B, L, D) float32 and padding mask (B, L) bool (True on tokens) of ``instructions``, in order.

        Raises :class:`MissingInstructionError` naming every instruction not in the cache."""
        if isinstance(instructions, str):
            raise TypeError("lookup takes a sequence of instructions (one per row), not one string")
        missing = sorted({i for i in instructions if i not in self.embeddings})
        if missing:
            where = self.path if self.path is not None else "CACHE.safetensors"
            raise MissingInstructionError(
                f"{len(missing)} instruction(s) not in the text embedding cache {where} (encoder {self.encoder}, "
                f"{len(self)} instructions): {missing}; add them with the encoder that made the cache: "
                f"{add_command(where, missing)}", missing)
        emb = torch.stack([self.embeddings[i] for i in instructions]).to(device=device, dtype=torch.float32)
        positions = torch.arange(self.max_length, device=emb.device)
        lengths = torch.tensor([self.lengths[i] for i in instructions], device=emb.device)
        return emb, positions[None, :] < lengths[:, None]

    # ---- combining ---------------------------------------------------------------------------------------------
    def check_compatible(self, encoder: str, width: int | None, max_length: int) -> None:
        """Refuse entries from another encoder, width or length than this cache's."""
        ours = {"encoder": self.encoder, "width": self.width, "max_length": self.max_length}
        theirs = {"encoder": encoder, "width": self.width if width is None else width, "max_length": max_length}
        differ = {k: (ours[k], theirs[k]) for k in ours if ours[k] != theirs[k]}
        if differ:
            where = self.path if self.path is not None else "the cache"
            listed = ", ".join(f"{k}: {a!r} here, {b!r} new" for k, (a, b) in differ.items())
            raise EmbeddingCacheError(
                f"{where} holds embeddings of another encoder setting ({listed}); "
                "one cache holds one encoder's embeddings: write to another --out, pass --overwrite to replace "
                "the cache, or --encoder-name to record a local copy under the cache's encoder name")

    def merged(self, other: EmbeddingCache) -> EmbeddingCache:
        """This cache with ``other``'s entries added (``other`` wins for an instruction in both)."""
        self.check_compatible(other.encoder, other.width, other.max_length)
        sources = [s for s in (self.source, other.source) if s]
        source = sources[0] if len(sources) == 1 else {"merged": [self.source, other.source]}
        return EmbeddingCache({**self.embeddings, **other.embeddings}, {**self.lengths, **other.lengths},
                              self.encoder, self.width, self.max_length, source, self.path)

    # ---- files ----------------------------------------------------------------------------------------------------
    def save(self, path: str | Path, dtype: str = "bfloat16") -> None:
        """Write the cache to ``path`` atomically, each embedding in ``dtype`` (bfloat16, float32 or float16)."""
        from safetensors.torch import save

        if dtype not in STORE_DTYPES:
            raise EmbeddingCacheError(f"dtype must be one of {sorted(STORE_DTYPES)}, got {dtype!r}")
        tensors = {i: e.detach().to("cpu", STORE_DTYPES[dtype]).contiguous() for i, e in self.embeddings.items()}
        metadata = {"scvc_format": FORMAT, "format_version": FORMAT_VERSION, "encoder": self.encoder,
                    "width": str(self.width), "max_length": str(self.max_length),
                    "lengths": json.dumps(self.lengths, sort_keys=True), "source": json.dumps(self.source)}
        write_atomic(path, save(tensors, metadata=metadata))
        self.path = Path(path)

    @classmethod
    def load(cls, path: str | Path) -> EmbeddingCache:
        """Read a cache written by :meth:`save` (``scvc embed``)."""
        from safetensors import SafetensorError, safe_open

        path = Path(path)
        if not path.is_file():
            raise EmbeddingCacheError(f"text embedding cache {path} does not exist; write it with scvc embed "
                                      "--encoder T5_DIR --instructions FILE --out " + shlex.quote(str(path)))
        try:
            with safe_open(str(path), framework="pt") as f:
                meta: Mapping[str, str] = f.metadata() or {}
                if meta.get("scvc_format") != FORMAT:
                    raise EmbeddingCacheError(f"{path} is not a text embedding cache written by scvc embed (its "
                                              f"metadata has scvc_format {meta.get('scvc_format')!r})")
                if meta.get("format_version") != FORMAT_VERSION:
                    raise EmbeddingCacheError(f"{path} has cache format version {meta.get('format_version')!r}, "
                                              f"this package reads {FORMAT_VERSION}; rebuild it with scvc embed")
                embeddings = {k: f.get_tensor(k) for k in f.keys()}
        except SafetensorError as exc:
            raise EmbeddingCacheError(f"{path} is not a readable safetensors file ({exc}); rebuild it with "
                                      "scvc embed") from None
        return cls(embeddings, {k: int(v) for k, v in json.loads(meta["lengths"]).items()}, meta["encoder"],
                   int(meta["width"]), int(meta["max_length"]), json.loads(meta.get("source", "{}")), path)


def lengths_from_zero_padding(embeddings: torch.Tensor) -> torch.Tensor:
    """(B,) number of positions up to the last non-zero row of (B, L, D) embeddings: the token count of embeddings
    zeroed past the instruction's tokens, as Predict2 writes them (a real token's T5 output is never exactly 0)."""
    nonzero = embeddings.ne(0).any(dim=-1)  # (B, L)
    positions = torch.arange(1, embeddings.shape[1] + 1, device=embeddings.device)
    return (nonzero * positions).amax(dim=1)


def save_merged(path: str | Path, new: EmbeddingCache, overwrite: bool = False, dtype: str = "bfloat16"
                ) -> EmbeddingCache:
    """Write ``new`` to ``path``, added to the cache already there unless ``overwrite`` (then it replaces it)."""
    path = Path(path)
    cache = new if overwrite or not path.exists() else EmbeddingCache.load(path).merged(new)
    cache.save(path, dtype)
    return cache
