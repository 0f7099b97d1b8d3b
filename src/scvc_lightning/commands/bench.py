"""``scvc bench``: the performance figures of scvc_lightning, measured side by side in one run, as a markdown table.

What each row measures is in :mod:`scvc_lightning.benchmarks`; this module only parses, prints and writes.
``--device cuda`` on a machine without a CUDA device ends with one line naming the problem and the way out
(exit code 2) before anything is measured.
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
                        help="comma-separated rows to skip: data, fit, render, eval, large, liberoplus, cosmos, "
                             "cosmos2b")
    parser.add_argument("--only", default="",
                        help="comma-separated groups of rows to run, the others left out: step, data, fit, render, "
                             "eval, large, liberoplus, cosmos, cosmos2b, bootstrap (e.g. --device cuda --only "
                             "cosmos2b: the Cosmos-Predict2-2B rows, scripts/gpu_check.sh)")
    parser.add_argument("--device", default=None, choices=("cpu", "cuda"),
                        help="cpu or cuda (default: cuda when available); cuda without a CUDA device is refused")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    parser.add_argument("--cosmos2b-batch", type=int, default=None, metavar="PAIRS",
                        help="pairs per batch of the 2B rows with gradient checkpointing (default: "
                             "scvc_lightning.benchmarks.cosmos2b.DEFAULT_BATCH, 8, for one 80 GB GPU)")
    parser.add_argument("--cosmos2b-small-batch", type=int, default=None, metavar="PAIRS",
                        help="pairs per batch of the 2B step with and without checkpointing (default 1: without "
                             "checkpointing one pair is what an 80 GB GPU holds)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    from scvc_lightning.benchmarks.table import ROW_GROUPS, SKIP_NAMES, markdown, run, write_json, write_report
    from scvc_lightning.commands import fail
    from scvc_lightning.errors import SCVCError

    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    unknown = skip - set(SKIP_NAMES)
    if unknown:
        parser.error(f"--skip {sorted(unknown)}: choose from {', '.join(SKIP_NAMES)}")
    only = {s.strip() for s in args.only.split(",") if s.strip()} or None
    if only is not None and only - set(ROW_GROUPS):
        parser.error(f"--only {sorted(only - set(ROW_GROUPS))}: choose from {', '.join(ROW_GROUPS)}")
    for flag, value in (("--cosmos2b-batch", args.cosmos2b_batch),
                        ("--cosmos2b-small-batch", args.cosmos2b_small_batch)):
        if value is not None and value < 1:
            parser.error(f"{flag} {value}: give a number of pairs >= 1")
    # `python -m scvc_lightning.benchmarks` runs scvc_lightning/benchmarks/__main__.py
    via_module = Path(sys.argv[0]).parent.name == "benchmarks"
    prefix = "python -m scvc_lightning.benchmarks " if via_module else "scvc bench "
    command = prefix + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        rows, facts = run(args.quick, args.shards, skip, args.device, only, args.cosmos2b_batch,
                          args.cosmos2b_small_batch)
    except SCVCError as err:  # --device cuda without a CUDA device: one line, before anything is measured
        return fail("scvc bench", err)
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
    if args.json is not None:
        write_json(args.json, rows, facts, command.strip())
    return 0


if __name__ == "__main__":
    sys.exit(main())
