"""Callbacks that the DDP test names by class path in a config, so its subprocesses can import them."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import lightning as L
import torch

from scvc_lightning.data import schema


class RankRecorder(L.Callback):
    """Writes ``rank{R}.json`` into ``out_dir``: the sample keys this rank trained on and a digest of its weights.

    The digest is a sha256 over the raw bytes of every parameter in name order, so two ranks agree exactly or not.
    """

    def __init__(self, out_dir: str) -> None:
        self.out_dir = Path(out_dir)
        self.keys: list[list[str]] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.keys.append(list(batch[schema.KEY]))

    def on_train_end(self, trainer, pl_module) -> None:
        digest = hashlib.sha256()
        for name, param in sorted(pl_module.named_parameters()):
            digest.update(name.encode())
            digest.update(param.detach().to(torch.float32).contiguous().numpy().tobytes())
        self.out_dir.mkdir(parents=True, exist_ok=True)
        record = {"rank": trainer.global_rank, "world_size": trainer.world_size, "global_step": trainer.global_step,
                  "batches": self.keys, "param_sha256": digest.hexdigest()}
        (self.out_dir / f"rank{trainer.global_rank}.json").write_text(json.dumps(record))
