"""``scvc render``: parse, print, exit code over :mod:`scvc_lightning.sim.render`."""

from __future__ import annotations

import argparse
import json

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.sim import render
from scvc_lightning.sim.render import load_config, render_dataset


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc render", description=render.__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/render.yaml", help="render YAML (default: %(default)s)")
    parser.add_argument("--shard-index", type=int, default=0, help="this job-array task's index (default 0)")
    parser.add_argument("--num-shards", type=int, default=1, help="number of job-array tasks (default 1)")
    parser.add_argument("--workers", type=int, default=1, help="spawned render processes (default 1)")
    parser.add_argument("--max-shards", type=int, default=None, help="build at most this many shards, then stop")
    parser.add_argument("--output-dir", default=None, help="override output_dir of the config")
    parser.add_argument("--work-dir", default=None, help="override work_dir (episodes, manifest parts)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--latents", default=None, metavar="CONFIG",
                        help="also store each image's latent frame in the shards, encoded with the codec of CONFIG "
                             "(a fit config's model.codec, e.g. configs/cosmos/tiny_wan.yaml, or a class_path / "
                             "init_args YAML); already-rendered shards are only encoded (docs/cosmos.md)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = load_config(args.config, {"output_dir": args.output_dir, "work_dir": args.work_dir})
        if args.latents:  # build the codec first: a bad codec config fails before any rendering
            from scvc_lightning.data.latent_shards import add_latents, build_codec

            codec, spec = build_codec(args.latents)
        summary = render_dataset(config, shard_index=args.shard_index, num_shards=args.num_shards,
                                 workers=args.workers, max_shards=args.max_shards,
                                 show_progress=not args.no_progress)
        if args.latents:
            summary["latents"] = {"config": args.latents, "codec": spec,
                                  **add_latents(config.output_dir, codec, init=spec["init_args"])}
    except (SCVCError, FileNotFoundError, ValueError, ImportError) as exc:
        return fail("scvc render", exc)
    print(json.dumps(summary, indent=1, sort_keys=True))
    return 0
