"""SCVCModule: a LightningModule that trains any Cosmos-style denoiser with the selective consistency objective.

It wires a :class:`BlockSpec`, a frame codec, a denoiser and :class:`SelectiveConsistency`: per batch it builds
both branches' latent sequences, draws one (sigma, n) per pair, runs both branches in ONE batched forward, and
reduces the per-sample terms of Eq. (1). The constructor signature is the LightningCLI config.

A spec with blocks beyond frames (:meth:`BlockSpec.cosmos3_policy`: video latents and native action tokens) runs
the same step on packed (B, N) tensors (:class:`~scvc_lightning.blocks.BlockLayout`, built from the first batch's
shapes): the frames from the codec, each block from its normalised batch vector, a denoiser that takes blocks
(``takes_blocks``, e.g. :class:`~scvc_lightning.denoisers.Cosmos3Denoiser`) called with the layout.
"""

from __future__ import annotations

import copy
import functools
import math
import warnings
from typing import Any, Literal, Mapping

import lightning as L
import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import nn

from torchmetrics import MeanMetric

from scvc_lightning.metric_keys import ACTION_MAE_KEY, ACTION_MAE_PERTURBED_KEY, VS_MEAN_SUFFIX
from scvc_lightning.metrics import guard_sums, pooled_ratio
from scvc_lightning.blocks import SOURCES, BlockLayout, BlockSpec, FrameRole
from scvc_lightning.checkpoints import TRAINED_ON_KEY, TrainedOn, trained_on_of
from scvc_lightning.consistency import SelectiveConsistency, check_invariant_targets
from scvc_lightning.data import schema
from scvc_lightning.denoisers.base import Conditioning
from scvc_lightning.denoisers.reference import ReferenceDenoiser
from scvc_lightning.edm import HybridSchedule, NoiseSchedule, expand_like
from scvc_lightning.errors import SCVCError
from scvc_lightning.latents import LatentAssembler, SpaceToDepthCodec, VectorNormalizer
from scvc_lightning.preconditioning import EDMPreconditioning
from scvc_lightning.sampling import DEFAULT_SIGMA_CONDITIONING, denoise, sample
from scvc_lightning.seeding import derive_seed

CHECKPOINT_KEY = "scvc"
# validation action metric accumulators: sampled-chunk MAE and the mean-action predictor's, per view
ACTION_METRICS = ("nominal", "nominal_mean", "perturbed", "perturbed_mean")


class NonFiniteError(SCVCError, FloatingPointError):
    """A NaN or inf in a batch or in the loss; the message names the step and the sample keys."""


def _unsaved_arguments(**components: Any) -> list[str]:
    """Constructor arguments to keep out of ``hparams``.

    Under LightningCLI the hyperparameters are the parsed config (``class_path`` / ``init_args`` of the denoiser,
    codec and noise schedule), which lets ``load_from_checkpoint`` rebuild any architecture from a
    ``weights_only`` checkpoint. Built in Python, a component is a live object: it stays out (a module's weights
    are in the state dict, the sampler range in the checkpoint's ``scvc`` entry), and loading then needs it passed
    again (``load_for_inference(path, denoiser=...)``)."""
    try:
        from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters

        from_cli = _given_hyperparameters.get() is not None
    except ImportError:  # a Lightning without the CLI hand-over: treat as built in Python
        from_cli = False
    unsaved = ["optimizer", "scheduler"]  # callables; the optimizer state is in the checkpoint anyway
    if not from_cli:
        unsaved += [name for name, value in components.items() if value is not None]
    return unsaved


def run_record() -> dict[str, Any]:
    """The command line and code version a fit ran with, kept in its checkpoints (``scvc export`` reports it)."""
    import os
    import sys

    from scvc_lightning.runs import git_commit

    commit = git_commit(os.getcwd()) or git_commit(os.path.dirname(os.path.abspath(__file__)))
    program = os.path.basename(sys.argv[0]) if sys.argv else ""
    program = "scvc" if program in ("cli.py", "__main__.py") else program  # python -m scvc_lightning.cli
    return {"command": " ".join([program, *sys.argv[1:]]),
            "commit": None if commit is None else str(commit), "cwd": os.getcwd()}


# torch.compile backends model.compile accepts: inductor compiles (CPU and CUDA); aot_eager traces without codegen
# (the quick check that a denoiser compiles, and what the tests use)
COMPILE_BACKENDS = ("inductor", "aot_eager", "eager")


def _default_optimizer(params):
    return torch.optim.AdamW(params, lr=3e-4, weight_decay=0.01)


class SCVCModule(L.LightningModule):
    """Selective Cross-View Consistency training of a world action model.

    Args:
        denoiser: any :class:`~scvc_lightning.denoisers.Denoiser` (default: :class:`ReferenceDenoiser`).
        block_spec: a preset name (``cosmos_scene_only``, ``cosmos_wrist``, ...) or a BlockSpec dict.
        codec: the image frame codec (default: space-to-depth with factor 8, no weights).
        lambda_cv, ramp_fraction, frames, noise, pairing: the objective (see :class:`SelectiveConsistency`);
            ``lambda_cv: 0.0`` is the camera-augmented control.
        sigma_data: EDM's data standard deviation: the loss weight and the default denoiser's preconditioner (a
            given denoiser with another ``sigma_data`` is refused). None: the denoiser's own, else 0.5.
            The parameterisation itself (EDM, or Cosmos-Predict2's rectified flow) is the denoiser's
            ``preconditioning`` (:mod:`scvc_lightning.preconditioning`); the objective takes its loss weight, and
            the sampler its default kind, from it.
        noise_schedule: the training noise levels (default :class:`~scvc_lightning.edm.HybridSchedule`, Cosmos
            Policy's; :class:`~scvc_lightning.edm.LogNormalSchedule` is EDM's). The sampler covers the same range.
        sigma_conditioning: the noise level the clean conditioning frames are given (Cosmos-Predict2: 1e-4).
        sample_sigma_min, sample_sigma_max: the sampler's range; None takes it from ``noise_schedule``
            (:meth:`~scvc_lightning.edm.NoiseSchedule.sampling_range`).
        rollout_actions: ``"conditioning"`` (default, Cosmos Policy): a rollout row's action chunk enters as a
            clean input and is not supervised, so the policy never imitates the noise injected into rollouts; its
            future frames and value are still trained. ``"supervised"``: rollout actions are targets like demos'.
        optimizer, scheduler: LightningCLI callables (``class_path`` / ``init_args``); no optimizer gives AdamW
            (lr 3e-4, weight decay 0.01).
        check_invariant_targets: assert bitwise-identical invariant targets across a pair's branches every step.
            With :class:`PairDataModule` batches this holds by construction for every shipped layout (a pair
            stores its action chunk, proprio and value once, and the wrist image once for both slots); it guards
            data modules that build the two branches separately.
        num_sample_steps: steps of the deterministic sampler used by ``predict``, the policy and the validation
            action metric.
        sampler: ``"euler"`` (one evaluation per step, Cosmos-Predict2's) or ``"heun"`` (EDM's Algorithm 1, a
            second evaluation per step but the last); None: the parameterisation's default, Euler for both. Euler
            is EDM's default here by measurement: on the shipped shards Heun's sampled chunks were further from the
            demonstrations (val/action_mae 0.19 vs 0.13 at 1,000 steps) and failed more episodes.
        val_action_batches: held-out batches on which each validation samples action chunks and logs
            ``val/action_mae`` (nominal view), ``val/action_mae_perturbed`` (the held-out camera of each pair) and
            their ratios to the training mean-action predictor (``..._vs_mean``); 0 turns it off, None uses all.
        noise_seed: seeds the per-step noise generator (with the global step and rank), so a resumed run draws
            the same noise. (Named apart from the data module's ``seed``: LightningCLI merges both into one
            hyperparameter namespace.)
        single_view: train on the nominal view alone (every row single-view, no consistency term): the
            reference policy that the control and the method start from (paper Sec. V-C).
        use_stored_latents: take image latents from the batch when the shards store them (``scvc render
            --latents``; :mod:`scvc_lightning.data.latent_shards`), after checking at ``setup`` that they were made
            by this module's codec; False always encodes the images with the codec.
        init_weights: a checkpoint (``scvc fit`` output) whose weights (its ``state_dict``: the EMA average when
            the run used EMA) and normalisation statistics initialise this module, as the paper's arms start from one
            base checkpoint. The checkpoint's statistics are kept (the weights were trained in those units), with a
            warning when the training shards' own differ. Ignored when resuming with ``--ckpt_path``.
        augmentation: photometric augmentation of the training images, drawn independently per sample and view
            and applied alike to a view's current and future image (:class:`scvc_lightning.augment.
            PhotometricAugmentation`, the authors' recipe); seeded by (noise_seed, step, rank); None (default)
            trains on the rendered pixels. Validation, the guard and the policy see unaugmented images.
        compile: compile the denoiser with ``torch.compile`` and this backend (``inductor``; null, the default,
            runs it eagerly), in place so that checkpoints keep their keys. Measured on 2 CPU cores (issue 27,
            ``python -m scvc_lightning.benchmarks.step_options --compile``): no gain for the reference denoiser's
            step (its time is in small matmuls and the objective), after 55 to 90 s of compilation; it is there for
            a GPU and for larger denoisers. The computed values are the eager ones up to float rounding
            (``tests/test_step_equivalence.py``).
    """

    def __init__(
        self,
        denoiser: nn.Module | None = None,
        block_spec: str | dict = "cosmos_scene_only",
        codec: nn.Module | None = None,
        lambda_cv: float = 2.0,
        ramp_fraction: float = 0.02,
        frames: Literal["invariant", "invariant_and_covariant"] = "invariant",
        noise: Literal["shared", "independent"] = "shared",
        pairing: Literal["matched", "derangement"] = "matched",
        sigma_data: float | None = None,
        noise_schedule: NoiseSchedule | None = None,
        sigma_conditioning: float = DEFAULT_SIGMA_CONDITIONING,
        sample_sigma_min: float | None = None,
        sample_sigma_max: float | None = None,
        rollout_actions: Literal["conditioning", "supervised"] = "conditioning",
        optimizer: OptimizerCallable | None = None,
        scheduler: LRSchedulerCallable | None = None,
        check_invariant_targets: bool = True,
        num_sample_steps: int = 8,
        sampler: Literal["heun", "euler"] | None = None,
        val_action_batches: int | None = None,
        noise_seed: int = 0,
        single_view: bool = False,
        use_stored_latents: bool = True,
        init_weights: str | None = None,
        augmentation: nn.Module | None = None,
        compile: str | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=_unsaved_arguments(denoiser=denoiser, codec=codec,
                                                            noise_schedule=noise_schedule,
                                                            augmentation=augmentation))
        if rollout_actions not in ("conditioning", "supervised"):
            raise ValueError(f"rollout_actions must be 'conditioning' or 'supervised', got {rollout_actions!r}")
        if not sigma_conditioning > 0:
            raise ValueError(f"sigma_conditioning must be > 0 (c_noise = ln(sigma) / 4), got {sigma_conditioning}")
        if compile is not None and compile not in COMPILE_BACKENDS:
            raise ValueError(f"compile={compile!r}: use null (eager) or a torch.compile backend of {COMPILE_BACKENDS}")
        if val_action_batches is not None and val_action_batches < 0:
            raise ValueError(f"val_action_batches must be >= 0 or None (all), got {val_action_batches}")
        self.block_spec = BlockSpec.coerce(block_spec)
        takes_blocks = bool(getattr(denoiser, "takes_blocks", False))
        if self.block_spec.blocks and not takes_blocks:
            raise ValueError(f"the block spec has blocks {[b.name for b in self.block_spec.blocks]} beside its frames, "
                             f"but the denoiser ({type(denoiser).__name__ if denoiser is not None else 'the default'}) "
                             "takes latent frames only; use a denoiser that takes blocks "
                             "(scvc_lightning.denoisers.Cosmos3Denoiser) or a frame preset")
        if takes_blocks and not self.block_spec.blocks:
            raise ValueError(f"{type(denoiser).__name__} generates blocks beside the frames (video latents and action "
                             "tokens), but the block spec has frames only; use a spec with blocks "
                             "(model.block_spec: cosmos3_policy)")
        if denoiser is None:
            denoiser = ReferenceDenoiser(num_frames=self.block_spec.num_frames, sigma_data=sigma_data)
        own = getattr(denoiser, "sigma_data", None)
        if own is not None and sigma_data is not None and float(own) != float(sigma_data):
            raise ValueError(f"the denoiser preconditions with sigma_data={own} but model.sigma_data={sigma_data} "
                             "weights the loss; set both to the same value (model.denoiser.init_args.sigma_data)")
        # a denoiser that does not name its parameterisation is taken to be EDM-preconditioned at its sigma_data
        preconditioning = getattr(denoiser, "preconditioning", None) or EDMPreconditioning(
            float(own if own is not None else (sigma_data if sigma_data is not None else 0.5)))
        sigma_data = preconditioning.sigma_data
        self.denoiser = denoiser
        self.codec = codec if codec is not None else SpaceToDepthCodec(8)
        self.noise_schedule = noise_schedule if noise_schedule is not None else HybridSchedule()
        self.objective = SelectiveConsistency(self.block_spec, lambda_cv, ramp_fraction, frames, noise, pairing,
                                              sigma_data, self.noise_schedule, preconditioning)
        self.sigma_conditioning = float(sigma_conditioning)
        low, high = self.noise_schedule.sampling_range(self.block_spec.num_frames)
        self.sample_sigma_min = float(sample_sigma_min) if sample_sigma_min is not None else low
        self.sample_sigma_max = float(sample_sigma_max) if sample_sigma_max is not None else high
        if not 0 < self.sample_sigma_min < self.sample_sigma_max:
            raise ValueError(f"the sampler range must satisfy 0 < sample_sigma_min < sample_sigma_max, got "
                             f"[{self.sample_sigma_min}, {self.sample_sigma_max}]")
        self.rollout_actions = rollout_actions
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.check_targets = check_invariant_targets
        self.num_sample_steps = num_sample_steps
        sampler = preconditioning.default_sampler if sampler is None else sampler
        if sampler not in ("heun", "euler"):
            raise ValueError(f"sampler must be 'heun' or 'euler', got {sampler!r}")
        self.sampler = sampler
        self.val_action_batches = val_action_batches
        self.noise_seed = noise_seed
        self.normalizer: VectorNormalizer | None = None
        self.frame_shape: tuple[int, int, int] | None = None
        self.vector_shapes: dict[str, tuple[int, ...]] | None = None  # e.g. actions (K, A), from the first batch
        self._layout: BlockLayout | None = None  # a spec with blocks: its packing, from the first batch's shapes
        self._warned_ramp = False
        self.single_view = single_view
        self.use_stored_latents = use_stored_latents
        self.action_metrics = nn.ModuleDict({name: MeanMetric() for name in ACTION_METRICS})
        self.augmentation = augmentation
        self.compile_backend = compile
        self._compiled = False
        self._init_weights_stats: dict | None = None
        self.trained_on: TrainedOn | None = None  # what the weights were trained on (checkpoints.TrainedOn)
        self._init_trained_on: TrainedOn | None = None
        self._run_record: dict[str, Any] | None = None  # the command and commit of the fit (run_record)
        if init_weights is not None:
            self.load_initial_weights(init_weights)

    def __deepcopy__(self, memo: dict[int, Any]) -> "SCVCModule":
        """A copy of the network and its state that shares the trainer and the optimizer and scheduler factories.

        Weight averaging copies the module (``AveragedModel(pl_module)``). LightningCLI's factories keep the CLI
        that built them, and the CLI keeps the trainer, which under DDP's subprocess launcher holds the child
        processes and their locks: copying them fails (``cannot pickle '_thread.lock' object``) at the start of
        every multi-process ``scvc fit`` with EMA. An average needs weights, not a trainer or an optimizer."""
        for shared in (self.optimizer_factory, self.scheduler_factory, self._trainer):
            if shared is not None:
                memo[id(shared)] = shared
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        new.__dict__.update(copy.deepcopy(self.__dict__, memo))
        return new

    def load_initial_weights(self, path: str) -> None:
        """Copy weights, normalisation and shapes from a checkpoint of the same architecture (``weights_only``)."""
        import os

        if not os.path.isfile(path):
            raise FileNotFoundError(f"init_weights: no checkpoint at {path!r}")
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        missing, unexpected = self.load_state_dict(checkpoint["state_dict"], strict=False)
        missing = [k for k in missing if not k.startswith("action_metrics.")]
        if missing or unexpected:
            raise ValueError(f"init_weights {path}: the checkpoint does not match this architecture "
                             f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
        self.on_load_checkpoint(checkpoint)
        self._init_trained_on = self.trained_on
        self._init_weights_stats = {"path": path}

    # ---- setup and checkpoint state -----------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        if self.compile_backend is not None and not self._compiled:  # in place: the state_dict keys stay the same
            self.denoiser.compile(backend=self.compile_backend, dynamic=True)
            self._compiled = True
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        stats = datamodule.normalization_stats() if datamodule is not None and hasattr(
            datamodule, "normalization_stats") else None
        if self.use_stored_latents and datamodule is not None and hasattr(datamodule, "stored_latents"):
            self._check_stored_latents(datamodule.stored_latents())
        if stage == "fit" and self._run_record is None:
            self._run_record = run_record()
        if stage == "fit" and datamodule is not None and hasattr(datamodule, "training_summary"):
            summary = datamodule.training_summary([f.name for f in self.block_spec.frames])
            if summary is not None:
                self.trained_on = summary.merged(self._init_trained_on)
                check = getattr(self.denoiser, "check_instructions", None)
                if check is not None:
                    check(summary.instructions)
        if self.normalizer is None:
            if stats is not None:
                self.set_normalization(stats)
            return
        if self._init_weights_stats is not None and stats is not None:
            changed = self.normalizer.differs_from(stats)
            if changed:
                warnings.warn(f"init_weights {self._init_weights_stats['path']}: keeping its normalisation "
                              f"statistics (the weights were trained in those units), which differ from these "
                              f"training shards' for {changed}", stacklevel=2)
            self._init_weights_stats = None

    def _check_stored_latents(self, record: Mapping[str, Any] | None) -> None:
        """Stored latents are used only if this module's codec made them (same weights fingerprint)."""
        if record is None:
            return
        from scvc_lightning.data.latent_shards import codec_fingerprint

        own = codec_fingerprint(self.codec)
        if own != record["fingerprint"]:
            raise ValueError(
                f"the shards store latents made by {record['codec']} {record.get('init') or ''} (weights "
                f"fingerprint {record['fingerprint'][:12]}), but this model's codec {type(self.codec).__name__} has "
                f"fingerprint {own[:12]}; train with the codec that made them (model.codec), re-encode the shards "
                "(scvc render --config ... --latents YOUR_FIT_CONFIG), or set model.use_stored_latents: false")

    def set_normalization(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        self.normalizer = VectorNormalizer(stats)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[CHECKPOINT_KEY] = {
            "block_spec": self.block_spec.to_dict(),
            "normalization": None if self.normalizer is None else self.normalizer.to_dict(),
            "frame_shape": None if self.frame_shape is None else list(self.frame_shape),
            "vector_shapes": None if self.vector_shapes is None else {k: list(v) for k, v in self.vector_shapes.items()},
            "sampler": {"sigma_min": self.sample_sigma_min, "sigma_max": self.sample_sigma_max,
                        "sigma_conditioning": self.sigma_conditioning, "num_steps": self.num_sample_steps,
                        "kind": self.sampler},
            TRAINED_ON_KEY: None if self.trained_on is None else self.trained_on.to_dict(),
            "run": self._run_record,
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get(CHECKPOINT_KEY)
        if state is None:
            raise KeyError(f"checkpoint has no {CHECKPOINT_KEY!r} entry: it was not written by SCVCModule")
        stored = BlockSpec.from_dict(state["block_spec"])
        if stored != self.block_spec:
            raise ValueError(f"checkpoint BlockSpec {stored.to_dict()} differs from the module's {self.block_spec.to_dict()}")
        if state["normalization"] is not None:
            self.set_normalization(state["normalization"])
        self._layout = None  # rebuilt from the stored shapes at first use
        if state["frame_shape"] is not None:
            self.frame_shape = tuple(state["frame_shape"])
        if state.get("vector_shapes"):
            self.vector_shapes = {k: tuple(v) for k, v in state["vector_shapes"].items()}
        if state.get(TRAINED_ON_KEY) is not None:
            self.trained_on = trained_on_of(checkpoint)
        if state.get("run") is not None and self._run_record is None:
            self._run_record = dict(state["run"])
        sampler = state.get("sampler")
        if sampler is not None:  # the range the network was trained for, however the module was built
            self.sample_sigma_min, self.sample_sigma_max = float(sampler["sigma_min"]), float(sampler["sigma_max"])
            self.sigma_conditioning = float(sampler["sigma_conditioning"])

    # ---- latent assembly ----------------------------------------------------------------------------------------
    def assembler(self, batch: Mapping[str, Any]) -> LatentAssembler:
        if self.normalizer is None:
            raise RuntimeError(
                "SCVCModule has no normalisation statistics: train with PairDataModule (they come from the "
                "training shards' index), load a checkpoint, or call set_normalization(stats)"
            )
        if self.vector_shapes is None:
            self.vector_shapes = {k: tuple(batch[k].shape[1:]) for k in schema.VECTOR_KEYS if k in batch}
        if self.frame_shape is None:
            h, w = batch[schema.IMAGE_CURRENT].shape[-2:]
            self.frame_shape = tuple(self.codec.latent_shape(int(h), int(w)))
            expected = getattr(self.denoiser, "frame_shape", None)
            if expected is not None and tuple(expected) != self.frame_shape:
                raise ValueError(
                    f"images of {h}x{w} give latent frames {self.frame_shape} through the codec, but the denoiser "
                    f"expects {tuple(expected)}; set the denoiser's frame_channels/height/width to match"
                )
            check = getattr(self.denoiser, "check_latents", None)  # a denoiser that knows what it can take
            if check is not None:
                layout = ", ".join(f"{f.index} {f.name}" for f in self.block_spec.frames)
                try:
                    check(self.block_spec.num_frames, self.frame_shape,
                          layout=f"[{layout}] (images of {h}x{w} through {type(self.codec).__name__})")
                except ValueError:
                    self.frame_shape = None
                    raise
        return LatentAssembler(self.block_spec, self.codec, self.normalizer, self.frame_shape,
                               use_stored=self.use_stored_latents)

    def block_layout(self, batch: Mapping[str, Any] | None = None) -> BlockLayout | None:
        """The packing of a spec with blocks (None for frames only), from the frame and vector shapes: known after
        the first batch or from a checkpoint; ``batch`` sets them when they are not yet known."""
        if not self.block_spec.blocks:
            return None
        if self._layout is None:
            if (self.frame_shape is None or self.vector_shapes is None) and batch is not None:
                self.assembler(batch)
            if self.frame_shape is None or self.vector_shapes is None:
                raise RuntimeError("the block layout needs the frame and vector shapes: run a batch through the module "
                                   "(or load a checkpoint written after training) first")
            layout = BlockLayout.of(self.block_spec, self.frame_shape, self.vector_shapes)
            check = getattr(self.denoiser, "check_layout", None)
            if check is not None:
                check(layout)
            self._layout = layout
        return self._layout

    def latent_shape(self, num_rows: int) -> tuple[int, ...]:
        """The shape of ``num_rows`` latent sequences: (B, T, C, H, W), or packed (B, N) for a spec with blocks."""
        layout = self.block_layout()
        if layout is not None:
            return layout.shape(num_rows)
        if self.frame_shape is None:
            raise RuntimeError("the module does not know its latent frame shape yet: run a batch through it first")
        return (int(num_rows), self.block_spec.num_frames, *self.frame_shape)

    def network(self) -> Any:
        """The denoiser as the samplers call it, ``(x_sigma, sigma, cond)``: itself, or bound to the block layout."""
        layout = self.block_layout()
        return self.denoiser if layout is None else functools.partial(self.denoiser, layout=layout)

    def assemble(self, asm: LatentAssembler, batch: Mapping[str, Any], views: torch.Tensor,
                 rows: torch.Tensor) -> torch.Tensor:
        """Clean latents of ``views`` for batch ``rows``: the frame sequence (N, T, C, H, W), or, for a spec with
        blocks, it packed with each block's normalised batch vector (N, total elements)."""
        frames = asm.assemble(batch, views, rows)
        layout = self.block_layout(batch)
        if layout is None:
            return frames
        rows = rows.to(frames.device)
        blocks = {b.name: self.normalizer.normalize(b.key, batch[b.key][rows].float()) for b in self.block_spec.blocks}
        return layout.pack(frames, blocks)

    def read_vector(self, asm: LatentAssembler, latents: torch.Tensor, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """A vector output (frame or block, by name or source) of ``latents`` back in raw units, (N, *shape)."""
        layout = self.block_layout()
        if layout is None:
            return asm.read_vector(latents, name, shape)
        frames, blocks = layout.unpack(latents)
        for b in self.block_spec.blocks:
            if name in (b.name, b.source):
                return self.normalizer.denormalize(b.key, blocks[b.name].reshape(latents.shape[0], *shape))
        return asm.read_vector(frames, name, shape)

    def frame_layout(self) -> tuple[tuple[str, ...], tuple[int, ...]]:
        """Per frame its kind ("blank", "image", "vector") and the length of the vector tiled into it (else 0)."""
        kinds, lengths = [], []
        for f in self.block_spec.frames:
            kind, key = SOURCES[f.source]
            kinds.append(kind)
            shape = (self.vector_shapes or {}).get(key) if kind == "vector" else None
            lengths.append(math.prod(shape) if shape else (1 if kind == "vector" else 0))
        return tuple(kinds), tuple(lengths)

    def _action_frame_mask(self) -> torch.Tensor:
        """The action chunk's entries: (T,) over frames, or (N,) over a layout's elements."""
        layout = self.block_layout()
        if layout is None:
            return torch.tensor([f.source == "action" for f in self.block_spec.frames], device=self.device)
        return layout.per_element(layout.entry_flags(lambda seg: seg.source == "action")).to(self.device)

    def conditioning(self, batch: Mapping[str, Any], rows: torch.Tensor,
                     conditioning_mask: torch.Tensor | None = None) -> Conditioning:
        """The :class:`Conditioning` of batch ``rows``; ``conditioning_mask`` (len(rows), T) for per-row clean frames
        ((len(rows), N) per element for a spec with blocks)."""
        text = batch.get(schema.LANGUAGE)
        emb = batch.get(schema.TEXT_EMBEDDINGS)
        text_mask = batch.get(schema.TEXT_MASK)
        layout = self.block_layout(batch)
        if layout is not None:  # per element of the packed blocks; frame kinds do not apply
            return Conditioning(
                frame_roles=layout.role_ids(self.device),
                conditioning_mask=(self.objective.masks(layout).conditioning if conditioning_mask is None
                                   else conditioning_mask),
                text=None if text is None else [text[i] for i in rows.tolist()],
                text_embeddings=None if emb is None else emb[rows.to(emb.device)].to(self.device),
                text_mask=None if text_mask is None else text_mask[rows.to(text_mask.device)].to(self.device))
        kinds, lengths = self.frame_layout()
        return Conditioning(
            frame_roles=self.block_spec.role_ids(self.device),
            conditioning_mask=self.objective.conditioning_mask if conditioning_mask is None else conditioning_mask,
            text=None if text is None else [text[i] for i in rows.tolist()],
            text_embeddings=None if emb is None else emb[rows.to(emb.device)].to(self.device),
            text_mask=None if text_mask is None else text_mask[rows.to(text_mask.device)].to(self.device),
            frame_kinds=kinds,
            vector_lengths=lengths,
        )

    def noise_generators(self, stream: int, index: int) -> tuple[torch.Generator, torch.Generator]:
        """Noise and permutation generators seeded by (seed, stream, index, rank): a resumed run redraws the same.

        ``stream``: 0 training, 1 validation, 2 test, 3 predict, 4 held-out action sampling; ``index``: the step or
        batch index. Public so that a benchmark can draw a training step's noise exactly as ``training_step`` does."""
        rank = self.global_rank if self._trainer is not None else 0
        seed = derive_seed(self.noise_seed, stream, int(index), rank)
        return torch.Generator(device=self.device).manual_seed(seed), torch.Generator().manual_seed(seed)

    def _check_finite(self, batch: Mapping[str, Any]) -> None:
        for key in schema.VECTOR_KEYS:
            x = batch.get(key)
            if x is not None and not bool(torch.isfinite(x).all()):
                rows = (~torch.isfinite(x)).flatten(1).any(-1).nonzero().flatten().tolist()
                keys = [batch[schema.KEY][r] for r in rows] if schema.KEY in batch else rows
                raise NonFiniteError(f"step {self.global_step}: NaN/inf in batch entry {key!r} of samples {keys}")

    def _check_targets(self, batch: Mapping[str, Any], target_0: torch.Tensor, target_pp: torch.Tensor,
                       pair_rows: torch.Tensor) -> None:
        """Invariant targets of a pair's two branches must agree. Vector frames and the wrist image are stored once
        per pair, so with PairDataModule batches this holds by construction; it is checked (on the image-sourced
        invariant frames, the only ones two branches can disagree on) for data modules that build the views apart."""
        image_invariant = torch.tensor([f.role is FrameRole.INVARIANT and SOURCES[f.source][0] == "image"
                                        for f in self.block_spec.frames], device=self.device)
        if not bool(image_invariant.any()) or not pair_rows.numel():
            return
        layout = self.block_layout()
        if layout is not None:  # the frames of the packed blocks
            target_0, target_pp = layout.unpack(target_0)[0], layout.unpack(target_pp)[0]
        keys = batch.get(schema.KEY)
        check_invariant_targets(target_0[pair_rows], target_pp, image_invariant,
                                torch.ones(pair_rows.numel(), dtype=torch.bool, device=self.device),
                                keys=None if keys is None else [keys[i] for i in pair_rows.tolist()],
                                frame_names=[f.name for f in self.block_spec.frames])

    # ---- the objective ------------------------------------------------------------------------------------------
    def pair_forward(self, batch: Mapping[str, Any], generator: torch.Generator | None = None,
                     total_steps: int | None = None, perm_generator: torch.Generator | None = None) -> dict[str, Any]:
        """Both branches in one batched forward; returns the per-sample terms and what the monitors need.

        ``generator`` draws the noise (on the module's device), ``perm_generator`` (CPU) the derangement."""
        self._check_finite(batch)
        asm = self.assembler(batch)
        layout = self.block_layout(batch)
        masks = self.objective.masks(layout)
        is_demo = batch[schema.IS_PAIR].to(self.device).bool()
        is_pair = torch.zeros_like(is_demo) if self.single_view else is_demo
        batch_size = is_pair.shape[0]
        perm = self.objective.pair_permutation(is_pair, generator=perm_generator)
        pair_rows = is_pair.nonzero().flatten()
        all_rows = torch.arange(batch_size, device=self.device)
        target_0 = self.assemble(asm, batch, torch.zeros(batch_size, dtype=torch.long), all_rows)  # (B, T, C, H, W)
        target_pp = self.assemble(asm, batch, torch.ones(pair_rows.numel(), dtype=torch.long), perm[pair_rows])
        if self.check_targets and self.objective.pairing == "matched":
            self._check_targets(batch, target_0, target_pp, pair_rows)
        # a rollout row's action chunk is a clean input, not a target (Cosmos Policy's world-model samples)
        unsupervised = torch.zeros(batch_size, masks.conditioning.shape[0], dtype=torch.bool, device=self.device)
        if self.rollout_actions == "conditioning":
            unsupervised = (~is_demo)[:, None] & self._action_frame_mask()[None]
        cond_0 = masks.conditioning[None] | unsupervised  # (B, T), or (B, N) over a layout's elements
        cond_rows = torch.cat([cond_0, cond_0[pair_rows]])  # pair rows are demos: the shared mask
        draw = self.objective.draw_noise(target_0, generator=generator)
        sigma_pp, noise_pp = draw.sigma_p[pair_rows], draw.noise_p[pair_rows]
        x_sigma = target_0 + expand_like(draw.sigma_0, target_0) * draw.noise_0
        sigma, rows, clean = draw.sigma_0, all_rows, target_0
        if pair_rows.numel():  # the perturbed branch of every pair row, in the same forward
            x_sigma = torch.cat([x_sigma, target_pp + expand_like(sigma_pp, target_pp) * noise_pp])
            sigma, rows = torch.cat([sigma, sigma_pp]), torch.cat([rows, perm[pair_rows]])
            clean = torch.cat([clean, target_pp])
        cond = self.conditioning(batch, rows, conditioning_mask=cond_rows)
        denoised = denoise(self.network(), x_sigma, sigma, clean, cond, self.sigma_conditioning)  # ONE forward
        denoised_0, denoised_pp = denoised[:batch_size], denoised[batch_size:]
        denoised_p, target_p, sigma_p = denoised_0, target_0, draw.sigma_0  # single-view rows: the nominal branch
        if pair_rows.numel():
            denoised_p, target_p, sigma_p = denoised_0.clone(), target_0.clone(), draw.sigma_0.clone()
            denoised_p[pair_rows] = denoised_pp
            target_p[pair_rows] = target_pp
            sigma_p[pair_rows] = sigma_pp
        step = int(self.global_step) if self._trainer is not None else 0
        terms = self.objective(denoised_0, target_0, denoised_p, target_p, draw.sigma_0, sigma_p, is_pair,
                               step=step, total_steps=total_steps,
                               unsupervised=unsupervised if bool(unsupervised.any()) else None, layout=layout)
        return {"terms": terms, "is_pair": is_pair, "pair_rows": pair_rows, "denoised_0": denoised_0,
                "denoised_p": denoised_p, "target_0": target_0, "target_p": target_p}

    def _total_steps(self) -> int | None:
        if self._trainer is None or not self.trainer.training:
            return None  # the ramp only matters while fitting; outside it lambda is the configured value
        total = self.trainer.estimated_stepping_batches
        if total is None or not math.isfinite(total):
            if self.objective.ramp_fraction > 0 and self.objective.lambda_cv > 0 and not self._warned_ramp:
                warnings.warn("the number of optimizer steps is unknown (set trainer.max_steps): lambda is not "
                              "ramped", stacklevel=2)
                self._warned_ramp = True
            return None
        return int(total)

    def augmented(self, batch: Mapping[str, Any], index: int) -> Mapping[str, Any]:
        """The batch with its scene images through ``augmentation`` (a copy; the wrist camera is left as it is)."""
        if self.augmentation is None:
            return batch
        if self.use_stored_latents and schema.LATENT_KEYS[schema.IMAGE_CURRENT] in batch:
            raise ValueError("model.augmentation changes pixels, but these shards store image latents that would be "
                             "used instead; set model.use_stored_latents: false (or train without augmentation)")
        rank = self.global_rank if self._trainer is not None else 0
        current, future = self.augmentation(batch[schema.IMAGE_CURRENT], batch[schema.IMAGE_FUTURE],
                                            seed=derive_seed(self.noise_seed, "augment", int(index), rank))
        return {**batch, schema.IMAGE_CURRENT: current, schema.IMAGE_FUTURE: future}

    def _shared_step(self, batch: Mapping[str, Any], stage: str, index: int) -> torch.Tensor:
        stream = {"train": 0, "val": 1, "test": 2}[stage]
        if stage == "train":
            batch = self.augmented(batch, index)
        generator, perm_generator = self.noise_generators(stream, index)
        out = self.pair_forward(batch, generator=generator, total_steps=self._total_steps(),
                                perm_generator=perm_generator)
        terms = out["terms"]
        loss = terms.loss.mean()
        if not bool(torch.isfinite(loss)):
            bad = (~torch.isfinite(terms.loss)).nonzero().flatten().tolist()
            keys = [batch[schema.KEY][i] for i in bad] if schema.KEY in batch else bad
            raise NonFiniteError(f"{stage} step {self.global_step}: non-finite loss {loss.item()} from samples {keys}")
        batch_size = terms.loss.shape[0]
        pr = out["pair_rows"]
        log = dict(batch_size=batch_size, on_step=stage == "train", on_epoch=stage != "train", sync_dist=stage != "train")
        self.log(f"{stage}/loss", loss, prog_bar=True, **log)
        self.log(f"{stage}/loss_supervised", terms.supervised.mean(), **log)
        self.log(f"{stage}/loss_consistency", terms.consistency.mean(), **log)
        self.log(f"{stage}/pair_fraction", out["is_pair"].float().mean(), **log)
        if stage == "train":
            self.log("train/lambda_cv", terms.lambda_cv, **log)
        # The training monitor is the guard ratio of matched, same-noise pairs; under a derangement the branches
        # show different states and under independent noise different noise, so it would measure something else.
        comparable = self.objective.pairing == "matched" and self.objective.noise == "shared"
        if pr.numel() and comparable:
            num, den = guard_sums(out["denoised_0"][pr], out["denoised_p"][pr], out["target_0"][pr],
                                        out["target_p"][pr], self.objective.masks(self.block_layout()).covariant)
            ratio = pooled_ratio(num.detach(), den)
            if bool(torch.isfinite(ratio)):
                self.log(f"{stage}/covariant_guard", ratio, **log)
        return loss

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        return self._shared_step(batch, "train", int(self.global_step))

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        loss = self._shared_step(batch, "val", batch_idx)  # same noise for every validation pass
        if self.val_action_batches is None or batch_idx < self.val_action_batches:
            self._update_action_metrics(batch, batch_idx)
        return loss

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        return self._shared_step(batch, "test", batch_idx)

    # ---- the validation action metric -----------------------------------------------------------------------------
    @torch.no_grad()
    def sampled_action_errors(self, batch: Mapping[str, Any], generator: torch.Generator) -> dict[str, torch.Tensor]:
        """Per-row MAE (raw units) of action chunks sampled as the policy samples them, from each row's nominal view
        and (pair rows) its perturbed view, beside the training mean-action predictor's. Values (N,) per key."""
        asm = self.assembler(batch)
        b = batch[schema.ACTIONS].shape[0]
        rows = torch.arange(b, device=self.device)
        is_pair = batch[schema.IS_PAIR].to(self.device).bool()
        pair_rows = rows[is_pair]
        views = torch.cat([torch.zeros(b, dtype=torch.long), torch.ones(pair_rows.numel(), dtype=torch.long)])
        all_rows = torch.cat([rows, pair_rows])
        clean = self.assemble(asm, batch, views, all_rows)
        latents = sample(self.network(), clean, self.conditioning(batch, all_rows), self.num_sample_steps,
                         sigma_min=self.sample_sigma_min, sigma_max=self.sample_sigma_max, generator=generator,
                         sigma_conditioning=self.sigma_conditioning, heun=self.sampler == "heun")
        truth = batch[schema.ACTIONS].to(self.device).float()[all_rows]  # (N, K, A)
        predicted = self.read_vector(asm, latents, "action", tuple(truth.shape[1:]))
        error = (predicted - truth).abs().flatten(1).mean(1)
        out = {"nominal": error[:b], "perturbed": error[b:]}
        mean = self.normalizer.mean.get(schema.ACTIONS)
        if mean is not None:
            mean_error = (mean.to(truth)[None, None] - truth).abs().flatten(1).mean(1)
            out["nominal_mean"], out["perturbed_mean"] = mean_error[:b], mean_error[b:]
        return out

    def _update_action_metrics(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        generator, _ = self.noise_generators(4, batch_idx)  # fixed per held-out batch: every validation the same noise
        for name, values in self.sampled_action_errors(batch, generator).items():
            if values.numel():
                self.action_metrics[name].update(values)

    def on_validation_epoch_end(self) -> None:
        metrics = self.action_metrics
        names = {"nominal": ACTION_MAE_KEY, "perturbed": ACTION_MAE_PERTURBED_KEY}
        for view, key in names.items():
            if metrics[view].update_count == 0:
                continue
            value = metrics[view].compute()
            self.log(key, value, sync_dist=False)
            if metrics[f"{view}_mean"].update_count:
                self.log(key + VS_MEAN_SUFFIX, value / metrics[f"{view}_mean"].compute(), sync_dist=False)
        for metric in metrics.values():
            metric.reset()

    # ---- inference ------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def pair_targets(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Both views' clean latent sequences (B, T, C, H, W) (packed (B, N) for a spec with blocks) and ``is_pair``
        (B,); rows that are not pairs get their nominal view in both slots."""
        asm = self.assembler(batch)
        is_pair = batch[schema.IS_PAIR].to(self.device).bool()
        rows = torch.arange(is_pair.shape[0], device=self.device)
        target_0 = self.assemble(asm, batch, torch.zeros(rows.numel(), dtype=torch.long), rows)
        return target_0, self.assemble(asm, batch, is_pair.long(), rows), is_pair

    @torch.no_grad()
    def denoise_pairs(self, batch: Mapping[str, Any], sigma: torch.Tensor, noise: torch.Tensor) -> dict[str, torch.Tensor]:
        """x0 predictions of both views of every row at a given sigma (B,) and shared noise (B, T, C, H, W)
        (:meth:`latent_shape`).

        Rows that are not pairs get their nominal view in both slots. Used by the guard and the verifiers."""
        target_0, target_p, is_pair = self.pair_targets(batch)
        b = is_pair.shape[0]
        rows = torch.arange(b, device=self.device)
        s = expand_like(sigma.to(self.device), target_0)
        noise = noise.to(self.device)
        clean = torch.cat([target_0, target_p])
        cond = self.conditioning(batch, torch.cat([rows, rows]))
        denoised = denoise(self.network(), torch.cat([target_0 + s * noise, target_p + s * noise]),
                           torch.cat([sigma, sigma]).to(self.device), clean, cond, self.sigma_conditioning)
        return {"denoised_0": denoised[:b], "denoised_p": denoised[b:], "target_0": target_0, "target_p": target_p,
                "is_pair": is_pair}

    @torch.no_grad()
    def predict_latents(self, batch: Mapping[str, Any], view: int = 0, generator: torch.Generator | None = None,
                        num_steps: int | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Sample the latent sequence given the conditioning frames of ``view``; (B, T, C, H, W), or packed (B, N).

        The initial noise comes from ``generator`` or, per row, from ``noise`` (unit variance, of
        :meth:`latent_shape`)."""
        asm = self.assembler(batch)
        b = batch[schema.ACTIONS].shape[0]
        rows = torch.arange(b, device=self.device)
        clean = self.assemble(asm, batch, torch.full((b,), view, dtype=torch.long), rows)
        return sample(self.network(), clean, self.conditioning(batch, rows), num_steps or self.num_sample_steps,
                      sigma_min=self.sample_sigma_min, sigma_max=self.sample_sigma_max, generator=generator,
                      sigma_conditioning=self.sigma_conditioning, noise=noise, heun=self.sampler == "heun")

    def decode_outputs(self, batch: Mapping[str, Any], latents: torch.Tensor) -> dict[str, torch.Tensor]:
        """Read the action chunk, future proprio, value and future scene back out of sampled latents (frames, or the
        packed blocks of a spec with blocks: the action block is the chunk)."""
        asm = self.assembler(batch)
        layout = self.block_layout(batch)
        frames = latents if layout is None else layout.unpack(latents)[0]
        out: dict[str, torch.Tensor] = {}
        keys = {"action": schema.ACTIONS, "future_proprio": schema.PROPRIO_FUTURE, "value": schema.VALUE}
        for e in self.block_spec.entries:
            if e.source in keys:
                key = keys[e.source]
                out[key] = self.read_vector(asm, latents, e.name, tuple(batch[key].shape[1:]))
            elif e.source in ("future_scene", "future_wrist"):
                out[e.name] = self.codec.decode(frames[:, e.index])
        return out

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        generator, _ = self.noise_generators(3, batch_idx)
        latents = self.predict_latents(batch, view=0, generator=generator)
        out = self.decode_outputs(batch, latents)
        out[schema.KEY] = batch.get(schema.KEY)
        return out

    # ---- optimisation -----------------------------------------------------------------------------------------------
    def configure_optimizers(self):
        factory = self.optimizer_factory if self.optimizer_factory is not None else _default_optimizer
        optimizer = factory(self.parameters())
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    # ---- loading ------------------------------------------------------------------------------------------------------
    @classmethod
    def load_for_inference(cls, path: str, map_location: str | torch.device = "cpu", **overrides) -> "SCVCModule":
        """Load a checkpoint written by ``scvc fit`` with ``weights_only=True``, in eval mode.

        With weight averaging in the run (``WarmupEMA``, ``EMAWeightAveraging``), the checkpoint's ``state_dict``
        holds the EMA weights, so these are what you get. The denoiser and codec are rebuilt from the config
        LightningCLI stored in the checkpoint; ``overrides`` replace constructor arguments."""
        overrides.setdefault("init_weights", None)  # the checkpoint already holds the trained weights
        module = cls.load_from_checkpoint(path, map_location=map_location, weights_only=True, **overrides)
        return module.eval()
