"""``scvc demos``: scripted demonstrations of LIBERO base tasks in LIBERO's file format, and the experts' success on
the official initial states (:mod:`scvc_lightning.sim.liberoplus.demos`; needs the liberoplus extra).

    scvc demos --config configs/libero/demos.yaml [--workers 2]       # <out>/<suite>/<task>_demo.hdf5, resumable
    scvc demos --config configs/libero/demos.yaml --measure           # the expert from each official init state
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
from pathlib import Path
from typing import Any

import yaml

from scvc_lightning.commands import fail

KEYS = {"out", "work", "seed", "noise_std", "max_steps", "num_demos", "tasks", "measure_states"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc demos", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="demos YAML, e.g. configs/libero/demos.yaml")
    parser.add_argument("--workers", type=int, default=1, help="tasks recorded side by side (processes)")
    parser.add_argument("--tasks", nargs="+", help="only these of the config's tasks")
    parser.add_argument("--num-demos", type=int, help="override num_demos")
    parser.add_argument("--measure", action="store_true",
                        help="instead of recording: the expert (no noise) from each official initial state")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def load(path: str) -> dict[str, Any]:
    data = yaml.safe_load(Path(path).read_text()) or {}
    unknown = sorted(set(data) - KEYS)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; the keys are {sorted(KEYS)}")
    if not data.get("tasks"):
        raise ValueError(f"{path}: list the base tasks under tasks")
    return {"out": "data/libero_demos", "work": "data/libero_demos_work", "seed": 0, "noise_std": 0.1,
            "max_steps": 400, "num_demos": 50, "measure_states": 50, **data}


def _record(job: tuple[dict[str, Any], str, bool]) -> dict[str, Any]:
    config, task, progress = job
    from scvc_lightning.sim.liberoplus.demos import DemoSpec, write_demo_file
    from scvc_lightning.sim.liberoplus.tasks import resolve_task

    suite = resolve_task(task).suite
    spec = DemoSpec(task, config["num_demos"], seed=config["seed"], noise_std=config["noise_std"],
                    max_steps=config["max_steps"])
    return write_demo_file(spec, Path(config["out"]) / suite / f"{task}_demo.hdf5", Path(config["work"]),
                           show_progress=progress)


def _measure(job: tuple[dict[str, Any], str, bool]) -> dict[str, Any]:
    config, task, _ = job
    from scvc_lightning.sim.liberoplus.demos import measure_expert

    outcomes = measure_expert(task, config["measure_states"], max_steps=config["max_steps"])
    return {"task": task, "successes": int(sum(outcomes)), "trials": len(outcomes),
            "failed_states": [k for k, ok in enumerate(outcomes) if not ok]}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = load(args.config)
    except (OSError, ValueError) as exc:
        return fail("scvc demos", exc)
    if args.num_demos is not None:
        config["num_demos"] = args.num_demos
    tasks = args.tasks or list(config["tasks"])
    unknown = [t for t in tasks if t not in config["tasks"]]
    if unknown:
        print(f"scvc demos: --tasks {unknown} are not in {args.config}", file=sys.stderr)
        return 2
    fn = _measure if args.measure else _record
    jobs = [(config, task, not args.no_progress and args.workers == 1) for task in tasks]
    if args.workers > 1:
        with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
            results = pool.map(fn, jobs)
    else:
        results = [fn(job) for job in jobs]
    if args.measure:
        from scvc_lightning.stats import wilson_interval

        lines = ["| task | success | Wilson 95% | failed initial states |", "|---|---:|---|---|"]
        for r in results:
            low, high = wilson_interval(r["successes"], r["trials"])
            lines.append(f"| {r['task']} | {r['successes']}/{r['trials']} | [{100 * low:.0f}%, {100 * high:.0f}%] | "
                         f"{r['failed_states'] or 'none'} |")
        print("\n".join(lines))
        out = Path(config["out"])
        out.mkdir(parents=True, exist_ok=True)
        (out / "expert_success.json").write_text(json.dumps(results, indent=1) + "\n")
    else:
        print(json.dumps(results, indent=1))
    return 0
