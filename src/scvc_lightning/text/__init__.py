"""Instructions as the text embeddings a denoiser cross-attends to (``scvc embed``).

- :mod:`~scvc_lightning.text.cache`: :class:`~scvc_lightning.text.cache.EmbeddingCache`, one safetensors file of
  instruction -> (L, D) embeddings with the encoder's name, width and length, and its ``lookup``;
- :mod:`~scvc_lightning.text.t5`: the embeddings from a local T5 encoder directory through transformers, padded as
  Cosmos-Predict2 and Cosmos Policy pad them;
- :mod:`~scvc_lightning.text.released`: the released Cosmos Policy embeddings file (a pickle) imported into a cache;
- :mod:`~scvc_lightning.text.instructions`: the instructions to embed, from a text file or from pair shards.
"""
