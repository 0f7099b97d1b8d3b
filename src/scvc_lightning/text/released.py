"""The released Cosmos Policy embeddings file (``libero_t5_embeddings.pkl``) imported into an :class:`EmbeddingCache`.

The release ships its T5 embeddings as a Python pickle: a dict {instruction: tensor (1, 512, 1024) bfloat16}, one
per LIBERO task instruction, made by the ``google-t5/t5-11b`` encoder and zeroed past each instruction's tokens.
A pickle can run code when it is read, so this is the one place the package unpickles, only behind
``scvc embed --import-released-pickle`` (for a file you trust), and even then through an unpickler that builds
nothing but dicts, strings and CPU tensors (storages read back with ``torch.load(weights_only=True)``): anything
else in the file is refused. The token counts are not in the file; they are read back from the zero padding.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any, Callable

import torch

from scvc_lightning.runs import sha256_file
from scvc_lightning.text.cache import EmbeddingCache, EmbeddingCacheError, lengths_from_zero_padding, save_merged
from scvc_lightning.text.t5 import RELEASED_ENCODER


def _storage_from_bytes(data: bytes) -> Any:
    """A pickled tensor's storage (``torch.save`` bytes inside the pickle), read back without unpickling."""
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


# what a pickled {str: CPU tensor} dict refers to, and nothing else: tensors are rebuilt by torch's own function,
# their storages by the weights-only reader above
_REBUILT_BY_TORCH = {("torch._utils", "_rebuild_tensor_v2"), ("collections", "OrderedDict")}
_REPLACED: dict[tuple[str, str], Callable[..., Any]] = {("torch.storage", "_load_from_bytes"): _storage_from_bytes}


class _TensorDictUnpickler(pickle.Unpickler):  # unpickle-ok: find_class admits tensor rebuilds and dicts only
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _REPLACED:
            return _REPLACED[(module, name)]
        if (module, name) in _REBUILT_BY_TORCH:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"the file refers to {module}.{name}, which a dict of text embeddings does not "
                                     "need; refused")


def read_released_pickle(path: str | Path) -> dict[str, torch.Tensor]:
    """The {instruction: tensor} dict of the released embeddings file, unpickled with the restricted unpickler."""
    path = Path(path)
    if not path.is_file():
        raise EmbeddingCacheError(f"{path} does not exist; pass the release's libero_t5_embeddings.pkl")
    try:
        with open(path, "rb") as f:
            data = _TensorDictUnpickler(f).load()  # unpickle-ok: dicts, str, tensors only; --import-released-pickle
    except (pickle.UnpicklingError, EOFError, ValueError, RuntimeError) as exc:
        raise EmbeddingCacheError(f"{path} is not the release's embeddings pickle ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                             for k, v in data.items()):
        raise EmbeddingCacheError(f"{path} does not hold a dict {{instruction: tensor}} as the release's "
                                  "libero_t5_embeddings.pkl does")
    return data


def import_released_pickle(path: str | Path, encoder: str = RELEASED_ENCODER) -> EmbeddingCache:
    """The released embeddings as a cache: each (1, L, D) or (L, D) tensor as (L, D), its token count read from
    the zero padding, the file's sha256 recorded."""
    path = Path(path)
    data = read_released_pickle(path)
    if not data:
        raise EmbeddingCacheError(f"{path} holds no embeddings")
    rows = {}
    for text, emb in data.items():
        if emb.dim() == 3 and emb.shape[0] == 1:
            emb = emb[0]
        if emb.dim() != 2:
            raise EmbeddingCacheError(f"{path}: the embedding of {text!r} is {tuple(data[text].shape)}; the release "
                                      "stores (1, L, D) per instruction")
        rows[text] = emb
    shapes = {tuple(e.shape) for e in rows.values()}
    if len(shapes) != 1:
        raise EmbeddingCacheError(f"{path}: the embeddings have different shapes {sorted(shapes)}")
    (max_length, width), = shapes
    texts = sorted(rows)
    counts = lengths_from_zero_padding(torch.stack([rows[t] for t in texts]))
    source = {"kind": "released-pickle", "file": str(path.resolve()), "sha256": sha256_file(path),
              "stored_dtype": str(next(iter(rows.values())).dtype).removeprefix("torch."),
              "lengths": "read from the zero padding"}
    return EmbeddingCache({t: rows[t] for t in texts}, {t: int(n) for t, n in zip(texts, counts)}, encoder, width,
                          max_length, source)


def import_into_cache(out: str | Path, path: str | Path, *, overwrite: bool = False, encoder: str = RELEASED_ENCODER,
                      store_dtype: str = "bfloat16") -> EmbeddingCache:
    """Add the released embeddings to the cache at ``out`` (replace it with ``overwrite``) and return it."""
    return save_merged(out, import_released_pickle(path, encoder), overwrite, store_dtype)
