"""``scvc eval``: parse, print, exit code over the one evaluation driver (:mod:`scvc_lightning.evaluation.driver`);
the config's ``benchmark`` picks robosuite tasks (``configs/eval.yaml``) or LIBERO-Plus
(``configs/eval_liberoplus.yaml``)."""

from __future__ import annotations

import argparse
import dataclasses

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.evaluation import driver
from scvc_lightning.evaluation.config import ALL_BUCKETS, ENV_STEPS, EvalConfig, EvalConfigError, read_eval_yaml
from scvc_lightning.evaluation.masking import FILLS, MASK_TARGETS
from scvc_lightning.evaluation.summary import summary_markdown

# command-line flag -> config key; a flag whose key the benchmark's config lacks is refused by name
OVERRIDES = {"workers": "workers", "batch_size": "batch_size", "official_tasks": "official_tasks", "tasks": "tasks",
             "buckets": "buckets", "trials": "trials", "tuples_per_bucket": "tuples_per_bucket",
             "num_sample_steps": "num_sample_steps", "num_execute_steps": "num_execute_steps", "seed": "seed",
             "weights": "weights", "fill": "fill", "videos": "videos", "env_step": "env_step",
             "suites": "suites", "base_tasks": "base_tasks"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc eval", description=driver.__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/eval.yaml", help="eval YAML (default: %(default)s)")
    parser.add_argument("--ckpt", required=True, help="checkpoint written by `scvc fit`")
    parser.add_argument("--out", required=True, help="run directory (episodes.jsonl, summaries, videos)")
    parser.add_argument("--workers", type=int, help="evaluation processes (overrides the config)")
    parser.add_argument("--batch-size", type=int, help="episodes per worker in lock-step (overrides the config; "
                                                       "LIBERO-Plus: tasks per worker in lock-step)")
    parser.add_argument("--official-tasks", help="LIBERO-Plus task_classification.json (overrides the config)")
    parser.add_argument("--tasks", nargs="+", help="override tasks")
    parser.add_argument("--buckets", nargs="+", help=f"override buckets ({ALL_BUCKETS!r}: nominal and every bucket)")
    parser.add_argument("--trials", type=int, help="override trials per cell")
    parser.add_argument("--tuples-per-bucket", type=int, help="override tuples_per_bucket")
    parser.add_argument("--max-steps", type=int, help="one step limit for every entry of max_steps")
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
    """The YAML of ``--config`` with the command line's overrides, validated by its benchmark's config class."""
    data = read_eval_yaml(args.config)
    cls = driver.config_class(data)
    keys = {f.name for f in dataclasses.fields(cls)}
    given = {key: getattr(args, flag) for flag, key in OVERRIDES.items() if getattr(args, flag) is not None}
    if args.allow_mismatch:
        given["allow_mismatch"] = True
    if args.mask is not None:
        given["mask"] = None if args.mask == "none" else args.mask
    for key in given:
        if key not in keys:
            flag = "--" + key.replace("_", "-")
            raise EvalConfigError(f"{flag} is not a setting of benchmark {cls.BENCHMARK!r} ({args.config}); its keys "
                                  f"are {sorted(keys)}")
    if given.get("buckets") == [ALL_BUCKETS]:
        given["buckets"] = ALL_BUCKETS
    merged = {**data, **given}
    if args.max_steps is not None:  # one limit for each of the tasks (robosuite) or suites (LIBERO-Plus) evaluated
        by = cls.STEP_LIMIT_KEY
        entries = merged[by] if by in merged else cls.__dataclass_fields__[by].default_factory()
        merged["max_steps"] = {entry: args.max_steps for entry in entries or []}
    return cls.from_dict(merged, "command line")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = config_from_args(args)
        if args.merge:
            if args.num_shards is None:
                raise EvalConfigError("--merge needs --num-shards N, the size of the job array that ran the parts")
            data = driver.merge(config, args.ckpt, args.out, args.num_shards)
        else:
            data = driver.evaluate(config, args.ckpt, args.out, show_progress=not args.no_progress,
                                   shard_index=args.shard_index, num_shards=args.num_shards)
    except (SCVCError, FileNotFoundError) as exc:
        return fail("scvc eval", exc)
    print(summary_markdown(data))
    return 0
