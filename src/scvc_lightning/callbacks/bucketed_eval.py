"""BucketedEval: closed-loop success per camera bucket every N training steps (paper Sec. V-C, during ``fit``).

A small version of ``scvc eval`` inside training, through the same driver table
(:data:`scvc_lightning.evaluation.driver.BENCHMARKS`): the config is built by the benchmark's config class, the cells
are the benchmark's plan and each episode runs through the benchmark's evaluator with the live module as policy,
so its numbers match a later ``scvc eval`` of the same weights with the same settings. Under DDP rank r runs cells
``r::world_size`` and the results are gathered with ``torch.distributed.all_gather_object``, so every rank logs the
same values: ``eval/<bucket>/success`` per bucket and ``eval/success`` over every episode.

Weights: ``"ema"`` evaluates the running average of Lightning's ``EMAWeightAveraging`` (or any
``WeightAveraging``) callback when the run has one, i.e. the weights the checkpoint's ``state_dict`` will hold;
without one, and with ``"current"``, the module's live weights.
"""

from __future__ import annotations

import contextlib
from typing import Any, Literal, Sequence

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from typing_extensions import override

from scvc_lightning.callbacks.ema import averaged_weights
from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.data.text import TextEmbeddingAttacher
from scvc_lightning.evaluation.config import WorkerSettings
from scvc_lightning.evaluation.driver import DEFAULT_BENCHMARK, benchmark_of, load_eval_config
from scvc_lightning.evaluation.policy import SCVCPolicy
from scvc_lightning.evaluation.rollout import policy_options


def rank_cells(cells: Sequence[EvalCell], rank: int, world_size: int) -> list[EvalCell]:
    """The cells rank ``rank`` of ``world_size`` runs: every ``world_size``-th, from its rank."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank must be in [0, world_size), got rank={rank}, world_size={world_size}")
    return list(cells[rank::world_size])


def bucket_success(results: Sequence[tuple[str, bool]]) -> dict[str, float]:
    """Success rate per bucket and over everything (``""``) from (bucket, success) pairs."""
    if not results:
        raise ValueError("no evaluation results to summarise")
    rates: dict[str, float] = {}
    for bucket in sorted({b for b, _ in results}):
        mine = [ok for b, ok in results if b == bucket]
        rates[bucket] = sum(mine) / len(mine)
    rates[""] = sum(ok for _, ok in results) / len(results)
    return rates


class BucketedEval(Callback):
    """Run a bucketed closed-loop evaluation every ``every_n_steps`` optimizer steps and log its success rates.

    Args:
        every_n_steps: evaluate when ``trainer.global_step`` is a positive multiple of this.
        tasks: robosuite tasks (``scvc_lightning.sim.env.TASKS``); with another benchmark, what its config's
            ``tasks`` means (None: that benchmark's default).
        buckets: ``nominal`` and/or carve-spec bucket names.
        official_tasks: LIBERO-Plus ``task_classification.json``; None = the packaged copy of the benchmark's.
        carve: carve spec YAML; None = the packaged default.
        tuples_per_bucket: official camera tuples per bucket, spread over its range (None = all).
        trials: episodes per (task, camera) cell. Default 2 keeps an in-training check to seconds per cell;
            the paper's comparisons use 10 (``scvc eval``).
        max_steps: step limit per task (one int for every task, or a mapping).
        num_execute_steps: open-loop actions per chunk (None = the whole chunk).
        num_sample_steps: sampler steps per chunk (None = the module's).
        chunk_size: K of the action chunk; None (default) uses the module's trained K, another value is refused.
        seed: base seed of the initial states (``scvc eval``'s ``seed``).
        weights: ``"ema"`` or ``"current"`` (module docstring).
        benchmark: the benchmark of :data:`scvc_lightning.evaluation.driver.BENCHMARKS` (``robosuite``, or
            ``liberoplus`` with its extra installed).
        options: further keys of that benchmark's eval config (e.g. ``{suites: [libero_goal], base_tasks: [...]}``
            for LIBERO-Plus; the image convention and ``proprio_layout`` of a Cosmos Policy model); episodes run
            one at a time in this process.
        text_cache: an ``scvc embed`` cache: the policy looks up each task's instruction in it (``scvc eval``'s
            ``text_cache``); None: the data module's ``text_cache`` when it has one, else text only.
    """

    def __init__(
        self,
        every_n_steps: int = 1000,
        tasks: list[str] | None = None,
        buckets: list[str] | None = None,
        official_tasks: str | None = None,
        carve: str | None = None,
        tuples_per_bucket: int | None = 1,
        trials: int = 2,
        max_steps: int | dict[str, int] = 150,
        num_execute_steps: int | None = None,
        num_sample_steps: int | None = None,
        chunk_size: int | None = None,
        seed: int = 0,
        weights: Literal["ema", "current"] = "ema",
        benchmark: str = DEFAULT_BENCHMARK,
        options: dict[str, Any] | None = None,
        text_cache: str | None = None,
    ) -> None:
        super().__init__()
        if every_n_steps < 1:
            raise ValueError(f"BucketedEval: every_n_steps must be >= 1, got {every_n_steps}")
        if weights not in ("ema", "current"):
            raise ValueError(f"BucketedEval: weights must be 'ema' or 'current', got {weights!r}")
        self.every_n_steps, self.weights = every_n_steps, weights
        settings = {"benchmark": benchmark, "tasks": list(tasks) if tasks is not None else (
            ["Lift"] if benchmark == DEFAULT_BENCHMARK else None),
            "buckets": list(buckets) if buckets is not None else [NOMINAL_BUCKET], "official_tasks": official_tasks,
            "carve": carve, "tuples_per_bucket": tuples_per_bucket, "trials": trials, "seed": seed,
            "num_execute_steps": num_execute_steps, "num_sample_steps": num_sample_steps, "chunk_size": chunk_size,
            "weights": weights, "workers": 1, "batch_size": 1, "text_cache": text_cache, **(options or {})}
        if isinstance(max_steps, dict):
            settings["max_steps"] = dict(max_steps)
        else:  # one limit for every task (robosuite) or suite (LIBERO-Plus)
            probe = load_eval_config({k: v for k, v in settings.items() if k != "max_steps"}, "BucketedEval")
            settings["max_steps"] = {key: int(max_steps) for key in probe.step_limit_keys()}
        self.config = load_eval_config(settings, "BucketedEval")
        # planned now, so that a bad bucket or a missing task file fails at construction, not hours into fit
        self.cells = benchmark_of(self.config).plan_cells(self.config)
        self.last_eval_step = -1
        self.last_results: dict[str, float] = {}

    # ---- which weights -------------------------------------------------------------------------------------------
    def evaluation_weights(self, trainer: L.Trainer, pl_module: L.LightningModule):
        """A context in which ``pl_module`` holds the weights to evaluate (override to evaluate something else)."""
        if self.weights == "current":
            return contextlib.nullcontext(pl_module)
        return averaged_weights(trainer, pl_module, self)

    # ---- hooks ---------------------------------------------------------------------------------------------------
    @override
    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        step = int(trainer.global_step)
        if step == 0 or step % self.every_n_steps or step == self.last_eval_step:
            return
        rates = self.evaluate(trainer, pl_module)
        for bucket, rate in rates.items():
            key = "eval/success" if bucket == "" else f"eval/{bucket}/success"
            pl_module.log(key, rate, on_step=True, on_epoch=False, batch_size=1)
        self.last_eval_step = step
        self.last_results = rates

    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule) -> dict[str, float]:
        """Run this rank's cells, gather every rank's results, return the success rates (every rank the same)."""
        mine: list[tuple[str, bool]] = []
        options = policy_options(self.config)
        attached = getattr(getattr(trainer, "datamodule", None), "text", None)
        if options["text_cache"] is None and isinstance(attached, TextEmbeddingAttacher):
            options["text_cache"] = attached.cache  # the embeddings the model trains on
        with self.evaluation_weights(trainer, pl_module) as module:
            policy = SCVCPolicy(module, weights=self.weights, **options)
            evaluator = benchmark_of(self.config).evaluator(WorkerSettings(self.config, ckpt=""), policy=policy)
            try:
                for cell in rank_cells(self.cells, trainer.global_rank, trainer.world_size):
                    record, _ = evaluator.run(cell)
                    mine.append((cell.bucket, record.success))
            finally:
                evaluator.close()
        if trainer.world_size > 1 and torch.distributed.is_available() and torch.distributed.is_initialized():
            gathered: list[list[tuple[str, bool]] | None] = [None] * trainer.world_size
            torch.distributed.all_gather_object(gathered, mine)
            results = [r for part in gathered for r in (part or [])]
        else:
            results = mine
        return bucket_success(results)

    # ---- checkpoint state ----------------------------------------------------------------------------------------
    @override
    def state_dict(self) -> dict[str, Any]:
        return {"last_eval_step": self.last_eval_step, "last_results": dict(self.last_results)}

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.last_eval_step = int(state_dict["last_eval_step"])
        self.last_results = dict(state_dict["last_results"])
