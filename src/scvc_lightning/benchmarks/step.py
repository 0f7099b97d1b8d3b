"""The training-step rows of ``scvc bench``: method over control step time, the one batched two-branch pass
against two sequential ones (time and peak memory), both at a larger denoiser, and bf16 on CUDA."""

from __future__ import annotations

import contextlib
import io
import statistics
from typing import Any, Callable

import torch

from scvc_lightning.benchmarks.common import (GOAL_BRANCH_RATIO, GOAL_STEP_RATIO, Row, interleaved_times, mib, ms,
                                              not_measured, paired_ratio, to_device)


def default_stats(num_proprio: int = 8, action_dim: int = 7) -> dict[str, dict[str, list[float]]]:
    from scvc_lightning.data import schema

    return {k: {"min": [-1.0] * n, "max": [1.0] * n} for k, n in
            [(schema.PROPRIO, num_proprio), (schema.PROPRIO_FUTURE, num_proprio), (schema.ACTIONS, action_dim),
             (schema.VALUE, 1)]}


def synthetic_batch(batch_size: int = 16, image_size: int = 64, num_proprio: int = 8, chunk: int = 16,
                    action_dim: int = 7, seed: int = 0) -> dict[str, Any]:
    """A collated batch with the shipped shards' shapes; every row is a demo pair (P = B)."""
    from scvc_lightning.data import schema

    g = torch.Generator().manual_seed(seed)
    b = batch_size

    def images() -> torch.Tensor:
        return torch.randint(0, 256, (b, 2, 3, image_size, image_size), dtype=torch.uint8, generator=g)

    return {
        schema.IMAGE_CURRENT: images(), schema.IMAGE_FUTURE: images(),  # uint8 (B, V, 3, H, W)
        schema.PROPRIO: torch.rand(b, num_proprio, generator=g) * 2 - 1,
        schema.PROPRIO_FUTURE: torch.rand(b, num_proprio, generator=g) * 2 - 1,
        schema.ACTIONS: torch.rand(b, chunk, action_dim, generator=g) * 2 - 1,  # (B, K, A)
        schema.VALUE: torch.rand(b, 1, generator=g) * 2 - 1,
        schema.IS_PAIR: torch.ones(b, dtype=torch.bool),
        schema.CAMERA: torch.zeros(b, 2, 5),
        schema.KEY: [f"bench{i:03d}" for i in range(b)],
        schema.LANGUAGE: ["lift the red cube"] * b,
    }


# The second size of the step rows: 1.5x the width and depth of configs/method.yaml's (about 3.4x the FLOPs of
# the transformer blocks), small enough for the quick run on 2 CPU cores.
LARGER_DENOISER = {"dim": 192, "depth": 6, "num_heads": 6}


def _size_label(denoiser: dict[str, int] | None) -> str:
    if not denoiser:
        return "reference denoiser at config sizes"
    return "reference denoiser at " + ", ".join(f"{k} {v}" for k, v in denoiser.items())


def build_module(lambda_cv: float, device: torch.device, denoiser: dict[str, int] | None = None):
    """SCVCModule with the reference denoiser at its defaults (= configs/method.yaml) or at the sizes in
    ``denoiser`` (ReferenceDenoiser arguments), no ramp, AdamW."""
    from scvc_lightning.denoisers import ReferenceDenoiser
    from scvc_lightning.module import SCVCModule

    torch.manual_seed(0)
    extra = {"denoiser": ReferenceDenoiser(**denoiser)} if denoiser else {}
    module = SCVCModule(lambda_cv=lambda_cv, ramp_fraction=0.0, check_invariant_targets=False, **extra)
    module.set_normalization(default_stats())
    module.to(device).train()
    optimizer = torch.optim.AdamW(module.parameters(), lr=3e-4, weight_decay=0.01)
    return module, optimizer



def make_train_step(module, optimizer, batch: dict[str, Any], autocast_dtype: torch.dtype | None = None
                    ) -> Callable[[], float]:
    """One optimizer step exactly as ``SCVCModule.training_step`` computes it (seeded noise, one forward)."""
    counter = {"step": 0}
    device = module.device

    def step() -> float:
        generator, perm_generator = module.noise_generators(0, counter["step"])
        counter["step"] += 1
        optimizer.zero_grad(set_to_none=True)  # before the forward, as Lightning does: no gradients held through it
        with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            out = module.pair_forward(batch, generator=generator, perm_generator=perm_generator)
            loss = out["terms"].loss.mean()
        loss.backward()
        optimizer.step()
        return float(loss.detach())

    return step


def bench_train_step(device: torch.device, batch_size: int, num_rounds: int,
                     denoiser: dict[str, int] | None = None) -> tuple[list[Row], float]:
    """Method over control step time; returns the rows and the method's seconds per step."""
    batch = to_device(synthetic_batch(batch_size), device)
    fns = {"method": make_train_step(*build_module(2.0, device, denoiser), batch),
           "control": make_train_step(*build_module(0.0, device, denoiser), batch),
           # a second, identical control arm: its ratio to the first is the noise floor of this measurement
           "control_again": make_train_step(*build_module(0.0, device, denoiser), batch)}
    times = interleaved_times(fns, num_rounds, num_warmup=3, device=device)
    # Two control instances, averaged per round: what is left of an instance's own speed (allocation, cache
    # placement) cancels, and their ratio to each other (A/A) shows the noise floor.
    controls = [0.5 * (a + b) for a, b in zip(times["control"], times["control_again"])]
    ratio = paired_ratio(times["method"], controls)
    noise = paired_ratio(times["control_again"], times["control"])
    t_method, t_control = statistics.median(times["method"]), statistics.median(controls)
    verdict = "" if ratio <= GOAL_STEP_RATIO else (
        "; above the goal, within the A/A noise" if ratio - 1 <= abs(noise - 1) else "; GOAL MISSED")
    size = "" if not denoiser else ", larger denoiser"
    row = Row(f"training step, method (lambda 2) / control (lambda 0){size}", f"{ms(t_method)} / step",
              f"{ms(t_control)} / step", f"{ratio:.3f}", f"<= {GOAL_STEP_RATIO}",
              f"batch {batch_size} pairs of 64x64, {_size_label(denoiser)}, fwd+bwd+AdamW, {num_rounds} "
              f"interleaved rounds, median of per-round ratios to the mean of two control instances; A/A (one control "
              f"instance / the other): {noise:.3f}"
              + verdict)
    return [row], t_method


# ----------------------------------------------------------------------------------------------------------------
# One batched two-branch forward against two sequential forwards


def _branch_inputs(device: torch.device, batch_size: int, denoiser: dict[str, int] | None = None):
    """(denoiser, x_sigma (2B, T, C, H, W), sigma (2B,), clean (2B, ...), cond) of a method batch."""
    module, _ = build_module(2.0, device, denoiser)
    return (module, *branch_inputs_of(module, to_device(synthetic_batch(batch_size), device)))


def branch_inputs_of(module, batch: dict[str, Any]):
    """(x_sigma (2B, T, C, H, W), sigma (2B,), clean (2B, ...), cond) of both views of ``batch`` for ``module``:
    one seeded noise draw (sigma in [0.1, 2.1)) shared by the two views, as the method's objective draws it."""
    from scvc_lightning.edm import expand_like

    device = module.device
    b = batch["actions"].shape[0]
    asm = module.assembler(batch)
    rows = torch.arange(b, device=device)
    target_0 = asm.assemble(batch, torch.zeros(b, dtype=torch.long), rows)
    target_p = asm.assemble(batch, torch.ones(b, dtype=torch.long), rows)
    g = torch.Generator(device=device).manual_seed(0)
    sigma = torch.rand(b, generator=g, device=device) * 2 + 0.1
    noise = torch.randn(target_0.shape, generator=g, device=device)
    s = expand_like(sigma, target_0)
    x_sigma = torch.cat([target_0 + s * noise, target_p + s * noise])
    cond = module.conditioning(batch, torch.cat([rows, rows]))
    return x_sigma, torch.cat([sigma, sigma]), torch.cat([target_0, target_p]), cond


def make_branch_pass(module, x_sigma, sigma, clean, cond, batched: bool,
                     autocast_dtype: torch.dtype | None = None) -> Callable[[], None]:
    """Forward + backward of both branches, in one call of 2B rows or two calls of B rows (the forward under
    ``autocast_dtype`` when given, as bf16-mixed runs it; the backward outside autocast)."""
    from scvc_lightning.sampling import denoise

    half = x_sigma.shape[0] // 2
    device_type = x_sigma.device.type

    def run() -> None:
        module.zero_grad(set_to_none=True)
        with torch.autocast(device_type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            if batched:
                out = denoise(module.denoiser, x_sigma, sigma, clean, cond, module.sigma_conditioning)
                loss = ((out.float() - clean) ** 2).mean()
            else:
                first, second = slice(0, half), slice(half, 2 * half)
                losses = []
                for sl in (first, second):  # each half with its own rows' text and text embeddings
                    rows = torch.arange(sl.start, sl.stop, device=x_sigma.device)
                    out = denoise(module.denoiser, x_sigma[sl], sigma[sl], clean[sl], cond.select(rows),
                                  module.sigma_conditioning)
                    losses.append(((out.float() - clean[sl]) ** 2).mean())
                loss = 0.5 * (losses[0] + losses[1])
        loss.backward()

    return run


def profiled_peak(run: Callable[[], Any]) -> float:
    """Peak bytes allocated by torch on the CPU during ``run()``, above what was allocated before it.

    From ``torch.profiler`` with ``profile_memory=True``: each op event carries the bytes it allocated net of what
    it freed (``self_cpu_memory_usage``) and allocations outside any op come as ``[memory]`` events; their running
    sum in start order peaks at the call's high-water mark (to within one op's transient, attributed at its start).
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        run()
    level = peak = 0
    for e in sorted(prof.events(), key=lambda e: e.time_range.start):
        level += e.cpu_memory_usage if e.name == "[memory]" else e.self_cpu_memory_usage
        peak = max(peak, level)
    return float(peak)


def peak_memory(device: torch.device, batch_size: int, batched: bool, denoiser: dict[str, int] | None = None) -> float:
    return peak_of(make_branch_pass(*_branch_inputs(device, batch_size, denoiser), batched=batched), device)


def peak_of(run: Callable[[], Any], device: torch.device) -> float:
    """Bytes above the inputs that one call of ``run`` peaks at: CUDA's counters, or the CPU profiler's events."""
    run()  # warm-up: lazily created state (optimizer-free here, but autograd and allocator caches)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        run()
        torch.cuda.synchronize(device)
        return float(torch.cuda.max_memory_allocated(device) - base)
    with contextlib.redirect_stderr(io.StringIO()):
        return profiled_peak(run)


def bench_branches(device: torch.device, batch_size: int, num_rounds: int, denoiser: dict[str, int] | None = None,
                   with_memory: bool = True) -> list[Row]:
    inputs = _branch_inputs(device, batch_size, denoiser)
    fns = {"batched": make_branch_pass(*inputs, batched=True), "sequential": make_branch_pass(*inputs, batched=False)}
    times = interleaved_times(fns, num_rounds, num_warmup=2, device=device)
    ratio = paired_ratio(times["batched"], times["sequential"])
    size = "" if not denoiser else ", larger denoiser"
    verdict = "" if ratio <= GOAL_BRANCH_RATIO else "; GOAL MISSED"
    rows = [Row(f"two branches: one batched fwd+bwd / two sequential{size}", ms(statistics.median(times["batched"])),
                ms(statistics.median(times["sequential"])), f"{ratio:.3f}", f"<= {GOAL_BRANCH_RATIO}",
                f"2 x {batch_size} rows, {_size_label(denoiser)}, {num_rounds} interleaved rounds" + verdict)]
    if not with_memory:
        return rows
    mem_b, mem_s = peak_memory(device, batch_size, True, denoiser), peak_memory(device, batch_size, False, denoiser)
    how = ("torch.cuda.max_memory_allocated above the inputs" if device.type == "cuda"
           else "torch.profiler memory events (CPU allocator high-water mark above the inputs)")
    return rows + [Row(f"two branches: peak memory, batched / sequential{size}", mib(mem_b), mib(mem_s),
                       f"{mem_b / mem_s:.2f}" if mem_s > 0 else "", "", how)]


# ----------------------------------------------------------------------------------------------------------------
# bf16 on CUDA


def bench_bf16(device: torch.device, batch_size: int, num_rounds: int) -> list[Row]:
    if device.type != "cuda":
        return [not_measured("bf16-mixed training step / float32", "no CUDA device")]
    batch = to_device(synthetic_batch(batch_size), device)
    peaks = {}
    fns = {}
    for name, dtype in (("bf16", torch.bfloat16), ("fp32", None)):
        step = make_train_step(*build_module(2.0, device), batch, autocast_dtype=dtype)
        step()
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        step()
        torch.cuda.synchronize(device)
        peaks[name] = torch.cuda.max_memory_allocated(device) - base
        fns[name] = step
    times = interleaved_times(fns, num_rounds, num_warmup=2, device=device)
    ratio = paired_ratio(times["bf16"], times["fp32"])
    return [
        Row("bf16-mixed training step / float32 (method)", ms(statistics.median(times["bf16"])),
            ms(statistics.median(times["fp32"])), f"{ratio:.3f}", "", f"batch {batch_size}, torch.autocast"),
        Row("bf16-mixed peak step memory / float32", mib(peaks["bf16"]), mib(peaks["fp32"]),
            f"{peaks['bf16'] / peaks['fp32']:.2f}", "", "torch.cuda.max_memory_allocated above the step's start"),
    ]
