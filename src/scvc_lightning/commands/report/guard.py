"""``scvc report guard``: parse, print, exit code over :mod:`scvc_lightning.report.guard_dashboard`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.report import guard_dashboard as guard
from scvc_lightning.report.guard_dashboard import GUARD_KEY, last_values_table, load_guard_runs, plot_guard


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scvc report guard", description=guard.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                   help="a logger version directory or a parent of several (e.g. runs/ or runs/<name>)")
    p.add_argument("--out", required=True, help="FILE.png, or FILE.html for a page with the figure and a table")
    p.add_argument("--per-sigma", action="store_true", help="add one panel per run with the ratio at each sigma")
    p.add_argument("--title", default=None)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if Path(args.out).suffix.lower() not in (".png", ".html"):
        print(f"scvc report guard: --out must end in .png or .html, got {args.out!r}", file=sys.stderr)
        return 2
    skipped: list[Path] = []
    try:
        runs = load_guard_runs(args.run_dirs, skipped=skipped)
        out = plot_guard(runs, args.out, per_sigma=args.per_sigma, title=args.title)
    except (SCVCError, FileNotFoundError) as exc:
        return fail("scvc report guard", exc)
    for log_dir in skipped:
        print(f"note: {log_dir} has no {GUARD_KEY} (not plotted)", file=sys.stderr)
    print(f"{'run':<58} {'source':<13}{'last step':>10}{'last guard':>12}{'1/(1+4l)':>10}")
    for row in last_values_table(runs):
        print(f"{row['run']:<58} {row['source']:<13}{row['last step']:>10}{row['last guard']:>12}"
              f"{row['1/(1+4 lambda)']:>10}")
    print(f"wrote {out}")
    return 0
