"""The Cosmos-Predict2-2B rows of ``scvc bench --device cuda``: Cosmos Policy's network at its released sizes.

Cosmos Policy is Cosmos-Predict2-2B Video2World post-trained on LIBERO. These rows build that transformer with random
weights from its configuration (diffusers' ``CosmosTransformer3DModel`` at :data:`~scvc_lightning.convert.
cosmos_policy.PRESETS` ``predict2-2b``: width 2048, 16 heads, 28 blocks, AdaLN-LoRA 256, T5 width 1024; nothing is
read or downloaded) inside :class:`~scvc_lightning.module.SCVCModule`, on the 7-frame scene-only layout of the paper
at Cosmos Policy's 224 px (Wan 2.1 latents 16 x 28 x 28, 196 tokens a frame, 1,372 a sequence) with 512 T5 tokens,
and measure, on one GPU:

- a training step (forward + backward + AdamW, the method at lambda 2) in bf16-mixed (float32 weights and optimizer
  state, autocast), with and without gradient checkpointing at a batch that fits without (default one pair), and
  with checkpointing at the batch of ``--cosmos2b-batch``; seconds per step and the peak of
  ``torch.cuda.max_memory_allocated`` (reset before each reading), beside the estimate of :func:`step_memory_estimate`;
- the one batched two-branch forward + backward against two sequential ones, at both batches (time and peak memory);
- one action chunk's latency at batch 1 with the release's sampler settings (:data:`RELEASED_ACTION_STEPS` Euler
  steps of the rectified flow): as ``SCVCPolicy.plan`` computes it (Wan VAE encode of the current image, the
  sampler, VAE decode of the predicted future image) and the sampler alone, in float32 (``scvc eval``'s precision)
  and under bf16 autocast;
- the transformer's parameter count, from its configuration (:func:`transformer_parameter_count`) and counted, and
  the activations one forward keeps for the backward pass per transformer row, estimated
  (:func:`activation_estimate`) and counted on the device at the full width.

A row that runs out of GPU memory says so, with the batch, and the rest still run. Every function takes a
:class:`Cosmos2BSetup`, so the tests run all of them with a tiny configuration on CPU in float32.
"""

from __future__ import annotations

import contextlib
import gc
import io
import statistics
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

import torch

from scvc_lightning.batch_keys import TEXT_EMBEDDINGS  # the key SCVCModule.conditioning hands the denoiser
from scvc_lightning.benchmarks.common import Row, interleaved_times, ms, not_measured, paired_ratio, to_device

# Cosmos Policy's LIBERO evaluation denoises the action chunk with 5 steps (`--num_denoising_steps_action 5`; it
# generates the future state and value apart, with 1 step each, where this package denoises the whole sequence in one
# sampler call). A constant until the release's evaluation conventions are a config setting of the package.
RELEASED_ACTION_STEPS = 5
IMAGE_SIZE = 224  # Cosmos Policy's input images (resized from the 256 px LIBERO-Cosmos-Policy renders)
TEXT_TOKENS = 512  # T5 tokens per instruction, padded (the release's embeddings are (1, 512, 1024))
# The batch of the checkpointed step, in pairs (two transformer rows each). With checkpointing a row keeps its 28 block
# inputs and, while one block is recomputed, that block's activations: about 0.5 GiB a row under bf16-mixed
# (activation_estimate), so 8 pairs come to about 41 GiB with the 29 GiB of float32 weights, gradients and AdamW state
# and autocast's 3.6 GiB of bf16 weight copies, leaving an 80 GB GPU room for the backward pass's transients and
# AdamW's temporaries, which the estimate leaves out. `--cosmos2b-batch` changes it; a batch that does not fit is
# reported.
DEFAULT_BATCH = 8
# Without checkpointing a row keeps about 9 GiB (activation_estimate, bf16-mixed): one pair, about 51 GiB in all, is
# what an 80 GB GPU holds, so the step with and without checkpointing is compared there.
DEFAULT_SMALL_BATCH = 1
# The Wan 2.1 VAE: diffusers' AutoencoderKLWan defaults, written out over the tiny VAE of scvc_lightning.wan.
WAN21_VAE: dict[str, Any] = {"base_dim": 96, "z_dim": 16, "dim_mult": [1, 2, 4, 4], "num_res_blocks": 2,
                             "temperal_downsample": [False, True, True]}
_HALF = (torch.bfloat16, torch.float16)


def _predict2_2b() -> dict[str, Any]:
    from scvc_lightning.convert.cosmos_policy import PRESETS

    return dict(PRESETS["predict2-2b"])


@dataclass(frozen=True)
class Cosmos2BSetup:
    """What the 2B rows build and feed.

    Args:
        transformer: ``CosmosTransformer3DModel`` constructor arguments (every key the network needs; default the
            released 2B network's).
        vae: ``AutoencoderKLWan`` arguments over :data:`scvc_lightning.wan.TINY_VAE` (default Wan 2.1's).
        image_size: side of the square images; latent frames are image_size / 8 a side.
        text_tokens: L of the text embeddings (B, L, text_embed_dim).
        label: the network's name in the table.
    """

    transformer: Mapping[str, Any] = field(default_factory=_predict2_2b)
    vae: Mapping[str, Any] = field(default_factory=lambda: dict(WAN21_VAE))
    image_size: int = IMAGE_SIZE
    text_tokens: int = TEXT_TOKENS
    label: str = "Cosmos-Predict2-2B"

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of a latent frame: the Wan VAE's 8x spatial compression."""
        side = self.image_size // 8
        return int(self.transformer["out_channels"]), side, side

    @property
    def text_width(self) -> int:
        t = self.transformer
        return int(t["crossattn_proj_in_channels"] if t.get("use_crossattn_projection") else t["text_embed_dim"])

    @property
    def num_frames(self) -> int:
        """T of the paper's scene-only layout (SCVCModule's default block spec)."""
        from scvc_lightning.blocks import BlockSpec

        return BlockSpec.cosmos_scene_only().num_frames

    @property
    def tokens_per_row(self) -> int:
        """Transformer tokens of one latent sequence (one transformer row)."""
        p_t, p_h, p_w = (int(p) for p in self.transformer["patch_size"])
        _, h, w = self.frame_shape
        return (self.num_frames // p_t) * (h // p_h) * (w // p_w)


# ----------------------------------------------------------------------------------------------------------------
# Parameters, from the configuration


def transformer_parameter_count(config: Mapping[str, Any]) -> int:
    """Parameters of diffusers' ``CosmosTransformer3DModel`` built from ``config`` (its constructor arguments).

    With D = heads x head_dim, r the AdaLN-LoRA rank, E the text width, F = int(D x mlp_ratio), p the patch volume:
    patch embedding (C_in + 1 padding-mask channel) p D; time embedding D^2 + 3 D^2 + D (two linears and an RMSNorm);
    per block three AdaLN modulations 3 (D r + 3 r D), self-attention 4 D^2 + 2 head_dim (q, k, v, out and the q/k
    RMSNorms), cross-attention 2 D^2 + 2 E D + 2 head_dim, the GELU MLP 2 D F (no biases anywhere in a block);
    final AdaLN D r + 2 r D and projection D p C_out; a learnable positional embedding (T + H + W) D over the maximum
    size in patches; a T5 projection E' E + E when ``use_crossattn_projection``. ``tests/benchmarks/test_cosmos2b.py``
    holds it to ``sum(p.numel())`` of built modules.
    """
    if config.get("img_context_dim_in") or config.get("controlnet_block_every_n"):
        raise ValueError("transformer_parameter_count covers Cosmos-Predict2's network; img_context_dim_in and "
                         "controlnet_block_every_n (Predict2.5 / Transfer) are not counted: leave them unset")
    heads, head_dim = int(config["num_attention_heads"]), int(config["attention_head_dim"])
    d, r = heads * head_dim, int(config["adaln_lora_dim"])
    text = int(config["text_embed_dim"])
    ff = int(d * float(config["mlp_ratio"]))
    p_t, p_h, p_w = (int(p) for p in config["patch_size"])
    patch = p_t * p_h * p_w
    c_in = int(config["in_channels"]) + (1 if config.get("concat_padding_mask", True) else 0)
    modulation, self_attention = 3 * (d * r + 3 * r * d), 4 * d * d + 2 * head_dim
    block = modulation + self_attention + (2 * d * d + 2 * text * d + 2 * head_dim) + 2 * d * ff
    total = c_in * patch * d + (4 * d * d + d) + int(config["num_layers"]) * block
    total += (d * r + 2 * r * d) + d * patch * int(config["out_channels"])
    if config.get("extra_pos_embed_type", "learnable") == "learnable":
        total += sum(int(m) // int(p) for m, p in zip(config["max_size"], config["patch_size"])) * d
    if config.get("use_crossattn_projection"):
        width = int(config.get("encoder_hidden_states_channels", 1024))
        total += int(config.get("crossattn_proj_in_channels", 1024)) * width + width
    return total


# ----------------------------------------------------------------------------------------------------------------
# Activations: counted from autograd's saved tensors, and extrapolated from narrow copies


def count_saved_bytes(run: Callable[[], Any], exclude: Iterable[torch.Tensor] = ()) -> int:
    """Bytes of the distinct storages autograd saves for the backward pass while ``run()`` builds its graph, other
    than those of ``exclude`` (the parameters: saved by reference, not allocated for the backward pass).

    Counted with ``torch.autograd.graph.saved_tensors_hooks``; a view counts its whole storage once, so an expanded
    per-frame embedding counts as the small tensor it is. Keep the graph alive while counting: ``run`` returns its
    output, which is dropped after."""
    excluded = {t.untyped_storage().data_ptr() for t in exclude}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = run()
    del out
    return sum(n for ptr, n in seen.items() if ptr not in excluded)


def denoiser_inputs(setup: Cosmos2BSetup, rows: int, device: torch.device, seed: int = 0):
    """Random (x_sigma (rows, T, C, h, w), sigma (rows, T), Conditioning) for one denoiser call of ``setup``'s geometry
    on the scene-only layout (its three clean frames at Predict2's conditioning level), T5-width text embeddings."""
    from scvc_lightning.blocks import BlockSpec, FrameRole
    from scvc_lightning.denoisers.base import Conditioning
    from scvc_lightning.sampling import DEFAULT_SIGMA_CONDITIONING

    spec = BlockSpec.cosmos_scene_only()
    mask = spec.mask((FrameRole.CONDITIONING,))  # (T,) bool
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(rows, spec.num_frames, *setup.frame_shape, generator=g)
    level = torch.rand(rows, 1, generator=g) * 2 + 0.1
    sigma = torch.where(mask[None], torch.tensor(DEFAULT_SIGMA_CONDITIONING), level)
    text = torch.randn(rows, setup.text_tokens, setup.text_width, generator=g)
    cond = Conditioning(frame_roles=spec.role_ids(device), conditioning_mask=mask.to(device),
                        text_embeddings=text.to(device))
    return x.to(device), sigma.to(device), cond


def saved_bytes_per_row(denoiser, setup: Cosmos2BSetup, device: torch.device,
                        autocast_dtype: torch.dtype | None) -> int:
    """Activation bytes one more transformer row adds to a forward's graph: the count at 2 rows minus the count at 1,
    so what does not grow with the batch (autocast's weight copies, the RoPE tables) cancels."""
    exclude = list(denoiser.parameters()) + list(denoiser.buffers())

    def count(rows: int) -> int:
        x, sigma, cond = denoiser_inputs(setup, rows, device)

        def run():
            with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
                return denoiser(x, sigma, cond)

        return count_saved_bytes(run, exclude)

    return count(2) - count(1)


@dataclass(frozen=True)
class ActivationEstimate:
    """Activation bytes per transformer row of one forward, extrapolated to the full width (labelled an estimate).

    per_block: what each transformer block keeps; base: the rest (patch and time embeddings, final layer);
    hidden: one block's input (N tokens x D), what a checkpointed block keeps instead of ``per_block``."""

    per_block: float
    base: float
    hidden: float
    num_layers: int
    how: str

    @property
    def per_row(self) -> float:
        """Without checkpointing: every block's saved tensors."""
        return self.base + self.num_layers * self.per_block

    @property
    def per_row_checkpointed(self) -> float:
        """With checkpointing: every block's input, plus one block's saved tensors while it is recomputed."""
        return self.base + self.num_layers * self.hidden + self.per_block


def activation_estimate(setup: Cosmos2BSetup, autocast_dtype: torch.dtype | None = None,
                        head_dims: tuple[int, int] = (12, 24)) -> ActivationEstimate:
    """Estimate of :class:`ActivationEstimate` for ``setup``'s network by counting narrow copies of it on CPU.

    The copies have the network's heads, AdaLN-LoRA rank, MLP ratio, text width and token counts but head width
    ``head_dims`` and 1 and 2 blocks; :func:`saved_bytes_per_row` counts each on CPU (under CPU autocast for a
    ``autocast_dtype``). Everything a block saves per row is a tensor of N x D, N x r, N x heads or L x D (L text
    tokens) elements, linear in D at fixed heads, so two widths fix each of ``per_block`` and ``base`` as a line in D,
    which is read at the full width. CUDA's autocast keeps more in float32 than CPU's (LayerNorm), so under bf16 the
    count on the GPU may be higher: the device rows count it at the full width."""
    from scvc_lightning.denoisers import CosmosPredict2Denoiser

    cpu = torch.device("cpu")
    config = dict(setup.transformer)
    heads = int(config["num_attention_heads"])
    counts: dict[tuple[int, int], int] = {}
    for head_dim in head_dims:
        for depth in (1, 2):
            narrow = {**config, "attention_head_dim": head_dim, "num_layers": depth}
            denoiser = CosmosPredict2Denoiser(frame_channels=setup.frame_shape[0], transformer=narrow,
                                              missing_text="error", fps=None, seed=0).train()
            counts[head_dim, depth] = saved_bytes_per_row(denoiser, setup, cpu, autocast_dtype)
    (h1, h2), d = head_dims, heads * int(config["attention_head_dim"])

    def at_full_width(f: Callable[[int], float]) -> float:
        d1, d2 = heads * h1, heads * h2
        return f(h1) + (f(h2) - f(h1)) * (d - d1) / (d2 - d1)

    per_block = at_full_width(lambda h: counts[h, 2] - counts[h, 1])
    base = at_full_width(lambda h: 2 * counts[h, 1] - counts[h, 2])
    hidden_bytes = 2 if autocast_dtype in _HALF else 4  # the residual stream is the patch embedding's output dtype
    regime = "float32" if autocast_dtype is None else f"CPU autocast {str(autocast_dtype).replace('torch.', '')}"
    return ActivationEstimate(per_block=per_block, base=base, hidden=setup.tokens_per_row * d * hidden_bytes,
                              num_layers=int(config["num_layers"]),
                              how=f"estimate: autograd's saved tensors counted on CPU ({regime}) at widths "
                                  f"{heads * h1} and {heads * h2}, 1 and 2 blocks, extrapolated to width {d}")


def step_memory_estimate(num_params: int, rows: int, activations: ActivationEstimate, checkpointing: bool,
                         autocast: bool, frozen_params: int = 0) -> float:
    """Estimated peak bytes of a training step: float32 weights, gradients and AdamW's two moments (16 bytes a trained
    parameter), autocast's bf16 weight copies (2 bytes a trained parameter), the frozen float32 weights (the VAE, 4
    bytes each) and the saved activations of ``rows`` transformer rows. Leaves out the backward pass's transient
    gradients and the optimizer's temporaries."""
    per_row = activations.per_row_checkpointed if checkpointing else activations.per_row
    return num_params * (16 + (2 if autocast else 0)) + 4 * frozen_params + rows * per_row


# ----------------------------------------------------------------------------------------------------------------
# The module and its batches


def build_module(setup: Cosmos2BSetup, device: torch.device):
    """SCVCModule (method, lambda 2, no ramp) over the Cosmos denoiser of ``setup`` with random weights and the Wan
    VAE codec, built on ``device`` in float32 (bf16-mixed keeps float32 weights), in training mode."""
    from scvc_lightning.benchmarks.step import default_stats
    from scvc_lightning.denoisers import CosmosPredict2Denoiser
    from scvc_lightning.module import SCVCModule
    from scvc_lightning.wan import WanVAECodec

    with torch.device(device):  # draw the weights where they live: no 8 GB copy from host memory
        denoiser = CosmosPredict2Denoiser(frame_channels=setup.frame_shape[0], transformer=dict(setup.transformer),
                                          missing_text="error", fps=None, seed=0)
        codec = WanVAECodec(config=dict(setup.vae), seed=0)
    module = SCVCModule(denoiser=denoiser, codec=codec, lambda_cv=2.0, ramp_fraction=0.0,
                        check_invariant_targets=False, num_sample_steps=RELEASED_ACTION_STEPS)
    module.set_normalization(default_stats())
    return module.to(device).train()


def set_checkpointing(module, enabled: bool) -> None:
    """Gradient checkpointing of every transformer block on or off (diffusers' switch, what the config line sets)."""
    transformer = module.denoiser.transformer
    if enabled:
        transformer.enable_gradient_checkpointing()
    else:
        transformer.disable_gradient_checkpointing()


def synthetic_batch(setup: Cosmos2BSetup, batch_size: int, stored_latents: bool = True, seed: int = 0
                    ) -> dict[str, Any]:
    """A pair batch of ``setup``'s geometry (every row a pair): 224 px images, T5 text embeddings (B, L, E) and, with
    ``stored_latents``, the images' latents (B, V, C, h, w) as ``scvc render --latents`` stores them, so training
    does not run the VAE (the 2B recipe's way)."""
    from scvc_lightning import batch_keys
    from scvc_lightning.benchmarks.step import synthetic_batch as pair_batch

    batch = pair_batch(batch_size, image_size=setup.image_size, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    batch[TEXT_EMBEDDINGS] = torch.randn(batch_size, setup.text_tokens, setup.text_width, generator=g)
    if stored_latents:
        for key in (batch_keys.IMAGE_CURRENT, batch_keys.IMAGE_FUTURE):
            batch[batch_keys.LATENT_KEYS[key]] = torch.randn(batch_size, 2, *setup.frame_shape, generator=g)
    return batch


def peak_bytes(run: Callable[[], Any], device: torch.device) -> float:
    """The high-water mark of one call of ``run``: on CUDA ``torch.cuda.max_memory_allocated`` after resetting it
    (absolute: the weights and optimizer state in it); on CPU the profiler's mark above what was allocated before."""
    from scvc_lightning.benchmarks.step import profiled_peak

    if device.type != "cuda":
        with contextlib.redirect_stderr(io.StringIO()):  # the profiler's notices
            return profiled_peak(run)
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    run()
    torch.cuda.synchronize(device)
    return float(torch.cuda.max_memory_allocated(device))


def _free(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def gib(num_bytes: float) -> str:
    return f"{num_bytes / 2 ** 30:.1f} GiB"


def _precision(autocast_dtype: torch.dtype | None) -> str:
    return "float32" if autocast_dtype is None else f"{str(autocast_dtype).replace('torch.', '')}-mixed"


# ----------------------------------------------------------------------------------------------------------------
# The rows


@dataclass
class _Context:
    setup: Cosmos2BSetup
    device: torch.device
    autocast_dtype: torch.dtype | None
    num_rounds: int
    module: Any = None
    optimizer: Any = None
    num_params: int = 0
    frozen_params: int = 0
    estimate: ActivationEstimate | None = None

    def memory_estimate(self, rows: int, checkpointing: bool) -> float:
        return step_memory_estimate(self.num_params, rows, self.estimate, checkpointing,
                                    self.autocast_dtype is not None, self.frozen_params)

    @property
    def how_mem(self) -> str:
        return ("torch.cuda.max_memory_allocated, reset before the call (weights and optimizer state included)"
                if self.device.type == "cuda" else "CPU: profiler high-water mark above what was allocated before")


def _guarded(figure: str, batch_note: str, measure: Callable[[], list[Row]], device: torch.device) -> list[Row]:
    """The rows of ``measure``, or one row saying the GPU ran out of memory (and the run goes on)."""
    try:
        return measure()
    except torch.cuda.OutOfMemoryError as exc:
        return [not_measured(figure, f"CUDA out of memory {batch_note} ({_oom_line(exc)}); lower the batch")]
    finally:
        _free(device)


def _parameter_rows(ctx: _Context) -> list[Row]:
    formula = transformer_parameter_count(ctx.setup.transformer)
    counted = sum(p.numel() for p in ctx.module.denoiser.transformer.parameters())
    cfg = ctx.setup.transformer
    size = (f"width {int(cfg['num_attention_heads']) * int(cfg['attention_head_dim'])}, "
            f"{cfg['num_attention_heads']} heads, {cfg['num_layers']} blocks")
    return [Row(f"{ctx.setup.label} transformer: parameters", f"{counted:,} counted", f"{formula:,} from its config",
                f"{counted / formula:.4f}", "1",
                f"{size}; transformer_parameter_count (the formula) against sum(p.numel()) of the built network")]


def _activation_rows(ctx: _Context, tokens: int) -> list[Row]:
    est = ctx.estimate
    counted = None
    if ctx.device.type == "cuda":
        set_checkpointing(ctx.module, False)
        counted = saved_bytes_per_row(ctx.module.denoiser, ctx.setup, ctx.device, ctx.autocast_dtype)
    return [Row(f"{ctx.setup.label}: saved activations of one forward, per transformer row",
                gib(counted) + " counted on this device" if counted is not None else "not counted: no CUDA device",
                gib(est.per_row) + " estimated", f"{counted / est.per_row:.2f}" if counted else "", "",
                f"{tokens} tokens a row, {ctx.setup.text_tokens} text tokens, {_precision(ctx.autocast_dtype)}, no "
                f"checkpointing; with checkpointing {gib(est.per_row_checkpointed)} estimated; {est.how}")]


def chunk_fn(module, batch: dict[str, Any], decode: bool, autocast_dtype: torch.dtype | None) -> Callable[[], None]:
    """One action chunk at :data:`RELEASED_ACTION_STEPS` sampler steps: ``SCVCModule.predict_latents`` (which encodes
    the images through the codec unless ``batch`` stores their latents) and, with ``decode``, ``decode_outputs`` (the
    VAE decode of the predicted future image): what ``SCVCPolicy.plan`` computes."""
    device = module.device

    def run() -> None:
        generator = torch.Generator(device=device).manual_seed(0)
        with torch.no_grad(), torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            latents = module.predict_latents(batch, view=0, generator=generator, num_steps=RELEASED_ACTION_STEPS)
            if decode:
                module.decode_outputs(batch, latents)

    return run


def _latency_rows(ctx: _Context) -> list[Row]:
    module, device = ctx.module, ctx.device
    plain = to_device(synthetic_batch(ctx.setup, 1, stored_latents=False), device)
    stored = to_device(synthetic_batch(ctx.setup, 1, stored_latents=True), device)
    rows = []
    module.eval()
    try:
        for dtype in dict.fromkeys([None, ctx.autocast_dtype]):  # float32 (scvc eval's), then the rows' autocast
            fns = {"plan": chunk_fn(module, plain, True, dtype), "sampler": chunk_fn(module, stored, False, dtype)}
            times = interleaved_times(fns, ctx.num_rounds, num_warmup=1, device=device)
            rows.append(Row(
                f"{ctx.setup.label}: one action chunk, batch 1, {_precision(dtype)}",
                f"{ms(statistics.median(times['plan']))} / chunk",
                f"{ms(statistics.median(times['sampler']))} sampler alone",
                f"{paired_ratio(times['sampler'], times['plan']):.2f}", "",
                f"as SCVCPolicy.plan computes it: Wan VAE encode of the current image, {RELEASED_ACTION_STEPS} "
                f"{module.sampler} steps (the release's action steps), VAE decode of the predicted future image; "
                f"'sampler alone': the {RELEASED_ACTION_STEPS} steps from stored latents; ratio sampler / chunk"))
    finally:
        module.train()
    return rows


def _oom_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__


def _step_pair_rows(ctx: _Context, batch_size: int) -> list[Row]:
    """With and without checkpointing, interleaved, at one batch: the time ratio and the two peaks. Without
    checkpointing may not fit: then the checkpointed arm is still timed and the other says it ran out of memory."""
    from scvc_lightning.benchmarks.step import make_train_step

    module, device = ctx.module, ctx.device
    batch = to_device(synthetic_batch(ctx.setup, batch_size), device)
    step = make_train_step(module, ctx.optimizer, batch, autocast_dtype=ctx.autocast_dtype)

    def arm(enabled: bool) -> Callable[[], float]:
        def run() -> float:
            set_checkpointing(module, enabled)
            return step()
        return run

    fns = {"checkpointed": arm(True), "plain": arm(False)}
    peaks: dict[str, float] = {}
    plain_oom = None
    for name, fn in fns.items():  # each arm's warm-up (AdamW's state is allocated at the first step), then its peak
        try:
            fn()
            peaks[name] = peak_bytes(fn, device)
        except torch.cuda.OutOfMemoryError as exc:
            if name == "checkpointed":
                raise
            plain_oom = f"CUDA out of memory without checkpointing ({_oom_line(exc)})"
    if plain_oom is not None:
        del fns["plain"]
        module.zero_grad(set_to_none=True)
        _free(device)
    times = interleaved_times(fns, ctx.num_rounds, num_warmup=0, device=device)
    rows_through = 2 * batch_size
    est = {name: ctx.memory_estimate(rows_through, name == "checkpointed") for name in ("checkpointed", "plain")}
    size = f"batch {batch_size} pair{'s' if batch_size > 1 else ''} ({rows_through} transformer rows)"
    t_ckpt = statistics.median(times["checkpointed"])
    how = f"{_precision(ctx.autocast_dtype)}, fwd+bwd+AdamW, {ctx.num_rounds} interleaved rounds"
    estimate = f"estimate {gib(est['checkpointed'])} / {gib(est['plain'])} (step_memory_estimate)"
    if plain_oom is not None:
        return [
            Row(f"{ctx.setup.label}: training step with / without gradient checkpointing, {size}",
                f"{ms(t_ckpt)} / step", plain_oom, "", "", how),
            Row(f"{ctx.setup.label}: peak memory of a training step with / without checkpointing, {size}",
                gib(peaks["checkpointed"]), plain_oom, "", "", f"{ctx.how_mem}; {estimate}"),
        ]
    return [
        Row(f"{ctx.setup.label}: training step with / without gradient checkpointing, {size}",
            f"{ms(t_ckpt)} / step", f"{ms(statistics.median(times['plain']))} / step",
            f"{paired_ratio(times['checkpointed'], times['plain']):.3f}", "", how),
        Row(f"{ctx.setup.label}: peak memory of a training step with / without checkpointing, {size}",
            gib(peaks["checkpointed"]), gib(peaks["plain"]),
            f"{peaks['checkpointed'] / peaks['plain']:.2f}" if peaks["plain"] > 0 else "", "",
            f"{ctx.how_mem}; {estimate}"),
    ]


def _step_rows(ctx: _Context, batch_size: int) -> list[Row]:
    """The checkpointed step alone at ``batch_size``: seconds per step, pairs per second and the peak."""
    from scvc_lightning.benchmarks.step import make_train_step

    module, device = ctx.module, ctx.device
    set_checkpointing(module, True)
    step = make_train_step(module, ctx.optimizer, to_device(synthetic_batch(ctx.setup, batch_size), device),
                           autocast_dtype=ctx.autocast_dtype)
    step()
    peak = peak_bytes(step, device)
    times = interleaved_times({"step": step}, ctx.num_rounds, num_warmup=0, device=device)["step"]
    t = statistics.median(times)
    est = ctx.memory_estimate(2 * batch_size, checkpointing=True)
    size = f"batch {batch_size} pairs ({2 * batch_size} transformer rows)"
    return [
        Row(f"{ctx.setup.label}: training step, gradient checkpointing, {size}", f"{ms(t)} / step",
            f"{batch_size / t:.2f} pairs/s", "", "",
            f"{_precision(ctx.autocast_dtype)}, fwd+bwd+AdamW, median of {ctx.num_rounds} steps after one"),
        Row(f"{ctx.setup.label}: peak memory of a training step, gradient checkpointing, {size}", gib(peak),
            gib(est) + " estimated", f"{peak / est:.2f}" if est > 0 else "", "",
            f"{ctx.how_mem}; estimate: step_memory_estimate ({ctx.estimate.how})"),
    ]


def _branch_rows(ctx: _Context, batch_size: int, checkpointing: bool = True) -> list[Row]:
    """The one batched two-branch forward + backward against two sequential ones: time and peak memory, with
    gradient checkpointing (the 2B config's setting) unless told otherwise."""
    from scvc_lightning.benchmarks.step import branch_inputs_of, make_branch_pass

    module, device = ctx.module, ctx.device
    set_checkpointing(module, checkpointing)
    batch = to_device(synthetic_batch(ctx.setup, batch_size), device)
    inputs = branch_inputs_of(module, batch)
    fns = {name: make_branch_pass(module, *inputs, batched=name == "batched", autocast_dtype=ctx.autocast_dtype)
           for name in ("batched", "sequential")}
    peaks = {}
    for name, fn in fns.items():
        fn()
        peaks[name] = peak_bytes(fn, device)
    times = interleaved_times(fns, ctx.num_rounds, num_warmup=0, device=device)
    module.zero_grad(set_to_none=True)
    size = (f"2 x {batch_size} rows, {_precision(ctx.autocast_dtype)}, "
            f"{'with' if checkpointing else 'without'} gradient checkpointing")
    return [
        Row(f"{ctx.setup.label}: two branches, one batched fwd+bwd / two sequential, batch {batch_size}",
            ms(statistics.median(times["batched"])), ms(statistics.median(times["sequential"])),
            f"{paired_ratio(times['batched'], times['sequential']):.3f}", "< 1",
            f"{size}, {ctx.num_rounds} interleaved rounds"),
        Row(f"{ctx.setup.label}: two branches, peak memory batched / sequential, batch {batch_size}",
            gib(peaks["batched"]), gib(peaks["sequential"]),
            f"{peaks['batched'] / peaks['sequential']:.2f}" if peaks["sequential"] > 0 else "", "",
            f"{size}; {ctx.how_mem}"),
    ]


def bench_cosmos2b(device: torch.device, batch_size: int = DEFAULT_BATCH, small_batch_size: int = DEFAULT_SMALL_BATCH,
                   num_rounds: int = 4, setup: Cosmos2BSetup | None = None,
                   autocast_dtype: torch.dtype | None = torch.bfloat16, require_cuda: bool = True) -> list[Row]:
    """Every row of the module docstring. ``require_cuda`` (the default) answers a CPU device with one "not measured"
    row; the tests pass False with a tiny ``setup``, float32 (``autocast_dtype=None``) and a CPU device."""
    setup = setup or Cosmos2BSetup()
    figure = f"{setup.label} rows"
    if require_cuda and device.type != "cuda":
        return [not_measured(figure, "no CUDA device; run scvc bench --device cuda --only cosmos2b on a GPU "
                                     "(scripts/gpu_check.sh)")]
    if batch_size < 1 or small_batch_size < 1 or num_rounds < 1:
        raise ValueError(f"bench_cosmos2b: batch sizes and rounds must be >= 1, got batch {batch_size}, small batch "
                         f"{small_batch_size}, rounds {num_rounds}")
    try:
        from scvc_lightning import diffusers_backend

        diffusers_backend.transformer_class()
    except ImportError as exc:
        return [not_measured(figure, f"{exc}"[:200])]
    ctx = _Context(setup, device, autocast_dtype, num_rounds)
    ctx.estimate = activation_estimate(setup, autocast_dtype=autocast_dtype if autocast_dtype in _HALF else None)
    try:
        ctx.module = build_module(setup, device)
    except torch.cuda.OutOfMemoryError as exc:
        return [not_measured(figure, f"CUDA out of memory building the network ({_oom_line(exc)})")]
    ctx.num_params = sum(p.numel() for p in ctx.module.parameters() if p.requires_grad)
    ctx.frozen_params = sum(p.numel() for p in ctx.module.parameters() if not p.requires_grad)
    tokens = setup.tokens_per_row
    rows = _parameter_rows(ctx)
    rows += _guarded(f"{setup.label}: saved activations per row", "counting one forward at 2 rows",
                     lambda: _activation_rows(ctx, tokens), device)
    rows += _guarded(f"{setup.label}: one action chunk", "at batch 1", lambda: _latency_rows(ctx), device)
    ctx.optimizer = ctx.module.configure_optimizers()  # the module's own: what scvc fit runs without an optimizer
    small = (("training step with / without checkpointing", lambda: _step_pair_rows(ctx, small_batch_size)),
             ("two branches", lambda: _branch_rows(ctx, small_batch_size)))
    for name, rows_of in small:
        rows += _guarded(f"{setup.label}: {name}, batch {small_batch_size}", f"at batch {small_batch_size}", rows_of,
                         device)
    if batch_size != small_batch_size:
        for name, rows_of in (("training step, gradient checkpointing", lambda: _step_rows(ctx, batch_size)),
                              ("two branches", lambda: _branch_rows(ctx, batch_size))):
            ctx.module.zero_grad(set_to_none=True)
            rows += _guarded(f"{setup.label}: {name}, batch {batch_size}", f"at batch {batch_size}", rows_of, device)
    return rows
