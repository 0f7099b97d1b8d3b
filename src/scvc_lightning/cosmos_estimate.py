"""An ESTIMATE, not a measurement: memory and time per step of the paper's Cosmos Policy recipe on one 80 GB GPU.

Nothing here ran on a GPU. The numbers are arithmetic over the network's shape and the recipe
(``configs/cosmos/policy_libero.yaml``), every assumption a named argument, so anyone can rerun or change them::

    python -c "from scvc_lightning.cosmos_estimate import estimate_table; print(estimate_table())"

Parameters: Cosmos-Predict2-2B's DiT in the released layout (width D = 2048, 28 blocks of self-attention,
cross-attention to T5 (width 1024), an MLP of ratio 4, AdaLN-LoRA of rank 256 on each of the three sub-layers; the
patch embedding takes 16 latent channels + the condition mask + the padding mask over 1 x 2 x 2 patches). Counted
from the key shapes of the release (:func:`count_parameters`); ``tests/test_cosmos_estimate.py`` checks the count
against diffusers' ``CosmosTransformer3DModel`` built on the meta device.

Memory per GPU (bf16 mixed precision as Lightning runs it: float32 weights, a bfloat16 copy of each weight in
autocast's cache during a step, float32 gradients, AdamW's two float32 moments, the EMA's float32 copy; FSDP over
``num_gpus`` divides the weights, gradients and moments; the EMA copy is kept whole):

    static  = N (4 + 2 + 4 + 8) / num_gpus + 4 N (EMA)
    per row = with gradient checkpointing, every block's input (L D bf16) kept for the backward pass, plus one
              block's activations while it is recomputed; without, every block's activations
    block activations per row = ``activation_factor`` x L x D x 2 bytes (attention by a memory-efficient kernel,
              so no L x L matrix is kept; the factor counts q, k, v, the attention output, the MLP's 4D hidden state
              before and after its activation, the norms' and modulations' outputs: about 20)

Rows: a batch of B pairs runs both branches in one forward, 2 B rows (the single-view reference: B rows); tokens per
row L = frames x (image / 8 / 2)^2 (the Wan VAE's 8x downsampling, then 2 x 2 patches): 7 x 196 = 1,372 for the
224 px scene-only layout, 9 x 196 = 1,764 for the 9-frame one.

Time per optimizer step: training FLOPs per row 6 N L for the weights (forward and backward), 2 N L more for the
recomputed forward under checkpointing, plus attention (4 L^2 D per block for self-attention, 4 L L_text D for
cross-attention, forward, times 3 for the backward, +1 recomputed), for every row of the effective batch (720 pairs,
1,440 rows), at ``mfu`` (model FLOPs utilisation, assumed 0.4) of the GPU's dense bf16 peak (H100 SXM: 989 TFLOP/s).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

GIB = 1024**3


@dataclass(frozen=True)
class DiTShape:
    """The shape of a Cosmos-Predict2 DiT (default: the released 2B network, ``convert.cosmos_policy.PRESETS``)."""

    width: int = 2048
    num_blocks: int = 28
    num_heads: int = 16
    text_dim: int = 1024
    lora: int = 256
    channels: int = 16
    mlp_ratio: int = 4
    patch: tuple[int, int, int] = (1, 2, 2)


def count_parameters(shape: DiTShape = DiTShape()) -> int:
    """Weights of the DiT, from the key shapes of the released layout (no biases; the q/k RMSNorms per head)."""
    d, head = shape.width, shape.width // shape.num_heads
    p = shape.patch[0] * shape.patch[1] * shape.patch[2]
    embed = d * (shape.channels + 2) * p  # x_embedder: latents, condition mask, padding mask
    time = d * d + 3 * d * d + d  # t_embedder linear_1, linear_2 (3D: AdaLN-LoRA's shared shift/scale/gate), norm
    final = shape.lora * d + 2 * d * shape.lora + p * shape.channels * d
    attention = 4 * d * d + 2 * head  # q, k, v, output; q / k norms
    cross = 2 * d * d + 2 * d * shape.text_dim + 2 * head  # q, output from D; k, v from the text width
    mlp = 2 * shape.mlp_ratio * d * d
    modulation = 3 * (shape.lora * d + 3 * d * shape.lora)
    return embed + time + final + shape.num_blocks * (attention + cross + mlp + modulation)


def tokens_per_row(num_frames: int, image_size: int = 224, vae_factor: int = 8, patch: int = 2) -> int:
    """L: latent frames x patches per frame."""
    side = image_size // vae_factor // patch
    return num_frames * side * side


@dataclass(frozen=True)
class Recipe:
    """The run whose step is estimated (``configs/cosmos/policy_libero.yaml``)."""

    num_frames: int = 7  # the scene-only layout (9: the release's wrist-and-scene layout)
    image_size: int = 224
    text_tokens: int = 512
    effective_batch: int = 720  # pairs per optimizer step
    pair_fraction: float = 1.0  # rows that are pairs (two branches); 0 for the single-view reference
    gradient_checkpointing: bool = True
    num_gpus: int = 1
    ema: bool = True


@dataclass(frozen=True)
class Hardware:
    memory_gib: float = 80.0
    peak_tflops: float = 989.0  # H100 SXM dense bf16
    mfu: float = 0.4  # assumed model FLOPs utilisation
    reserved_gib: float = 4.0  # CUDA context, allocator slack, the text batch, the loss and its buffers
    activation_factor: float = 20.0  # L x D tensors of a block's activations per row (module docstring)


def rows_per_pair(recipe: Recipe) -> float:
    return 1.0 + recipe.pair_fraction


def static_bytes(num_params: int, recipe: Recipe) -> float:
    """Weights, autocast's bf16 copies, gradients, AdamW moments (sharded over the GPUs) and the EMA copy."""
    sharded = num_params * (4 + 2 + 4 + 8) / recipe.num_gpus
    return sharded + (4 * num_params if recipe.ema else 0)


def activation_bytes_per_row(shape: DiTShape, recipe: Recipe, hardware: Hardware) -> float:
    tokens = tokens_per_row(recipe.num_frames, recipe.image_size)
    block = hardware.activation_factor * tokens * shape.width * 2
    if recipe.gradient_checkpointing:
        return shape.num_blocks * tokens * shape.width * 2 + block
    return shape.num_blocks * block


def flops_per_row(num_params: int, shape: DiTShape, recipe: Recipe) -> float:
    tokens = tokens_per_row(recipe.num_frames, recipe.image_size)
    passes = 4 if recipe.gradient_checkpointing else 3  # forward, backward (2x), recomputed forward
    weights = 2 * num_params * tokens * passes
    attention = shape.num_blocks * (4 * tokens**2 * shape.width + 4 * tokens * recipe.text_tokens * shape.width)
    return weights + attention * passes


def estimate(recipe: Recipe = Recipe(), shape: DiTShape = DiTShape(), hardware: Hardware = Hardware()
             ) -> dict[str, Any]:
    """The estimate of one optimizer step (module docstring): memory per GPU, the largest micro-batch of pairs that
    fits, the accumulation that reaches the effective batch, and the time per step."""
    n = count_parameters(shape)
    static = static_bytes(n, recipe)
    per_row = activation_bytes_per_row(shape, recipe, hardware)
    free = hardware.memory_gib * GIB - hardware.reserved_gib * GIB - static
    rows = max(0, int(free // per_row))
    micro_pairs = int(rows // rows_per_pair(recipe))
    per_gpu_pairs = recipe.effective_batch / recipe.num_gpus
    accumulation = None if micro_pairs == 0 else -(-int(per_gpu_pairs) // micro_pairs)
    flops = flops_per_row(n, shape, recipe) * recipe.effective_batch * rows_per_pair(recipe)
    seconds = flops / (hardware.peak_tflops * 1e12 * hardware.mfu * recipe.num_gpus)
    return {"estimate": True, "num_parameters": n, "tokens_per_row": tokens_per_row(recipe.num_frames,
                                                                                     recipe.image_size),
            "static_gib": static / GIB, "activation_gib_per_row": per_row / GIB,
            "max_micro_batch_pairs": micro_pairs, "accumulation": accumulation,
            "peak_gib_at_micro_batch": (static + per_row * micro_pairs * rows_per_pair(recipe)) / GIB
            + hardware.reserved_gib,
            "flops_per_step": flops, "seconds_per_step": seconds, "hours_for_10000_steps": seconds * 10_000 / 3600,
            "recipe": asdict(recipe), "hardware": asdict(hardware)}


def estimate_table(hardware: Hardware = Hardware()) -> str:
    """Markdown: the estimate for the recipe's variants on one GPU (each row labelled an estimate)."""
    rows = [("method/control, 7 frames, checkpointing", Recipe()),
            ("method/control, 7 frames, no checkpointing", Recipe(gradient_checkpointing=False)),
            ("scene-only reference (single view)", Recipe(pair_fraction=0.0)),
            ("released 9-frame layout, pairs", Recipe(num_frames=9))]
    lines = ["| ESTIMATE (not measured), one GPU of "
             f"{hardware.memory_gib:.0f} GiB, MFU {hardware.mfu} | parameters | static GiB | GiB per row | "
             "micro-batch (pairs) | accumulation to 720 | s / step | h / 10,000 steps |",
             "|---|---|---|---|---|---|---|---|"]
    for name, recipe in rows:
        e = estimate(recipe, hardware=hardware)
        lines.append(f"| {name} | {e['num_parameters'] / 1e9:.2f} B | {e['static_gib']:.1f} | "
                     f"{e['activation_gib_per_row']:.3f} | {e['max_micro_batch_pairs']} | {e['accumulation']} | "
                     f"{e['seconds_per_step']:.0f} | {e['hours_for_10000_steps']:.0f} |")
    return "\n".join(lines)


def on_gpus(recipe: Recipe, num_gpus: int) -> Recipe:
    """The recipe sharded over ``num_gpus`` (FSDP)."""
    return replace(recipe, num_gpus=int(num_gpus))
