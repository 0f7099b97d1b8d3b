"""Instruction embeddings attached to pair batches: each row's ``language`` looked up in an ``scvc embed`` cache.

Cosmos-Predict2 and Cosmos Policy cross-attend to T5-XXL embeddings of the instruction (L = 512 tokens, zero past
the instruction's tokens, width 1024). They are computed once into a cache (:mod:`scvc_lightning.text.cache`,
``scvc embed``) and looked up here, in the main process, for every batch a :class:`~scvc_lightning.data.loader.
PairLoader` delivers: the batch gains ``text_embeddings`` float32 (B, L, D) and ``text_mask`` bool (B, L) (True on
tokens; :mod:`scvc_lightning.data.schema`). The cache is read once, lazily, so the attacher itself is a path and
pickles for spawned workers (it never runs in one). An instruction not in the cache raises
:class:`~scvc_lightning.text.cache.MissingInstructionError`, naming it and the ``scvc embed`` command that adds it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

from scvc_lightning.data import schema


class TextEmbeddingAttacher:
    """Adds ``text_embeddings`` and ``text_mask`` of each row's instruction to a collated batch.

    Args:
        path: the cache written by ``scvc embed`` (a safetensors file).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._cache: Any = None

    @property
    def cache(self) -> Any:
        """The :class:`~scvc_lightning.text.cache.EmbeddingCache`, read on first use."""
        if self._cache is None:
            from scvc_lightning.text.cache import EmbeddingCache

            self._cache = EmbeddingCache.load(self.path)
        return self._cache

    def check(self, instructions: Iterable[str]) -> None:
        """Raise :class:`~scvc_lightning.text.cache.MissingInstructionError` for any of ``instructions`` the cache
        lacks (before training starts, rather than at the batch that first shows one)."""
        missing = sorted({i for i in instructions if i not in self.cache})
        if missing:
            self.cache.lookup(missing)  # raises, naming every one and the command that adds them

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        embeddings, mask = self.cache.lookup(list(batch[schema.LANGUAGE]))
        return {**batch, schema.TEXT_EMBEDDINGS: embeddings, schema.TEXT_MASK: mask}

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_cache": None}  # a worker that unpickles it reads the file itself
