"""``scvc bench``: the performance figures of scvc_lightning, measured side by side in one run, as a markdown table.

    scvc bench [--quick] [--out docs/benchmarks.md] [--shards shards] [--skip render,eval]
    python -m benchmarks [same options]

Rows (each measured on the current machine in this run; a row that cannot run says ``not measured: <why>``):

- training step of the method (lambda 2) over the control (lambda 0): reference denoiser at the default config
  sizes (configs/method.yaml), a synthetic batch the size of the shipped shards' (16 pairs of 64 x 64 images,
  every row a pair, the costliest case), forward + backward + AdamW; the two arms alternate in ABBA order and
  the ratio is the median of the per-round ratios, which cancels drift on a shared machine. Goal <= 1.03.
- the one batched two-branch forward + backward against two sequential ones (the same rows): time, and peak
  memory (CUDA: ``torch.cuda.max_memory_allocated``; CPU: the torch profiler's allocator high-water mark).
  Goal <= 0.9.
- both again at a larger denoiser (:data:`LARGER_DENOISER`; ``--skip large`` leaves them out).
- PairDataModule samples/s (after the epoch that starts its persistent workers) against raw tar reading of the
  same shards (goal >= 0.5) and against the training consumption (batch size / method step time; goal >= 10).
- pair rendering pairs/s against the raw render bound (``benchmarks/render_bench.py``), 1 and N processes.
- closed-loop evaluation episodes/min, lock-step batches against one episode at a time for the same episodes,
  with 1 worker (steady state, in this process) and N workers (spawned, start-up included); untrained policy, so
  every episode runs to the step limit. Goal >= 2.
- the paired task bootstrap: 10,000 resamples over 1,599 tasks.
- on CUDA also: bf16-mixed step time and peak memory against float32.
- the tiny Cosmos-Predict2 denoiser (configs/cosmos/tiny.yaml, the cosmos extra): method/control step time,
  peak step memory, batched against sequential two-branch forward (:mod:`scvc_lightning.bench_cosmos`).

The render, data and bootstrap rows reuse the scripts in the source tree's ``benchmarks/`` directory (found next
to the package of an editable install or in the working directory).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as dt
import io
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch

GOAL_STEP_RATIO = 1.03
GOAL_BRANCH_RATIO = 0.9
GOAL_DATA_OVER_CONSUMPTION = 10.0
GOAL_DATA_OVER_RAW = 0.5
GOAL_EVAL_SPEEDUP = 2.0
EVAL_BATCH_SIZE = 8  # the lock-step batch of the evaluation rows (EvalConfig's default)


@dataclass
class Row:
    """One line of the table: the figure, what was measured, what it is compared with, and the goal."""

    figure: str
    measured: str
    reference: str = ""
    ratio: str = ""
    goal: str = ""
    note: str = ""


def not_measured(figure: str, why: str) -> Row:
    return Row(figure, f"not measured: {why}")


# ----------------------------------------------------------------------------------------------------------------
# Machine facts and helpers


def machine_facts() -> dict[str, str]:
    load = os.getloadavg()
    facts = {
        "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": f"{os.cpu_count()} cores ({platform.processor() or platform.machine()})",
        "load average at start (1/5/15 min)": f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}",
        "python / torch": f"{platform.python_version()} / {torch.__version__}",
        "torch threads": str(torch.get_num_threads()),
        "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU only",
    }
    return facts


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved_times(fns: dict[str, Callable[[], Any]], num_rounds: int, num_warmup: int,
                      device: torch.device) -> dict[str, list[float]]:
    """Seconds per call of each function. Round ``r`` runs the names rotated by ``r`` and, every other pass of
    rotations, reversed (two arms: AB BA BA AB ...), so each arm takes every position equally often and slow drift
    and position effects cancel."""
    names = list(fns)
    for _ in range(num_warmup):
        for name in names:
            fns[name]()
    _sync(device)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(num_rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        for name in (order[::-1] if (r // len(names)) % 2 else order):
            start = time.perf_counter()
            fns[name]()
            _sync(device)
            times[name].append(time.perf_counter() - start)
    return times


def paired_ratio(numerator: list[float], denominator: list[float]) -> float:
    """Median of the per-round ratios (each round measures both arms back to back)."""
    return statistics.median(a / b for a, b in zip(numerator, denominator))


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f} ms"


def _mib(num_bytes: float) -> str:
    return f"{num_bytes / 2 ** 20:.0f} MiB"


# ----------------------------------------------------------------------------------------------------------------
# Training step: the reference denoiser at the default config sizes on a shipped-shard-sized batch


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


def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def make_train_step(module, optimizer, batch: dict[str, Any], autocast_dtype: torch.dtype | None = None
                    ) -> Callable[[], float]:
    """One optimizer step exactly as ``SCVCModule.training_step`` computes it (seeded noise, one forward)."""
    counter = {"step": 0}
    device = module.device

    def step() -> float:
        generator, perm_generator = module._generators(0, counter["step"])
        counter["step"] += 1
        with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            out = module.pair_forward(batch, generator=generator, perm_generator=perm_generator)
            loss = out["terms"].loss.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return float(loss.detach())

    return step


def bench_train_step(device: torch.device, batch_size: int, num_rounds: int,
                     denoiser: dict[str, int] | None = None) -> tuple[list[Row], float]:
    """Method over control step time; returns the rows and the method's seconds per step."""
    batch = _to(synthetic_batch(batch_size), device)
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
    row = Row(f"training step, method (lambda 2) / control (lambda 0){size}", f"{_ms(t_method)} / step",
              f"{_ms(t_control)} / step", f"{ratio:.3f}", f"<= {GOAL_STEP_RATIO}",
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
    batch = _to(synthetic_batch(batch_size), device)
    asm = module.assembler(batch)
    rows = torch.arange(batch_size, device=device)
    target_0 = asm.assemble(batch, torch.zeros(batch_size, dtype=torch.long), rows)
    target_p = asm.assemble(batch, torch.ones(batch_size, dtype=torch.long), rows)
    g = torch.Generator(device=device).manual_seed(0)
    sigma = torch.rand(batch_size, generator=g, device=device) * 2 + 0.1
    noise = torch.randn(target_0.shape, generator=g, device=device)
    s = sigma.reshape(-1, 1, 1, 1, 1)
    x_sigma = torch.cat([target_0 + s * noise, target_p + s * noise])
    clean = torch.cat([target_0, target_p])
    cond = module.conditioning(batch, torch.cat([rows, rows]))
    return module, x_sigma, torch.cat([sigma, sigma]), clean, cond


def make_branch_pass(module, x_sigma, sigma, clean, cond, batched: bool) -> Callable[[], None]:
    """Forward + backward of both branches, in one call of 2B rows or two calls of B rows."""
    from scvc_lightning.denoisers.base import Conditioning
    from scvc_lightning.sampling import denoise

    half = x_sigma.shape[0] // 2

    def cond_rows(sl: slice) -> Conditioning:
        return dataclasses.replace(cond, text=None if cond.text is None else cond.text[sl], text_embeddings=None)

    def run() -> None:
        module.zero_grad(set_to_none=True)
        if batched:
            out = denoise(module.denoiser, x_sigma, sigma, clean, cond, module.sigma_conditioning)
            loss = ((out - clean) ** 2).mean()
        else:
            first, second = slice(0, half), slice(half, 2 * half)
            out_0 = denoise(module.denoiser, x_sigma[first], sigma[first], clean[first], cond_rows(first),
                            module.sigma_conditioning)
            out_p = denoise(module.denoiser, x_sigma[second], sigma[second], clean[second], cond_rows(second),
                            module.sigma_conditioning)
            loss = 0.5 * (((out_0 - clean[first]) ** 2).mean() + ((out_p - clean[second]) ** 2).mean())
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
    run = make_branch_pass(*_branch_inputs(device, batch_size, denoiser), batched=batched)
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
    rows = [Row(f"two branches: one batched fwd+bwd / two sequential{size}", _ms(statistics.median(times["batched"])),
                _ms(statistics.median(times["sequential"])), f"{ratio:.3f}", f"<= {GOAL_BRANCH_RATIO}",
                f"2 x {batch_size} rows, {_size_label(denoiser)}, {num_rounds} interleaved rounds" + verdict)]
    if not with_memory:
        return rows
    mem_b, mem_s = peak_memory(device, batch_size, True, denoiser), peak_memory(device, batch_size, False, denoiser)
    how = ("torch.cuda.max_memory_allocated above the inputs" if device.type == "cuda"
           else "torch.profiler memory events (CPU allocator high-water mark above the inputs)")
    return rows + [Row(f"two branches: peak memory, batched / sequential{size}", _mib(mem_b), _mib(mem_s),
                       f"{mem_b / mem_s:.2f}" if mem_s > 0 else "", "", how)]


# ----------------------------------------------------------------------------------------------------------------
# bf16 on CUDA


def bench_bf16(device: torch.device, batch_size: int, num_rounds: int) -> list[Row]:
    if device.type != "cuda":
        return [not_measured("bf16-mixed training step / float32", "no CUDA device")]
    batch = _to(synthetic_batch(batch_size), device)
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
        Row("bf16-mixed training step / float32 (method)", _ms(statistics.median(times["bf16"])),
            _ms(statistics.median(times["fp32"])), f"{ratio:.3f}", "", f"batch {batch_size}, torch.autocast"),
        Row("bf16-mixed peak step memory / float32", _mib(peaks["bf16"]), _mib(peaks["fp32"]),
            f"{peaks['bf16'] / peaks['fp32']:.2f}", "", "torch.cuda.max_memory_allocated above the step's start"),
    ]


# ----------------------------------------------------------------------------------------------------------------
# Data, rendering, evaluation, bootstrap (reusing benchmarks/ where it exists)


def benchmarks_dir() -> Path | None:
    """The source tree's ``benchmarks/`` (next to ``src/`` of an editable install, or in the working directory)."""
    for root in (Path.cwd(), Path(__file__).resolve().parents[2]):
        if (root / "benchmarks" / "render_bench.py").is_file():
            if str(root) not in sys.path:
                sys.path.insert(0, str(root))
            return root / "benchmarks"
    return None


def _best_rate(run: Callable[[], int], repeats: int) -> float:
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        count = run()
        best = max(best, count / (time.perf_counter() - start))
    return best


def bench_data(shards: Path | None, batch_size: int, num_workers: int, repeats: int,
               method_step_s: float | None) -> list[Row]:
    figure = "PairDataModule samples/s"
    if benchmarks_dir() is None:
        return [not_measured(figure, "benchmarks/ scripts not found (run from a source checkout)")]
    from benchmarks.data_bench import datamodule_epoch, raw_tar_epoch, write_synthetic_shards

    from scvc_lightning.data.datamodule import PairDataModule

    with tempfile.TemporaryDirectory() as tmp:
        source = "shipped shards"
        if shards is None or not (shards / "index.json").is_file():
            shards = Path(tmp) / "shards"
            write_synthetic_shards(shards, 4, 128, 64)
            source = "synthetic 64x64 shards"
        raw = _best_rate(lambda: raw_tar_epoch(shards), repeats + 1)
        dm = PairDataModule(str(shards), batch_size=batch_size, num_workers=num_workers)
        dm.setup("fit")
        loader = dm.train_dataloader()
        first = _best_rate(lambda: datamodule_epoch(loader), 1)  # starts the (persistent) workers
        rate = _best_rate(lambda: datamodule_epoch(loader), repeats + 1)
        num = dm.index.num_samples("train")
    raw_ok = rate / raw >= GOAL_DATA_OVER_RAW
    rows = [Row(f"{figure} / raw tar reading", f"{rate:.0f} samples/s", f"{raw:.0f} samples/s", f"{rate / raw:.3f}",
                f">= {GOAL_DATA_OVER_RAW}", f"{source} ({num} train samples), batch {batch_size}, {num_workers} "
                f"workers, best of {repeats + 1} epochs after the first ({first:.0f} samples/s with the workers' "
                "start); raw = one process's tarfile walk touching every member" + ("" if raw_ok else "; GOAL MISSED"))]
    if method_step_s is not None:
        consumption = batch_size / method_step_s
        ok = rate / consumption >= GOAL_DATA_OVER_CONSUMPTION
        rows.append(Row(f"{figure} / training consumption", f"{rate:.0f} samples/s", f"{consumption:.0f} samples/s",
                        f"{rate / consumption:.1f}", f">= {GOAL_DATA_OVER_CONSUMPTION:g}",
                        "consumption = batch / method step time (row 1)" + ("" if ok else "; GOAL MISSED")))
    return rows


def bench_render(num_processes: int, quick: bool) -> list[Row]:
    figure = "pair rendering pairs/s / raw render bound"
    if benchmarks_dir() is None:
        return [not_measured(figure, "benchmarks/render_bench.py not found (run from a source checkout)")]
    try:
        from benchmarks.render_bench import measure

        from scvc_lightning.sim.backend import ensure_gl_default

        ensure_gl_default()
    except Exception as exc:  # robosuite / MuJoCo / OpenGL missing: the row says why
        return [not_measured(figure, f"{type(exc).__name__}: {exc}".splitlines()[0][:200])]
    rows = []
    for n in sorted({1, num_processes}):
        try:
            raw, pairs = measure(n, 64, 60 if quick else 200, 15 if quick else 60)
        except Exception as exc:
            return rows + [not_measured(f"{figure}, {n} process(es)", f"{type(exc).__name__}: {exc}"[:200])]
        rows.append(Row(f"{figure}, {n} process(es)", f"{pairs:.1f} pairs/s", f"{raw / 4:.1f} pairs/s",
                        f"{pairs / (raw / 4):.2f}", ">= 0.8",
                        f"Lift 64x64, 4 renders per pair, raw {raw:.0f} frames/s under the same load"))
    return rows


def _eval_checkpoint(root: Path, shards: Path | None) -> Path:
    """A 1-step ``scvc fit`` of configs/method.yaml sizes (the policy's cost does not depend on training)."""
    import yaml

    from scvc_lightning.cli import lightning_cli

    if shards is None or not (shards / "index.json").is_file():
        raise FileNotFoundError("needs the shipped shards (--shards) to build a checkpoint with their shapes")
    cfg = {"seed_everything": 0,
           "trainer": {"accelerator": "cpu", "max_steps": 1, "logger": False, "enable_progress_bar": False,
                       "default_root_dir": str(root),  # LightningCLI writes its config.yaml there
                       "enable_model_summary": False, "limit_val_batches": 0, "num_sanity_val_steps": 0,
                       "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                      "init_args": {"dirpath": str(root / "ckpt"), "filename": "bench"}}]},
           "model": {"lambda_cv": 2.0,
                     "optimizer": {"class_path": "torch.optim.AdamW", "init_args": {"lr": 3e-4}}},
           "data": {"shards": str(shards), "batch_size": 4, "num_workers": 0}}
    (root / "fit.yaml").write_text(yaml.safe_dump(cfg))
    with contextlib.redirect_stdout(io.StringIO()):
        cli = lightning_cli(["--config", str(root / "fit.yaml")], run=False)
        cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    return root / "ckpt" / "bench.ckpt"


def _timed_eval(ckpt: Path, out: Path, *, episodes: int, max_steps: int, workers: int, batch_size: int) -> float:
    """Seconds for ``scvc eval`` of ``episodes`` Lift episodes under the nominal camera."""
    from scvc_lightning.evaluation.cli import EvalConfig, evaluate

    config = EvalConfig(tasks=["Lift"], buckets=["nominal"], trials=episodes, max_steps={"Lift": max_steps},
                        workers=workers, batch_size=batch_size)
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        evaluate(config, ckpt, out, show_progress=False)
    return time.perf_counter() - start


def bench_eval(num_workers: int, quick: bool, shards: Path | None, batch_size: int = EVAL_BATCH_SIZE) -> list[Row]:
    """Lock-step batches of ``batch_size`` against one episode at a time, the same episodes side by side.

    One worker: in this process, after a warm-up that loads the policy and builds the envs both arms reuse (the
    steady state of a long evaluation), arms in ABBA order. N workers: spawned processes, start-up included.
    """
    figure = "closed-loop evaluation episodes/min"
    try:
        import scvc_lightning.evaluation.cli  # noqa: F401
    except Exception as exc:
        return [not_measured(figure, f"scvc_lightning.evaluation unavailable ({type(exc).__name__}: {exc})")]
    max_steps = 40 if quick else 150
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        try:
            ckpt = _eval_checkpoint(root, shards)
        except Exception as exc:
            return [not_measured(figure, f"no checkpoint ({type(exc).__name__}: {exc})"[:200])]
        runs = iter(range(10 ** 6))

        def timed(**kwargs: int) -> float:
            return _timed_eval(ckpt, root / f"eval{next(runs)}", max_steps=max_steps, **kwargs)

        for n in sorted({1, num_workers}):
            episodes = batch_size * n * (1 if quick else 2)
            try:
                if n == 1:
                    timed(episodes=batch_size, workers=1, batch_size=batch_size)  # warm-up: policy, envs, lanes
                    order = [1, batch_size, batch_size, 1]
                else:
                    order = [1, batch_size]
                seconds: dict[int, list[float]] = {1: [], batch_size: []}
                for b in order:
                    seconds[b].append(timed(episodes=episodes, workers=n, batch_size=b))
            except Exception as exc:
                rows.append(not_measured(f"{figure}, {n} worker(s)", f"{type(exc).__name__}: {exc}"[:200]))
                continue
            one, batched = (episodes / (statistics.mean(seconds[b]) / 60) for b in (1, batch_size))
            how = ("in this process, policy and envs built beforehand, ABBA" if n == 1
                   else f"{n} spawned workers, start-up (imports, checkpoint, envs) included")
            speedup = batched / one
            rows.append(Row(f"{figure}, {n} worker(s), lock-step batch {batch_size} / one at a time",
                            f"{batched:.1f} episodes/min", f"{one:.1f} episodes/min", f"{speedup:.2f}",
                            f">= {GOAL_EVAL_SPEEDUP:g}",
                            f"Lift, nominal camera, the same {episodes} episodes of {max_steps} steps (untrained "
                            f"policy runs to the limit), config-size model, 8 sampler steps per chunk; {how}"
                            + ("" if speedup >= GOAL_EVAL_SPEEDUP else "; GOAL MISSED")))
    return rows


def bench_bootstrap(repeats: int) -> list[Row]:
    figure = "paired task bootstrap, 10,000 resamples x 1,599 tasks"
    if benchmarks_dir() is None:
        return [not_measured(figure, "benchmarks/bootstrap_bench.py not found (run from a source checkout)")]
    from benchmarks.bootstrap_bench import synthetic_task_rates

    from scvc_lightning.stats import paired_task_bootstrap

    control, method = synthetic_task_rates(1_599)
    paired_task_bootstrap(control, method, num_resamples=100)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        paired_task_bootstrap(control, method, num_resamples=10_000, seed=0)
        times.append(time.perf_counter() - start)
    return [Row(figure, _ms(min(times)), note=f"best of {repeats}, median {_ms(statistics.median(times))}",
                goal="well under 1 s")]


# ----------------------------------------------------------------------------------------------------------------
# Table and command


def markdown(rows: list[Row], facts: dict[str, str], command: str, shared_note: str | None) -> str:
    lines = ["| figure | measured | compared with | ratio | goal | how |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.figure} | {r.measured} | {r.reference} | {r.ratio} | {r.goal} | {r.note} |")
    head = ["# Benchmarks", "",
            "Written by `scvc bench` (`python -m benchmarks`); every figure below was measured in one run on the "
            "machine described here. Rerun the command to regenerate this file; `--quick` takes about 2 to 3 minutes on 2 cores. "
            "What each row measures is in the docstring of `scvc_lightning.bench`.", "",
            f"Command: `{command}`", ""] + [f"- {k}: {v}" for k, v in facts.items()]
    if shared_note:
        head += ["", shared_note]
    return "\n".join(head + [""] + lines + ["", READING_NOTES]) + "\n"


READING_NOTES = """## Reading the table

- The A/A figure in each step row is the ratio of two identical control arms timed the same way: the noise
  floor of the step-time ratio on this machine at this load. A method/control ratio within it is a tie.
- The batched two-branch pass and the two sequential passes compute the same gradients (tested in
  `tests/scale/test_bench.py`); the memory row is the allocator high-water mark of one forward + backward, so
  the batched pass's larger single-op transients show there while the saved activations are the same.
- The data rows are measured after the epoch that starts the loader's persistent workers (the first epoch's
  rate is in the note). The raw reader is one process; PairDataModule runs two workers and the main process, so
  on a machine whose other processes leave one core free the ratio falls to about the ratio of CPU per sample
  (`benchmarks/data_bench.py` prints both).
- Evaluation: the same episodes in lock-step batches and one at a time. The 1-worker row is the steady state of
  a long evaluation (policy and envs built beforehand); the N-worker row includes every spawned worker's start-up,
  which dominates short runs. Batching shortens only the sampler's share of an episode ("Where the time goes").
- Rows marked `not measured` say why (no CUDA device, no OpenGL backend, no source checkout for `benchmarks/`)."""


# What follows this line in the --out file is kept when the table above it is rewritten: profiles measured by
# other commands (benchmarks/data_profile.py, benchmarks/eval_profile.py), each section naming its command.
KEPT_MARKER = "<!-- kept by scvc bench --out: the sections below name the commands that measured them -->"


def run(quick: bool = False, shards: Path | None = Path("shards"), skip: set[str] = frozenset(),
        device: str | None = None) -> tuple[list[Row], dict[str, str]]:
    """Measure every row; returns the rows and the machine facts (load average taken before anything runs)."""
    facts = machine_facts()
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    batch_size = 16
    rounds = 12 if quick else 30  # multiples of 6: every arm order equally often
    num_procs = max(2, os.cpu_count() or 1)
    rows: list[Row] = []
    step_rows, method_step = bench_train_step(dev, batch_size, rounds)
    rows += step_rows
    rows += bench_branches(dev, batch_size, max(6, rounds // 2))
    if "large" not in skip:
        large_rounds = 6 if quick else 12
        rows += bench_train_step(dev, batch_size, large_rounds, LARGER_DENOISER)[0]
        rows += bench_branches(dev, batch_size, large_rounds, LARGER_DENOISER, with_memory=False)
    if "cosmos" not in skip:
        from scvc_lightning.bench_cosmos import bench_cosmos

        rows += bench_cosmos(dev, batch_size, rounds)
    if dev.type == "cuda":
        rows += bench_bf16(dev, batch_size, rounds)
    if "data" not in skip:
        rows += bench_data(shards, batch_size, num_workers=2, repeats=1 if quick else 3, method_step_s=method_step)
    rows += (bench_render(num_procs, quick) if "render" not in skip
             else [not_measured("pair rendering pairs/s / raw render bound", "skipped with --skip render")])
    rows += (bench_eval(num_procs, quick, shards) if "eval" not in skip
             else [not_measured("closed-loop evaluation episodes/min", "skipped with --skip eval")])
    if "liberoplus" not in skip:
        from scvc_lightning.bench_liberoplus import bench_liberoplus

        rows += bench_liberoplus(num_procs, quick, shards)
    rows += bench_bootstrap(3 if quick else 5)
    return rows, facts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="scvc bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer rounds and episodes (about 2 to 3 minutes on 2 cores)")
    parser.add_argument("--out", type=Path, default=None, help="also write the table to this markdown file")
    parser.add_argument("--shards", type=Path, default=Path("shards"),
                        help="shard directory for the data and eval rows (default: %(default)s)")
    parser.add_argument("--skip", default="",
                        help="comma-separated rows to skip: data, render, eval, large, liberoplus, cosmos")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    args = parser.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    unknown = skip - {"data", "render", "eval", "large", "liberoplus", "cosmos"}
    if unknown:
        parser.error(f"--skip {sorted(unknown)}: choose from data, render, eval, large, liberoplus, cosmos")
    via_module = Path(sys.argv[0]).parent.name == "benchmarks"  # `python -m benchmarks` runs its __main__.py
    prefix = "python -m benchmarks " if via_module else "scvc bench "
    command = prefix + " ".join(sys.argv[1:] if argv is None else argv)
    rows, facts = run(args.quick, args.shards, skip, args.device)
    load = os.getloadavg()[0]
    shared = None
    if float(facts["load average at start (1/5/15 min)"].split()[0]) > 0.5 * (os.cpu_count() or 1) or load > 1:
        shared = (f"Note: the machine was shared (load average {facts['load average at start (1/5/15 min)']} at "
                  f"start, {load:.2f} at the end on {os.cpu_count()} cores); absolute times are inflated, the "
                  "interleaved ratios much less so.")
    text = markdown(rows, facts, command.strip(), shared)
    print(text)
    if args.out is not None:
        write_report(args.out, text)
    return 0


def write_report(path: Path, text: str) -> None:
    """Write the table to ``path``, keeping whatever an existing file has after :data:`KEPT_MARKER`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    kept = path.read_text().partition(KEPT_MARKER)[2] if path.is_file() else ""
    path.write_text(text + (f"\n{KEPT_MARKER}{kept}" if kept else ""))


if __name__ == "__main__":
    sys.exit(main())
