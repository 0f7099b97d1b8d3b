"""``scvc report ghosting``: parse, print, exit code over :mod:`scvc_lightning.report.ghosting`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.report import ghosting
from scvc_lightning.report.ghosting import ghosting_predictions, heldout_pairs, write_ghosting_figure


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scvc report ghosting", description=ghosting.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", action="append", required=True, help="a checkpoint written by `scvc fit`; give it twice")
    p.add_argument("--label", action="append", default=None,
                   help="names of the two checkpoints in the header (default: their frames and lambda)")
    p.add_argument("--pairs", required=True, help="shard directory (index.json) with held-out pairs")
    p.add_argument("--out", required=True, help="FILE.png")
    p.add_argument("--num-pairs", type=int, default=3)
    p.add_argument("--select", choices=("largest", "first"), default="largest")
    p.add_argument("--split", choices=("heldout", "train"), default="heldout")
    p.add_argument("--mode", choices=("one-step", "sampler"), default="one-step")
    p.add_argument("--sigma", type=float, default=1.0, help="noise level of the one-step x0 prediction")
    p.add_argument("--num-steps", type=int, default=None, help="sampler steps (--mode sampler)")
    p.add_argument("--seed", type=int, default=0, help="seed of the shared noise draw")
    p.add_argument("--scale", type=int, default=3, help="pixel enlargement of each image")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    err = None
    if len(args.ckpt) != 2:
        err = f"give exactly two checkpoints (--ckpt A --ckpt B), got {len(args.ckpt)}"
    elif args.label is not None and len(args.label) != 2:
        err = f"give --label twice (one per checkpoint) or not at all, got {len(args.label)}"
    elif not args.out.lower().endswith(".png"):
        err = f"--out must end in .png, got {args.out!r}"
    elif args.num_pairs < 1 or args.scale < 1 or not args.sigma > 0:
        err = "--num-pairs and --scale must be >= 1 and --sigma > 0"
    else:
        missing = [c for c in args.ckpt if not Path(c).is_file()]
        if missing:
            err = f"checkpoint not found: {missing}"
    if err:
        print(f"scvc report ghosting: {err}", file=sys.stderr)
        return 2
    from scvc_lightning.module import SCVCModule

    try:
        modules = [SCVCModule.load_for_inference(c) for c in args.ckpt]
        batch = heldout_pairs(args.pairs, args.num_pairs, args.select, args.split)
        preds = ghosting_predictions(modules, batch, args.label, args.mode, args.sigma, args.seed, args.num_steps)
        out = write_ghosting_figure(preds, args.out, args.scale)
    except (SCVCError, ValueError, FileNotFoundError, KeyError) as exc:  # SCVCError: shards (ShardError), ...
        return fail("scvc report ghosting", exc)
    print(f"pairs: {preds.keys}\nA = {args.ckpt[0]} ({preds.labels[0]})\nB = {args.ckpt[1]} ({preds.labels[1]})\n"
          f"{preds.description}\nwrote {out}")
    return 0
