"""PairDataModule: stream same-state pair shards into the two-branch batches of :mod:`scvc_lightning.data.schema`.

The module wires the pieces of the data package: the shard index (:mod:`~scvc_lightning.data.shards`), the
training and held-out streams of one rank (:mod:`~scvc_lightning.data.streams`: equal batches on every rank, rank
and world size passed in explicitly), the fault policy (:mod:`~scvc_lightning.data.faults`), collation
(:mod:`~scvc_lightning.data.collate`) and the stateful loader that resumes an epoch exactly
(:mod:`~scvc_lightning.data.loader`). Every rank yields ``samples_per_epoch // world_size // batch_size``
training batches per epoch, and every held-out sample once per validation pass.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import lightning as L
import numpy as np
import torch

from scvc_lightning.data import schema
from scvc_lightning.data.faults import SkippedSample, SkippedSamplesWarning, nonfinite_samples
from scvc_lightning.data.latent_shards import stored_latents
from scvc_lightning.data.loader import PairLoader
from scvc_lightning.data.shards import REGENERATE_HINT, ShardError, ShardIndex, load_index, merge_stats, verify_shards
from scvc_lightning.data.streams import PairHeldoutStream, PairTrainStream
from scvc_lightning.data.text import TextEmbeddingAttacher
from scvc_lightning.latents import released_statistics

log = logging.getLogger(__name__)


class PairDataModule(L.LightningDataModule):
    """Same-state pair shards (``index.json`` + tars) as training and held-out batches.

    Args:
        shards: directory holding ``index.json`` and the shards (written by ``scvc render``).
        batch_size: training samples per batch and rank. Default 16 fits the reference transformer on one GPU.
        num_workers: DataLoader worker processes per rank (0: read in the main process).
        shuffle_buffer: per-worker sample shuffle buffer (webdataset ``shuffle``); 0 or 1 turns it off.
        samples_per_epoch: training samples per epoch over all ranks; None uses the number of training samples
            in the index. Each rank yields ``samples_per_epoch // world_size // batch_size`` batches.
        resample: draw training shards with replacement in every worker (webdataset's resampled-shards style)
            instead of splitting them disjointly over ranks and workers.
        on_corrupt: ``"strict"`` stops at the first bad sample naming shard and sample; ``"skip"`` drops bad
            samples and reports every one (``skipped_samples``, plus a warning at each epoch end).
        heldout_batch_size: held-out batch size; None uses ``batch_size``.
        seed: integer seed of shard order and sample shuffling (never ``shardshuffle=True``).
        pin_memory: pin batches for faster host-to-GPU copies.
        include_wrist: add the ``wrist_current`` / ``wrist_future`` keys (every sample must carry them).
        verify: check at ``setup``: ``"counts"`` (default) stats each shard against its indexed size, cheap;
            ``"full"`` also hashes every file and verifies every sample; ``"none"`` skips the check. Streaming
            always checks per-sample checksums and per-shard sample counts.
        worker_start_method: DataLoader multiprocessing context ("fork", "spawn", "forkserver"); None is the
            platform default. Both are correct here, because rank and world size are passed explicitly.
        rollout_fraction: the share of every training batch taken by single-view rollout rows (e.g. 0.5, the
            authors' recipe: half demo pairs, half rollouts), rounded to whole rows; None (default) keeps the
            shards' own mix (the shipped Lift shards: about 2% rollout rows). The rollout rows are those of kind
            ``rollout`` in the shards' ``manifest.jsonl``; they cycle when there are fewer than the batches use.
        text_cache: an instruction embedding cache written by ``scvc embed`` (safetensors); every batch then gains
            ``text_embeddings`` (B, L, D) float32 and ``text_mask`` (B, L) bool of each row's instruction
            (:mod:`scvc_lightning.data.text`), what Cosmos-Predict2's cross-attention takes. ``setup`` refuses
            shards whose instructions the cache lacks, naming them and the ``scvc embed`` command that adds them.
            None (default): batches carry the instructions as text only.
        normalization: the action and proprio normalisation statistics as a file instead of the training shards'
            min and max: Cosmos Policy's released ``libero_dataset_statistics.json`` (``actions_min`` /
            ``actions_max``, ``proprio_min`` / ``proprio_max``, ... per feature;
            :func:`scvc_lightning.latents.released_statistics`), so post-training keeps the units the released
            weights were trained in. The future proprio is normalised with the proprio statistics and the value
            (already in [-1, 1]) is left as it is, as the release does. None (default): the shards' statistics.
    """

    def __init__(
        self,
        shards: str = "shards",
        batch_size: int = 16,
        num_workers: int = 2,
        shuffle_buffer: int = 256,
        samples_per_epoch: int | None = None,
        resample: bool = False,
        on_corrupt: Literal["strict", "skip"] = "strict",
        heldout_batch_size: int | None = None,
        seed: int = 0,
        pin_memory: bool = False,
        include_wrist: bool = False,
        verify: Literal["counts", "full", "none"] = "counts",
        worker_start_method: Literal["fork", "spawn", "forkserver"] | None = None,
        rollout_fraction: float | None = None,
        text_cache: str | None = None,
        normalization: str | None = None,
    ) -> None:
        super().__init__()
        checks = {"batch_size": batch_size >= 1, "num_workers": num_workers >= 0, "shuffle_buffer": shuffle_buffer >= 0,
                  "samples_per_epoch": samples_per_epoch is None or samples_per_epoch >= 1,
                  "heldout_batch_size": heldout_batch_size is None or heldout_batch_size >= 1}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"PairDataModule: {name}={locals()[name]!r} is out of range "
                                 "(sizes >= 1, num_workers and shuffle_buffer >= 0)")
        if on_corrupt not in ("strict", "skip"):
            raise ValueError(f"PairDataModule: on_corrupt must be 'strict' or 'skip', got {on_corrupt!r}")
        if verify not in ("counts", "full", "none"):
            raise ValueError(f"PairDataModule: verify must be 'counts', 'full' or 'none', got {verify!r}")
        num_rollout = 0 if rollout_fraction is None else int(round(rollout_fraction * batch_size))
        if rollout_fraction is not None and not 0 < num_rollout < batch_size:
            raise ValueError(f"PairDataModule: rollout_fraction={rollout_fraction} of batch_size={batch_size} gives "
                             f"{num_rollout} rollout rows; use a fraction that leaves at least one row of each kind "
                             "(or null for the shards' own mix)")
        self.save_hyperparameters()
        self.shards = shards
        self.batch_size, self.num_workers, self.shuffle_buffer = batch_size, num_workers, shuffle_buffer
        self.samples_per_epoch, self.resample, self.on_corrupt = samples_per_epoch, resample, on_corrupt
        self.heldout_batch_size = heldout_batch_size or batch_size
        self.seed, self.pin_memory, self.include_wrist = seed, pin_memory, include_wrist
        self.verify, self.worker_start_method = verify, worker_start_method
        self.rollout_fraction, self.num_rollout_rows = rollout_fraction, num_rollout
        self.text = None if text_cache is None else TextEmbeddingAttacher(text_cache)
        self.normalization = normalization
        self.skipped_samples: list[SkippedSample] = []
        self._index: ShardIndex | None = None
        self._verified = False
        self._train: PairTrainStream | None = None
        self._heldout: PairHeldoutStream | None = None

    @property
    def index(self) -> ShardIndex:
        """The shard index (read on first use); a missing directory or index raises with the render command."""
        if self._index is None:
            self._index = load_index(Path(self.shards))
        return self._index

    def normalization_stats(self) -> dict[str, dict[str, np.ndarray]]:
        """min / max / mean / std per vector key over the training shards only (from the index), or the
        ``normalization`` file's statistics when one is given.

        A NaN or inf in any training sample makes its shard's running sums non-finite; that is refused here,
        naming the shard, the key and the samples, because it would otherwise turn every batch's loss NaN."""
        if self.normalization is not None:
            return released_statistics(self.normalization)
        entries = self.index.entries(schema.SPLIT_TRAIN)
        bad = [(e, key) for e in entries for key, s in e["stats"].items()
               if not all(np.isfinite(np.asarray(s[f], dtype=np.float64)).all() for f in ("min", "max", "sum"))]
        if bad:
            lines = [f"shard {self.index.path(e)}: {key!r} in samples {nonfinite_samples(self.index.path(e), key)}"
                     for e, key in bad]
            raise ShardError("NaN/inf in training data (normalisation statistics would be non-finite):\n  "
                             + "\n  ".join(lines) + f"\nFix: {REGENERATE_HINT}, or remove the shard from the index")
        return merge_stats(entries)

    def training_summary(self, layout: Sequence[str] = ()) -> Any:
        """What these shards train a policy on (:class:`~scvc_lightning.checkpoints.TrainedOn`, from the shard
        directory's ``manifest.jsonl`` and ``render_config.json``); None for shards without them."""
        from scvc_lightning.checkpoints import training_summary

        return training_summary(Path(self.shards), layout)

    def stored_latents(self) -> dict | None:
        """Which codec made the latents stored in the shards (the index's ``latents`` record), or None."""
        return stored_latents(Path(self.shards))

    def _rank_and_world(self) -> tuple[int, int]:
        trainer = self.trainer
        if trainer is not None:
            return trainer.global_rank, trainer.world_size
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def _verify(self) -> None:
        if self._verified or self.verify == "none":
            return
        report = verify_shards(Path(self.shards), level=self.verify)
        if not report.ok:
            if self.on_corrupt == "strict":
                report.raise_if_failed()
            message = "; ".join(report.problems)
            log.warning("shard verification found problems; on_corrupt='skip' will drop the affected samples: %s",
                        message)
            warnings.warn(f"shard verification ({self.verify}): {message}", SkippedSamplesWarning, stacklevel=2)
        self._verified = True

    def train_num_batches(self, world_size: int) -> int:
        """Training batches per rank and epoch for ``world_size`` ranks."""
        total = self.samples_per_epoch if self.samples_per_epoch is not None else self.index.num_samples("train")
        num_batches = total // world_size // self.batch_size
        if num_batches < 1:
            raise ValueError(f"PairDataModule: samples_per_epoch={total} over world_size={world_size} ranks gives "
                             f"no full batch of batch_size={self.batch_size}; raise samples_per_epoch or lower "
                             "batch_size")
        return num_batches

    def rollout_keys(self) -> frozenset[str]:
        """The keys of the training split's single-view rollout rows, from the shards' ``manifest.jsonl``."""
        import json

        manifest = Path(self.shards) / "manifest.jsonl"
        if not manifest.is_file():
            raise ShardError(f"{manifest} is missing: rollout_fraction needs the shards' manifest (written by scvc "
                             "render) to tell rollout rows from demo pairs; render the shards with scvc render")
        keys = set()
        with open(manifest) as f:
            for line in f:
                if line.strip():
                    row = json.loads(line)
                    if row.get("kind") == schema.KIND_ROLLOUT and row.get("split", "train") == schema.SPLIT_TRAIN:
                        keys.add(row["key"])
        return frozenset(keys)

    def build_train_dataset(self, rank: int, world_size: int) -> PairTrainStream:
        return PairTrainStream(self.index, rank=rank, world_size=world_size, batch_size=self.batch_size,
                               num_batches=self.train_num_batches(world_size), shuffle_buffer=self.shuffle_buffer,
                               seed=self.seed, resample=self.resample, on_corrupt=self.on_corrupt,
                               include_wrist=self.include_wrist,
                               rollout_keys=self.rollout_keys() if self.num_rollout_rows else None,
                               num_rollout_rows=self.num_rollout_rows)

    def build_heldout_dataset(self, rank: int, world_size: int) -> PairHeldoutStream:
        return PairHeldoutStream(self.index, rank=rank, world_size=world_size, batch_size=self.heldout_batch_size,
                                 on_corrupt=self.on_corrupt, include_wrist=self.include_wrist)

    def setup(self, stage: str | None = None) -> None:
        self._verify()
        if self.text is not None:
            self._check_instructions()
        rank, world_size = self._rank_and_world()
        if stage in (None, "fit"):
            self._train = self.build_train_dataset(rank, world_size)
        if stage in (None, "fit", "validate", "test", "predict") and self.index.entries(schema.SPLIT_HELDOUT):
            self._heldout = self.build_heldout_dataset(rank, world_size)

    def _check_instructions(self) -> None:
        """Every instruction of the shards' manifest (when they have one) must be in the text cache."""
        import json

        manifest = Path(self.shards) / "manifest.jsonl"
        if not manifest.is_file():
            return  # shards without a manifest: each batch's lookup names what is missing
        with open(manifest) as f:
            instructions = {json.loads(line).get("language") for line in f if line.strip()}
        self.text.check(sorted(i for i in instructions if isinstance(i, str)))

    def _epoch(self) -> int:
        trainer = self.trainer
        return trainer.current_epoch if trainer is not None else 0

    def _loader(self, dataset: PairTrainStream | PairHeldoutStream, epoch_fn: Callable[[], int] | None
                ) -> PairLoader:
        context = self.worker_start_method if self.num_workers > 0 else None
        return PairLoader(dataset, skipped=self.skipped_samples, epoch_fn=epoch_fn, num_workers=self.num_workers,
                          pin_memory=self.pin_memory, multiprocessing_context=context, transform=self.text)

    def train_dataloader(self) -> PairLoader:
        if self._train is None:
            self.setup("fit")
        assert self._train is not None
        return self._loader(self._train, self._epoch if self.trainer is not None else None)

    def val_dataloader(self) -> PairLoader | list:
        if self._heldout is None:
            if not self.index.entries(schema.SPLIT_HELDOUT):
                warnings.warn(f"{self.shards}: no held-out shards in the index, so there is no validation set",
                              UserWarning, stacklevel=2)
                return []
            self.setup("validate")
        assert self._heldout is not None
        return self._loader(self._heldout, None)

    def test_dataloader(self) -> PairLoader | list:
        """The held-out pairs (``scvc test`` reports the objective and guard on them)."""
        return self.val_dataloader()

    def predict_dataloader(self) -> PairLoader | list:
        """The held-out pairs (``scvc predict`` samples action chunks and future scenes for them)."""
        return self.val_dataloader()
