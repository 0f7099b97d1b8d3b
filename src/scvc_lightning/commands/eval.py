"""``scvc eval``: parse, print, exit code over :mod:`scvc_lightning.evaluation.bucketed` (robosuite tasks) and
:mod:`scvc_lightning.evaluation.liberoplus` (a config with ``benchmark: liberoplus``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from scvc_lightning.evaluation import bucketed, liberoplus
from scvc_lightning.evaluation.bucketed import EvalConfig, EvalConfigError, evaluate
from scvc_lightning.evaluation.liberoplus import LiberoEvalConfig
from scvc_lightning.evaluation.masking import FILLS, MASK_TARGETS
from scvc_lightning.evaluation.policy import CheckpointError
from scvc_lightning.evaluation.rollout import ENV_STEPS, EvalPlanError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc eval", description=bucketed.__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/eval.yaml", help="eval YAML (default: %(default)s)")
    parser.add_argument("--ckpt", required=True, help="checkpoint written by `scvc fit`")
    parser.add_argument("--out", required=True, help="run directory (episodes.jsonl, summaries, videos)")
    parser.add_argument("--workers", type=int, help="evaluation processes (overrides the config)")
    parser.add_argument("--batch-size", type=int, help="episodes per worker in lock-step (overrides the config; "
                                                       "LIBERO-Plus: tasks per worker in lock-step)")
    parser.add_argument("--official-tasks", help="LIBERO-Plus task_classification.json (overrides the config)")
    parser.add_argument("--tasks", nargs="+", help="override tasks")
    parser.add_argument("--buckets", nargs="+", help="override buckets")
    parser.add_argument("--trials", type=int, help="override trials per cell")
    parser.add_argument("--tuples-per-bucket", type=int, help="override tuples_per_bucket")
    parser.add_argument("--max-steps", type=int, help="one step limit for every task (overrides max_steps)")
    parser.add_argument("--num-sample-steps", type=int, help="override num_sample_steps")
    parser.add_argument("--num-execute-steps", type=int,
                        help="override num_execute_steps (actions of each sampled chunk run before replanning)")
    parser.add_argument("--seed", type=int, help="override the base seed")
    parser.add_argument("--weights", choices=("ema", "current"), help="override weights")
    parser.add_argument("--mask", choices=(*MASK_TARGETS, "none"), help="masking audit: blank this stream")
    parser.add_argument("--fill", choices=FILLS, help="fill of the masked stream (default black)")
    parser.add_argument("--videos", type=int, help="episodes that get a GIF + PNG strip")
    parser.add_argument("--env-step", choices=ENV_STEPS,
                        help="lean (default): robosuite's step without its bookkeeping, the same state bit for bit; "
                             "robosuite: robosuite's own env.step")
    parser.add_argument("--allow-mismatch", action="store_true",
                        help="run a checkpoint trained on other scenes or at another image size anyway (warned "
                             "about and recorded; refused without this flag)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parts = parser.add_argument_group("job arrays: one part per array task, then one --merge")
    parts.add_argument("--shard-index", type=int, help="this job-array part (with --num-shards), into OUT/part-I-of-N")
    parts.add_argument("--num-shards", type=int, help="number of job-array parts")
    parts.add_argument("--merge", action="store_true", help="merge the --num-shards parts into --out")
    benchmark = parser.add_argument_group("LIBERO-Plus (a config with benchmark: liberoplus, docs/liberoplus.md)")
    benchmark.add_argument("--suites", nargs="+", help="override suites")
    benchmark.add_argument("--base-tasks", nargs="+",
                           help="only the official camera tasks of these base tasks (grouped into the buckets; "
                                "the summary names the buckets without a tuple)")
    return parser


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    data = EvalConfig.from_yaml(args.config).to_dict()
    simple = {"workers": args.workers, "batch_size": args.batch_size, "official_tasks": args.official_tasks,
              "tasks": args.tasks,
              "buckets": args.buckets, "trials": args.trials, "tuples_per_bucket": args.tuples_per_bucket,
              "num_sample_steps": args.num_sample_steps, "num_execute_steps": args.num_execute_steps,
              "seed": args.seed, "weights": args.weights, "fill": args.fill, "videos": args.videos,
              "env_step": args.env_step, "allow_mismatch": True if args.allow_mismatch else None}
    data.update({k: v for k, v in simple.items() if v is not None})
    if args.mask is not None:
        data["mask"] = None if args.mask == "none" else args.mask
    if args.max_steps is not None:
        data["max_steps"] = {task: args.max_steps for task in data["tasks"]}
    return EvalConfig.from_dict(data, "command line")


def liberoplus_config_from_args(args: argparse.Namespace) -> LiberoEvalConfig:
    """The YAML of ``--config`` with the command line's overrides (the robosuite evaluator's flags)."""
    data = yaml.safe_load(Path(args.config).read_text()) or {}
    simple = {"workers": args.workers, "official_tasks": args.official_tasks, "tasks": args.tasks,
              "buckets": args.buckets, "trials": args.trials, "tuples_per_bucket": args.tuples_per_bucket,
              "num_sample_steps": args.num_sample_steps, "num_execute_steps": args.num_execute_steps,
              "seed": args.seed, "weights": args.weights,
              "fill": args.fill, "videos": args.videos, "suites": args.suites, "env_step": args.env_step,
              "batch_size": args.batch_size, "allow_mismatch": True if args.allow_mismatch else None,
              "base_tasks": args.base_tasks}
    data.update({k: v for k, v in simple.items() if v is not None})
    if data.get("buckets") == [liberoplus.ALL_BUCKETS]:
        data["buckets"] = liberoplus.ALL_BUCKETS
    if args.mask is not None:
        data["mask"] = None if args.mask == "none" else args.mask
    if args.max_steps is not None:
        data["max_steps"] = {suite: args.max_steps for suite in data.get("suites", LiberoEvalConfig().suites)}
    return LiberoEvalConfig.from_dict(data, "command line")


def _main_liberoplus(args: argparse.Namespace) -> int:
    """``scvc eval`` for a ``benchmark: liberoplus`` config."""
    from scvc_lightning.sim.backend import RenderBackendError
    from scvc_lightning.sim.liberoplus import LiberoPlusMissingError, NotACameraTaskError, UnknownTaskError

    try:
        config = liberoplus_config_from_args(args)
        if args.merge:
            if args.num_shards is None:
                raise EvalConfigError("--merge needs --num-shards N, the size of the job array that ran the parts")
            liberoplus.merge(config, args.ckpt, args.out, args.num_shards)
        else:
            if args.shard_index is not None and args.num_shards is None:
                raise EvalConfigError("--shard-index needs --num-shards")
            liberoplus.evaluate(config, args.ckpt, args.out, shard_index=args.shard_index,
                                num_shards=args.num_shards, show_progress=not args.no_progress)
    except (EvalConfigError, EvalPlanError, CheckpointError, RenderBackendError, FileNotFoundError,
            LiberoPlusMissingError, UnknownTaskError, NotACameraTaskError) as exc:
        print(f"scvc eval: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if liberoplus.is_liberoplus_config(args.config):
        return _main_liberoplus(args)
    if args.suites or args.base_tasks:
        print("scvc eval: --suites and --base-tasks are for LIBERO-Plus configs (benchmark: liberoplus, e.g. "
              "configs/eval_liberoplus.yaml)", file=sys.stderr)
        return 2
    from scvc_lightning.sim.backend import RenderBackendError

    try:
        if args.merge:
            if args.num_shards is None:
                raise EvalConfigError("--merge needs --num-shards N, the size of the job array that ran the parts")
            bucketed.merge(config_from_args(args), args.ckpt, args.out, args.num_shards)
            return 0
        if args.shard_index is not None and args.num_shards is None:
            raise EvalConfigError("--shard-index needs --num-shards")
        evaluate(config_from_args(args), args.ckpt, args.out, show_progress=not args.no_progress,
                 shard_index=args.shard_index, num_shards=args.num_shards)
    except (EvalConfigError, EvalPlanError, CheckpointError, RenderBackendError, FileNotFoundError) as exc:
        print(f"scvc eval: {exc}", file=sys.stderr)
        return 2
    return 0
