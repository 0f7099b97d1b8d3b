"""The Cosmos rows of ``scvc bench``: the tiny Cosmos-Predict2 denoiser (configs/cosmos/tiny.yaml) in training.

Measured in the same run and the same way as the reference rows of :mod:`scvc_lightning.benchmarks.step`: a synthetic batch
of the shipped shards' shapes (every row a pair, 64 x 64 images through the space-to-depth codec, 192 x 8 x 8
latent frames), forward + backward + AdamW, the arms interleaved in rotating order, ratios as medians of per-round
ratios. Rows: step time of the method (lambda 2) over the control (lambda 0) with an A/A noise floor (goal <= 1.03),
the peak memory of a step, and the one batched two-branch forward + backward against two sequential ones (time and
peak memory). Needs the cosmos extra; without it the rows say "not measured" and why.
"""

from __future__ import annotations

import statistics
from typing import Any, Callable

import torch


def build_cosmos_module(lambda_cv: float, device: torch.device):
    """SCVCModule with the tiny random Cosmos denoiser of configs/cosmos/tiny.yaml, no ramp, AdamW."""
    from scvc_lightning.benchmarks.step import default_stats
    from scvc_lightning.denoisers import CosmosPredict2Denoiser
    from scvc_lightning.module import SCVCModule

    torch.manual_seed(0)
    denoiser = CosmosPredict2Denoiser(frame_channels=192, missing_text="zeros", seed=0)
    module = SCVCModule(denoiser=denoiser, lambda_cv=lambda_cv, ramp_fraction=0.0, check_invariant_targets=False)
    module.set_normalization(default_stats())
    module.to(device).train()
    return module, torch.optim.AdamW(module.parameters(), lr=3e-4, weight_decay=0.01)


def _peak(run: Callable[[], Any], device: torch.device) -> float:
    from scvc_lightning.benchmarks.step import peak_of

    return peak_of(run, device)


def _branch_pass(module, batch: dict[str, Any], batched: bool) -> Callable[[], None]:
    """Forward + backward of both branches of every pair, in one call of 2B rows or two calls of B rows."""
    from scvc_lightning.benchmarks.step import branch_inputs_of, make_branch_pass

    return make_branch_pass(module, *branch_inputs_of(module, batch), batched=batched)


def bench_cosmos(device: torch.device, batch_size: int, num_rounds: int) -> list:
    from scvc_lightning.benchmarks.common import (GOAL_STEP_RATIO, Row, interleaved_times, mib, ms,
                                                  not_measured, paired_ratio, to_device)
    from scvc_lightning.benchmarks.step import make_train_step, synthetic_batch

    figure = "tiny Cosmos-Predict2 denoiser"
    try:
        from scvc_lightning import diffusers_backend

        diffusers_backend.transformer_class()
    except ImportError as exc:
        return [not_measured(f"{figure}: training step", f"{exc}"[:200])]
    batch = to_device(synthetic_batch(batch_size), device)
    method = build_cosmos_module(2.0, device)
    fns = {"method": make_train_step(*method, batch),
           "control": make_train_step(*build_cosmos_module(0.0, device), batch),
           "control_again": make_train_step(*build_cosmos_module(0.0, device), batch)}
    times = interleaved_times(fns, num_rounds, num_warmup=3, device=device)
    controls = [0.5 * (a + b) for a, b in zip(times["control"], times["control_again"])]
    ratio = paired_ratio(times["method"], controls)
    noise = paired_ratio(times["control_again"], times["control"])
    verdict = "" if ratio <= GOAL_STEP_RATIO else (
        "; above the goal, within the A/A noise" if ratio - 1 <= abs(noise - 1) else "; GOAL MISSED")
    params = sum(p.numel() for p in method[0].denoiser.parameters())
    step_peak = _peak(make_train_step(*build_cosmos_module(2.0, device), batch), device)
    how_mem = ("torch.cuda.max_memory_allocated above the inputs" if device.type == "cuda"
               else "torch.profiler memory events (CPU allocator high-water mark above the inputs)")
    module, _ = build_cosmos_module(2.0, device)
    branch = {"batched": _branch_pass(module, batch, True), "sequential": _branch_pass(module, batch, False)}
    branch_times = interleaved_times(branch, max(6, num_rounds // 2), num_warmup=2, device=device)
    mem = {name: _peak(_branch_pass(build_cosmos_module(2.0, device)[0], batch, name == "batched"), device)
           for name in ("batched", "sequential")}
    size = f"batch {batch_size} pairs of 64x64 (192x8x8 latent frames), {params / 1e3:.0f} k-parameter transformer"
    return [
        Row(f"{figure}: training step, method (lambda 2) / control (lambda 0)",
            f"{ms(statistics.median(times['method']))} / step", f"{ms(statistics.median(controls))} / step",
            f"{ratio:.3f}", f"<= {GOAL_STEP_RATIO}",
            f"configs/cosmos/tiny.yaml, {size}, fwd+bwd+AdamW, {num_rounds} interleaved rounds; A/A {noise:.3f}"
            + verdict),
        Row(f"{figure}: peak memory of a training step (method)", mib(step_peak), note=how_mem),
        Row(f"{figure}: two branches, one batched fwd+bwd / two sequential",
            ms(statistics.median(branch_times["batched"])), ms(statistics.median(branch_times["sequential"])),
            f"{paired_ratio(branch_times['batched'], branch_times['sequential']):.3f}", "< 1",
            f"2 x {batch_size} rows, {max(6, num_rounds // 2)} interleaved rounds"),
        Row(f"{figure}: two branches, peak memory batched / sequential", mib(mem["batched"]), mib(mem["sequential"]),
            f"{mem['batched'] / mem['sequential']:.2f}" if mem["sequential"] > 0 else "", "", how_mem),
    ]
