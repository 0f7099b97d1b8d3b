"""``scvc report curve``: parse, print, exit code over :mod:`scvc_lightning.report.curve`."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from scvc_lightning.cameras import NOMINAL_BUCKET
from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.report import curve
from scvc_lightning.report.curve import curve_point, curve_table, draw_curve


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc report curve", description=curve.__doc__.split("\n\n")[0])
    parser.add_argument("eval_dirs", nargs="+", help="directories written by `scvc eval --out`, one per checkpoint")
    parser.add_argument("--out", required=True, type=Path, help="PNG to write (the table goes beside it as .json)")
    parser.add_argument("--bucket", default=NOMINAL_BUCKET, help="bucket whose pooled success is plotted")
    parser.add_argument("--target", type=float, help="success rate to draw as the bar (a proportion, e.g. 0.8)")
    parser.add_argument("--title", help="figure title")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.target is not None and not 0 < args.target <= 1:
        parser.error(f"--target {args.target}: give a proportion in (0, 1], e.g. 0.8")
    try:
        points = sorted((curve_point(d, args.bucket) for d in args.eval_dirs), key=lambda p: (p.step, p.eval_dir))
    except (SCVCError, FileNotFoundError) as exc:  # a directory without a point (CurveError), unreadable records
        return fail("scvc report curve", exc)
    draw_curve(points, args.out, args.bucket, args.target, args.title)
    args.out.with_suffix(".json").write_text(json.dumps([asdict(p) for p in points], indent=2) + "\n")
    print(curve_table(points, args.bucket))
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0
