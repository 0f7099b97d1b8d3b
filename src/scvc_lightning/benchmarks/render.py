"""Pair-rendering throughput against the raw MuJoCo render rate of the same scene, measured in the same run.

    python -m scvc_lightning.benchmarks.render [--processes N] [--pairs 60] [--frames 200] [--image-size 64]

A pair costs 4 agentview renders (nominal and perturbed camera, at t and t+K), so the render-bound pair rate is
(raw frames/s) / 4. For 1 process and for N processes (each with its own env and GL context, started with spawn,
timed from a barrier after setup; raw frames are rendered before and after the pairs under the same load), prints the raw frame rate, that bound, the measured pairs/s of the real pair
path (state restore, camera placement, renders, PNG encoding, sample checksums) and the fraction of the bound
reached (goal >= 0.8).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

from scvc_lightning.benchmarks.common import Row, not_measured


def _setup(image_size: int):
    from scvc_lightning.sim.env import make_env
    from scvc_lightning.sim.episodes import record_episode
    from scvc_lightning.sim.experts import make_expert
    from scvc_lightning.sim.pairs import episode_rows, sample_timesteps

    env = make_env("Lift", image_size=image_size)
    episode = record_episode(env, make_expert("Lift"), kind="demo", index=0, seed=0, max_steps=200)
    rows = episode_rows(episode, "train", sample_timesteps(episode, episode.num_steps, seed=0))
    cameras = [[25.0 * ((i % 5) - 2), 8.0 * (i % 2), 100.0 + 10 * (i % 4), 0.0, 0.0] for i in range(len(rows))]
    for row, camera in zip(rows, cameras):
        row["camera_perturbed"] = camera
    return env, episode, rows


def _raw_frames(env, num_frames: int) -> float:
    from scvc_lightning.sim.env import AGENTVIEW

    size = env.settings.image_size
    env.sim.render(width=size, height=size, camera_name=AGENTVIEW)  # warm-up
    start = time.perf_counter()
    for _ in range(num_frames):
        env.sim.render(width=size, height=size, camera_name=AGENTVIEW)
    return time.perf_counter() - start


def _pairs(env, episode, rows, num_pairs: int) -> float:
    from scvc_lightning.sim.pairs import render_pair

    render_pair(env, episode, rows[0])  # warm-up
    start = time.perf_counter()
    for i in range(num_pairs):
        render_pair(env, episode, rows[i % len(rows)])
    return time.perf_counter() - start


def _worker(image_size: int, num_frames: int, num_pairs: int, barrier, results) -> None:
    """raw frames, pairs, raw frames again: phases aligned by barriers, so the bound is measured under the same
    load as the pairs (these machines are shared) and averaged from both sides of the pair phase."""
    env, episode, rows = _setup(image_size)
    spans = []
    for phase in ("raw", "pairs", "raw"):
        barrier.wait()
        start = time.perf_counter()
        if phase == "raw":
            _raw_frames(env, num_frames // 2)
        else:
            _pairs(env, episode, rows, num_pairs)
        spans.append((start, time.perf_counter()))
    results.put(spans)
    env.close()


def measure(num_processes: int, image_size: int, num_frames: int, num_pairs: int) -> tuple[float, float]:
    """(raw frames/s, pairs/s) of ``num_processes`` concurrent spawned workers, each phase timed from its barrier
    to the last finish (perf_counter is system-wide CLOCK_MONOTONIC on Linux, so spans compare across processes)."""
    context = mp.get_context("spawn")
    barrier = context.Barrier(num_processes)
    results = context.Queue()
    procs = [context.Process(target=_worker, args=(image_size, num_frames, num_pairs, barrier, results))
             for _ in range(num_processes)]
    for p in procs:
        p.start()
    spans = [results.get(timeout=600) for _ in procs]  # a worker that died must not hang the benchmark
    for p in procs:
        p.join()

    def rate(phase: int, count: int) -> float:
        return num_processes * count / (max(s[phase][1] for s in spans) - min(s[phase][0] for s in spans))

    raw = 0.5 * (rate(0, num_frames // 2) + rate(2, num_frames // 2))
    return raw, rate(1, num_pairs)


def bench_render(num_processes: int, quick: bool) -> list[Row]:
    figure = "pair rendering pairs/s / raw render bound"
    try:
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


def report(argv: list[str] | None = None) -> str:
    """Parse ``argv`` (``python -m scvc_lightning.benchmarks.render --help``), measure, and return the report this
    script prints."""
    out: list[str] = []
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--pairs", type=int, default=60, help="pairs rendered per process")
    parser.add_argument("--frames", type=int, default=200, help="raw frames rendered per process")
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args(argv)

    from scvc_lightning.sim.backend import ensure_gl_default

    ensure_gl_default()  # what the spawned workers inherit
    counts = sorted({1, max(1, args.processes)})
    lines = [(str(n), *measure(n, args.image_size, args.frames, args.pairs)) for n in counts]
    out.append(f"Lift agentview, {args.image_size}x{args.image_size}, MSAA off, reflections off, "
               f"{os.cpu_count()} CPUs, MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    out.append(f"{'processes':>9} {'raw frames/s':>13} {'bound pairs/s':>14} {'pairs/s':>9} {'fraction':>9}")
    for procs, raw, pairs in lines:
        out.append(f"{procs:>9} {raw:>13.1f} {raw / 4:>14.1f} {pairs:>9.1f} {pairs / (raw / 4):>9.2f}")
    return "\n".join(out)


if __name__ == "__main__":
    print(report())
