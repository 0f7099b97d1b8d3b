"""``scvc bench``: the performance figures of scvc_lightning, measured side by side in one run, as a markdown table.

What each row measures is in :mod:`scvc_lightning.benchmarks`; this module only parses, prints and writes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="fewer rounds and episodes (about 3 to 4 minutes on 2 cores)")
    parser.add_argument("--out", type=Path, default=None, help="also write the table to this markdown file")
    parser.add_argument("--shards", type=Path, default=Path("shards"),
                        help="shard directory for the data and eval rows (default: %(default)s)")
    parser.add_argument("--skip", default="",
                        help="comma-separated rows to skip: data, fit, render, eval, large, liberoplus, cosmos")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    from scvc_lightning.benchmarks.table import SKIP_NAMES, markdown, run, write_report

    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    unknown = skip - set(SKIP_NAMES)
    if unknown:
        parser.error(f"--skip {sorted(unknown)}: choose from {', '.join(SKIP_NAMES)}")
    # `python -m scvc_lightning.benchmarks` runs scvc_lightning/benchmarks/__main__.py
    via_module = Path(sys.argv[0]).parent.name == "benchmarks"
    prefix = "python -m scvc_lightning.benchmarks " if via_module else "scvc bench "
    command = prefix + " ".join(sys.argv[1:] if argv is None else argv)
    rows, facts = run(args.quick, args.shards, skip, args.device)
    load = os.getloadavg()[0]
    shared = None
    # the 1-minute load at the start measures the other jobs; the load at the end includes this run's own work
    if float(facts["load average at start (1/5/15 min)"].split()[0]) > 0.5 * (os.cpu_count() or 1):
        shared = (f"Note: the machine was shared (load average {facts['load average at start (1/5/15 min)']} at "
                  f"start, {load:.2f} at the end on {os.cpu_count()} cores); absolute times are inflated, the "
                  "interleaved ratios much less so.")
    text = markdown(rows, facts, command.strip(), shared)
    print(text)
    if args.out is not None:
        write_report(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
