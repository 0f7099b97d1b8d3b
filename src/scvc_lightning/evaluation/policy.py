"""A trained :class:`~scvc_lightning.module.SCVCModule` as a closed-loop policy (paper Sec. III, Sec. VI-A).

From one observation the policy builds the clean conditioning frames of the Cosmos Policy layout (blank, current
proprio, current scene image; plus the wrist image for the 9-frame layout), samples the latent sequence with the
few-step deterministic sampler from a seeded generator, and reads the action chunk (K, A) back in raw units.
It then executes the first ``num_execute_steps`` actions of the chunk open loop (default: all K = 16) before it
asks for the next observation. The decoded predicted future scene and value come back with every chunk.

Policy contract (what :func:`~scvc_lightning.evaluation.rollout.run_episode` relies on):

1. ``reset(seed)`` once per episode: clears the action queue and reseeds the sampler's noise generator, so the
   same episode seed gives the same chunks.
2. While ``needs_observation`` is True, call ``plan(obs)`` with the current :class:`Observation`; then call
   ``next_action()`` once per environment step. ``act(obs)`` does both.
3. The observation is what the policy is allowed to see: the third-person scene image (uint8 (H, W, 3) at
   :attr:`SCVCPolicy.image_size`, rendered after ``sim.forward()`` as the training frames were, in the env's
   orientation), the proprio vector in raw units (P,), the instruction, and the wrist image for wrist-enabled
   layouts. Camera parameters never reach the model.

Sampling fills the batch format of :mod:`scvc_lightning.data.schema`: the observed image goes to view slot 0 (and
is copied to slot 1, which sampling ignores); the targets (actions, future proprio, value, future images) are
zeros of the right shapes, since sampling replaces every non-conditioning frame with noise.

Conventions (each one setting, identity by default): an :class:`~scvc_lightning.data.conventions.ImageConvention`
turns each observed image into the model's (Cosmos Policy: rendered at 256 px, flipped vertically, JPEG quality
95, resized to 224 px, optionally its test-time centre crop), so the env renders at the convention's source size;
a text embedding cache (``scvc embed``) adds the instruction's ``text_embeddings`` and ``text_mask`` to the batch,
and an instruction it lacks is refused by name with the command that adds it; ``proprio_layout`` names how the
evaluation reads proprio from the env (``scvc``: the package's 8-d state; ``cosmos_policy``: the release's 9-d
``robot_states``, :data:`scvc_lightning.sim.hdf5_demos.PROPRIO_LAYOUTS`).
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import torch

from scvc_lightning.checkpoints import INFERENCE_KEY
from scvc_lightning.data.conventions import ImageConvention
from scvc_lightning.errors import SCVCError
from scvc_lightning.data import schema
from scvc_lightning.sim.pairs import CHUNK

Weights = Literal["ema", "current"]
WEIGHT_CHOICES: tuple[str, ...] = ("ema", "current")
PROPRIO_LAYOUT_CHOICES: tuple[str, ...] = ("scvc", "cosmos_policy")  # sim.hdf5_demos.PROPRIO_LAYOUTS
CURRENT_STATE_KEY = "current_model_state"  # where Lightning's EMAWeightAveraging keeps the raw weights


class CheckpointError(SCVCError, ValueError):
    """A checkpoint that cannot be loaded as a policy; the message names the file and the likely cause."""


@dataclass(frozen=True)
class Observation:
    """What the policy sees at one control step (shapes for one env, no batch dim)."""

    scene: np.ndarray  # uint8 (H, W, 3), upright: the third-person camera, possibly perturbed or masked
    proprio: np.ndarray  # float32 (P,), raw units (sim.env.proprio)
    language: str  # the task instruction
    wrist: np.ndarray | None = None  # uint8 (H, W, 3), eye-in-hand; required by the wrist-enabled layout
    orientation: str | None = None  # how the env rendered the images ("upright" | "libero"); None: unknown


@dataclass(frozen=True)
class Plan:
    """One sampled chunk: the actions to execute and what the model predicts will follow."""

    actions: np.ndarray  # float32 (K, A), raw units
    future_scene: np.ndarray | None  # uint8 (H, W, 3): the decoded predicted scene image at t + K
    value: float | None  # the predicted value in [-1, 1]


class SCVCPolicy:
    """Wraps an :class:`SCVCModule` (already loaded, normalisation statistics and frame shape set).

    Args:
        module: the trained module; its current weights are used as they are.
        num_execute_steps: actions of each chunk executed open loop before replanning; None = the whole chunk.
            Default K = 16, the chunk Cosmos Policy executes.
        num_sample_steps: sampler steps per chunk; None = the module's ``num_sample_steps``.
        chunk_size: K, the action-chunk length; None reads it from the checkpoint (``vector_shapes``), falling
            back to the data pipeline's default :data:`scvc_lightning.sim.pairs.CHUNK` = 16 for a module that has
            never seen a batch. A value that disagrees with the checkpoint's K is refused.
        weights: a label for reports: which weights the module holds ("ema", "current" or "single").
        text_cache: an ``scvc embed`` cache (path or :class:`~scvc_lightning.text.cache.EmbeddingCache`): each
            plan's batch gets the instruction's ``text_embeddings`` and ``text_mask`` (what a Cosmos denoiser
            cross-attends to); None: the instruction as text only.
        image_convention: how observed images become the model's (module docstring); None: as rendered.
        proprio_layout: how the evaluation reads the proprio vector from the env (``scvc`` or ``cosmos_policy``);
            the policy checks the vector's length against the checkpoint's.

    ``image_size`` is the (H, W) of the observations the policy takes (an evaluator renders its env at it): the
    image convention's source size, else the checkpoint's ``model_image_size``.
    """

    def __init__(self, module: Any, *, num_execute_steps: int | None = None, num_sample_steps: int | None = None,
                 chunk_size: int | None = None, weights: str = "current", text_cache: Any = None,
                 image_convention: ImageConvention | None = None, proprio_layout: str = "scvc") -> None:
        if module.normalizer is None:
            raise ValueError("the module has no normalisation statistics: load it from a checkpoint written by "
                             "`scvc fit` (SCVCModule.load_for_inference) or call module.set_normalization(stats)")
        if module.frame_shape is None:
            raise ValueError("the module does not know its latent frame shape (it has never seen an image): load it "
                             "from a checkpoint written after training, or set module.frame_shape")
        shapes = getattr(module, "vector_shapes", None) or {}
        trained = int(shapes[schema.ACTIONS][0]) if schema.ACTIONS in shapes else None
        if chunk_size is not None and trained is not None and int(chunk_size) != trained:
            raise ValueError(f"chunk_size={chunk_size} but the checkpoint was trained on chunks of K={trained} "
                             "actions; leave chunk_size unset (null) to use the checkpoint's K")
        chunk_size = trained if chunk_size is None and trained is not None else (chunk_size or CHUNK)
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        num_execute_steps = chunk_size if num_execute_steps is None else int(num_execute_steps)
        if not 1 <= num_execute_steps <= chunk_size:
            raise ValueError(f"num_execute_steps must be in [1, chunk_size={chunk_size}], got {num_execute_steps}")
        if num_sample_steps is not None and num_sample_steps < 1:
            raise ValueError(f"num_sample_steps must be >= 1 or None, got {num_sample_steps}")
        if proprio_layout not in PROPRIO_LAYOUT_CHOICES:
            raise ValueError(f"proprio_layout must be one of {PROPRIO_LAYOUT_CHOICES}, got {proprio_layout!r}")
        self.module = module
        self.chunk_size = int(chunk_size)
        self.num_execute_steps = num_execute_steps
        self.num_sample_steps = num_sample_steps
        self.weights = weights
        sources = module.block_spec.sources()
        self.needs_wrist = "wrist" in sources
        self.has_future_wrist = "future_wrist" in sources
        self.proprio_dim = int(module.normalizer.low[schema.PROPRIO].shape[0])
        self.proprio_future_dim = int(module.normalizer.low[schema.PROPRIO_FUTURE].shape[0])
        self.action_dim = int(module.normalizer.low[schema.ACTIONS].shape[0])
        with torch.no_grad():
            probe = module.codec.decode(torch.zeros(1, *module.frame_shape, device=module.device))
        # the checkpoint's image size, and the size of the observations it takes (the convention's render size)
        self.model_image_size: tuple[int, int] = (int(probe.shape[-2]), int(probe.shape[-1]))
        self.image_convention = image_convention if image_convention is not None else ImageConvention()
        if not self.image_convention.is_identity and self.model_image_size[0] != self.model_image_size[1]:
            raise ValueError(f"an image convention resizes to square images; the checkpoint's are "
                             f"{self.model_image_size}")
        side = self.image_convention.render_size(self.model_image_size[0])
        self.image_size: tuple[int, int] = (side, side) if self.image_convention.source_size else \
            self.model_image_size
        self.proprio_layout = proprio_layout
        self.text_cache = self._load_text_cache(text_cache)
        self._queue: deque[np.ndarray] = deque()
        self._generator = torch.Generator(device=module.device)
        self.last_plan: Plan | None = None
        self.num_plans = 0

    @staticmethod
    def _load_text_cache(text_cache: Any) -> Any:
        if text_cache is None or not isinstance(text_cache, (str, Path)):
            return text_cache
        from scvc_lightning.text.cache import EmbeddingCache

        return EmbeddingCache.load(text_cache)

    # ---- construction ---------------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path, weights: Weights = "ema", map_location: str | torch.device = "cpu",
                        **kwargs: Any) -> "SCVCPolicy":
        """Load a ``scvc fit`` checkpoint (``weights_only=True``) as a policy.

        ``weights="ema"`` (default) takes the checkpoint's ``state_dict``, which holds the EMA average when the run
        used ``EMAWeightAveraging``; ``weights="current"`` takes the raw weights that callback keeps in
        ``current_model_state``. A run without weight averaging has one set of weights, used either way (labelled
        "single", with a warning when EMA was asked for). ``kwargs`` go to :class:`SCVCPolicy`.
        """
        from scvc_lightning.module import SCVCModule

        if weights not in WEIGHT_CHOICES:
            raise ValueError(f"weights must be one of {WEIGHT_CHOICES}, got {weights!r}")
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist; pass --ckpt the .ckpt file written by "
                                    "`scvc fit` (e.g. runs/.../checkpoints/last.ckpt)")
        try:
            module = SCVCModule.load_for_inference(str(path), map_location=map_location)
        except RuntimeError as exc:  # torch's load_state_dict mismatch report
            first = str(exc).strip().splitlines()[0]
            raise CheckpointError(
                f"{path}: its weights do not fit the module rebuilt from its stored hyper-parameters ({first} ...); "
                "SCVCModule's stored hyper-parameters leave out the denoiser and codec, so loading rebuilds their "
                "defaults; a checkpoint of another architecture cannot be evaluated until they are stored") from None
        raw = torch.load(path, map_location=map_location, weights_only=True, mmap=True)
        label: str = weights
        inference = raw.get(INFERENCE_KEY)
        if inference is not None:  # scvc export: one set of weights, named in its record
            exported = str(inference.get("weights", "ema"))
            if weights != exported:
                raise CheckpointError(f"{path} is an inference checkpoint holding only its {exported} weights "
                                      f"(scvc export); evaluate it with weights: {exported}, or export the "
                                      f"{weights} weights from the training checkpoint it names "
                                      f"({inference.get('source', {}).get('path', '?')})")
            label = exported
        elif CURRENT_STATE_KEY not in raw:
            if weights == "ema":
                warnings.warn(f"{path} has no {CURRENT_STATE_KEY!r}: the run did not use EMAWeightAveraging, so its "
                              "single set of weights is evaluated", stacklevel=2)
            label = "single"
        elif weights == "current":
            module.load_state_dict(raw[CURRENT_STATE_KEY])
        del raw
        return cls(module.eval(), weights=label, **kwargs)

    # ---- the control loop -------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Start an episode: empty the action queue and reseed the sampler noise."""
        self._queue.clear()
        self._generator.manual_seed(int(seed))
        self.last_plan = None

    @property
    def needs_observation(self) -> bool:
        """True when the open-loop queue is empty and :meth:`plan` must be called before :meth:`next_action`."""
        return not self._queue

    def next_action(self) -> np.ndarray:
        """The next queued action, float64 (A,)."""
        if not self._queue:
            raise RuntimeError("the action queue is empty: call plan(obs) (or act(obs)) first")
        return self._queue.popleft()

    def act(self, obs: Observation) -> np.ndarray:
        """Plan if the queue is empty, then return the next action (A,)."""
        if self.needs_observation:
            self.plan(obs)
        return self.next_action()

    def plan(self, obs: Observation) -> Plan:
        """Sample one chunk from ``obs`` and queue its first ``num_execute_steps`` actions."""
        batch = self.build_batch(obs)
        was_training = self.module.training
        self.module.eval()
        try:
            latents = self.module.predict_latents(batch, view=0, generator=self._generator,
                                                  num_steps=self.num_sample_steps)  # (1, T, C, h, w)
            out = self.module.decode_outputs(batch, latents)
        finally:
            self.module.train(was_training)
        actions = out[schema.ACTIONS][0].detach().cpu().numpy().astype(np.float32)  # (K, A)
        future = out.get("future_scene")
        value = out.get(schema.VALUE)
        plan = Plan(actions=actions,
                    future_scene=None if future is None else future[0].permute(1, 2, 0).cpu().numpy(),
                    value=None if value is None else float(value[0, 0]))
        self._queue.clear()
        self._queue.extend(np.asarray(a, dtype=np.float64) for a in actions[: self.num_execute_steps])
        self.last_plan = plan
        self.num_plans += 1
        return plan

    # ---- several episodes at once ------------------------------------------------------------------------------------
    def lane(self, seed: int) -> "PolicyLane":
        """The per-episode state of one episode planned in batches with others (see :class:`PolicyLane`)."""
        return PolicyLane(self, seed)

    def plan_batch(self, observations: Sequence[Observation], generators: Sequence[torch.Generator]) -> list[Plan]:
        """One batched sampler call for several episodes: row ``i`` is planned from ``observations[i]`` with the
        sampler noise drawn from ``generators[i]``, as :meth:`plan` would draw it for that episode alone.

        Row ``i``'s plan equals ``plan(observations[i])`` with that generator up to float rounding: the denoiser's
        matrix products run with other batch shapes (on CPU about 1e-6 of the chunk's largest action; tested in
        ``tests/evaluation/test_batched_eval.py``). No queue is touched; :class:`PolicyLane` keeps each episode's.
        """
        if len(observations) != len(generators) or not observations:
            raise ValueError(f"plan_batch needs one generator per observation, got {len(observations)} observations "
                             f"and {len(generators)} generators")
        rows = [self.build_batch(obs) for obs in observations]
        # the rows of build_batch stacked: (B, ...) tensors, lists of B
        batch = {k: torch.cat([r[k] for r in rows]) if isinstance(v, torch.Tensor) else [x for r in rows for x in r[k]]
                 for k, v in rows[0].items()}
        # Row i's initial noise is what predict_latents draws from generators[i] for a batch of one.
        shape = self.module.latent_shape(1)  # (1, T, C, h, w), or (1, N) for a spec with blocks (Cosmos3)
        noise = torch.cat([torch.randn(shape, generator=g, device=g.device).to(self.module.device)
                           for g in generators])
        was_training = self.module.training
        self.module.eval()
        try:
            latents = self.module.predict_latents(batch, view=0, num_steps=self.num_sample_steps,
                                                  noise=noise)  # (B, T, C, h, w)
            out = self.module.decode_outputs(batch, latents)
        finally:
            self.module.train(was_training)
        actions = out[schema.ACTIONS].detach().cpu().numpy().astype(np.float32)  # (B, K, A)
        future = out.get("future_scene")
        future = None if future is None else future.permute(0, 2, 3, 1).cpu().numpy()  # (B, H, W, 3)
        value = out.get(schema.VALUE)
        return [Plan(actions=actions[i], future_scene=None if future is None else future[i],
                     value=None if value is None else float(value[i, 0])) for i in range(len(rows))]

    # ---- batch building ---------------------------------------------------------------------------------------------
    def _image(self, image: np.ndarray, name: str, orientation: str | None = None) -> torch.Tensor:
        image = np.asarray(image)
        h, w = self.image_size
        if image.dtype != np.uint8 or image.shape != (h, w, 3):
            what = "the checkpoint's image size" if self.image_convention.source_size is None else \
                "the image convention's source size"
            raise ValueError(f"observation {name} image must be uint8 ({h}, {w}, 3), {what}, "
                             f"got {image.dtype} {image.shape}; render the env at image_size={h}")
        if not self.image_convention.is_identity:
            image = self.image_convention.prepare(image, self.model_image_size[0], orientation)
        mh, mw = self.model_image_size
        chw = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))  # (3, H, W)
        return chw.unsqueeze(0).unsqueeze(0).expand(1, 2, 3, mh, mw).contiguous().to(self.module.device)

    def build_batch(self, obs: Observation) -> dict[str, Any]:
        """The one-row batch (:mod:`~scvc_lightning.data.schema`) whose conditioning frames come from ``obs``."""
        device = self.module.device
        proprio = np.asarray(obs.proprio, dtype=np.float32)
        if proprio.shape != (self.proprio_dim,):
            raise ValueError(f"observation proprio must have shape ({self.proprio_dim},) like the training data, "
                             f"got {proprio.shape} (read with proprio_layout {self.proprio_layout!r}; the "
                             f"layouts are {PROPRIO_LAYOUT_CHOICES}: scvc 8-d, cosmos_policy 9-d)")
        if not isinstance(obs.language, str) or not obs.language:
            raise ValueError(f"observation language must be a non-empty instruction, got {obs.language!r}")
        h, w = self.model_image_size
        scene = self._image(obs.scene, "scene", obs.orientation)  # (1, V, 3, H, W), the observed view in slot 0
        zeros_image = torch.zeros_like(scene)
        batch: dict[str, Any] = {
            schema.IMAGE_CURRENT: scene,
            schema.IMAGE_FUTURE: zeros_image,
            schema.PROPRIO: torch.from_numpy(proprio).unsqueeze(0).to(device),  # (1, P)
            schema.PROPRIO_FUTURE: torch.zeros(1, self.proprio_future_dim, device=device),
            schema.ACTIONS: torch.zeros(1, self.chunk_size, self.action_dim, device=device),  # (1, K, A)
            schema.VALUE: torch.zeros(1, 1, device=device),
            schema.IS_PAIR: torch.zeros(1, dtype=torch.bool, device=device),
            schema.LANGUAGE: [obs.language],
        }
        if self.needs_wrist:
            if obs.wrist is None:
                raise ValueError("this checkpoint's layout conditions on the wrist camera, but the observation has no "
                                 "wrist image; render robot0_eye_in_hand too")
            batch[schema.WRIST_CURRENT] = self._image(obs.wrist, "wrist", obs.orientation)
        if self.has_future_wrist:
            batch[schema.WRIST_FUTURE] = torch.zeros(1, 2, 3, h, w, dtype=torch.uint8, device=device)
        if self.text_cache is not None:  # raises MissingInstructionError naming the scvc embed command
            embeddings, mask = self.text_cache.lookup([obs.language], device=device)
            batch[schema.TEXT_EMBEDDINGS], batch[schema.TEXT_MASK] = embeddings, mask  # (1, L, D), (1, L)
        return batch


class PolicyLane:
    """One episode's policy state when several episodes are planned together with :meth:`SCVCPolicy.plan_batch`.

    The same contract as :class:`SCVCPolicy` for one episode (its own open-loop queue, sampler generator seeded
    with the episode seed, ``last_plan``, ``num_plans``), with the planning done by the caller: while
    ``needs_observation``, the caller plans this lane's observation with its ``generator`` in a batch and hands the
    result to :meth:`take`; then ``next_action()`` once per environment step.
    """

    def __init__(self, policy: SCVCPolicy, seed: int) -> None:
        self.policy = policy
        self.generator = torch.Generator(device=policy.module.device)
        self.generator.manual_seed(int(seed))
        self._queue: deque[np.ndarray] = deque()
        self.last_plan: Plan | None = None
        self.num_plans = 0

    @property
    def needs_observation(self) -> bool:
        return not self._queue

    def take(self, plan: Plan) -> None:
        """Queue the first ``num_execute_steps`` actions of ``plan`` (as :meth:`SCVCPolicy.plan` does)."""
        self._queue.clear()
        self._queue.extend(np.asarray(a, dtype=np.float64) for a in plan.actions[: self.policy.num_execute_steps])
        self.last_plan = plan
        self.num_plans += 1

    def next_action(self) -> np.ndarray:
        """The next queued action, float64 (A,)."""
        if not self._queue:
            raise RuntimeError("this lane's action queue is empty: plan its observation and call take(plan) first")
        return self._queue.popleft()
