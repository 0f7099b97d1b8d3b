"""``scvc compare``: parse, print, exit code over :mod:`scvc_lightning.evaluation.compare`."""

from __future__ import annotations

import argparse
import sys
import warnings

from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.evaluation.compare import DEFAULT_RESAMPLES, compare_dirs
from scvc_lightning.evaluation.records import RESULTS_FILENAME, TruncatedRecordWarning
from scvc_lightning.report.tables import (COMPARISON_JSON, FOREST_PNG, TABLE_CSV, TABLE_MD, markdown_table,
                                          write_comparison)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scvc compare",
        description="Paired task bootstrap of two evaluation runs, per bucket (paper Table II). Each run is a "
        f"directory holding {RESULTS_FILENAME} (or that file).",
    )
    parser.add_argument("control", help="control run (lambda_CV = 0): directory with episodes.jsonl")
    parser.add_argument("method", help="method run (SCVC): directory with episodes.jsonl")
    parser.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES,
                        help=f"bootstrap resamples per bucket (default {DEFAULT_RESAMPLES:,}, as in the paper)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    parser.add_argument("--confidence", type=float, default=0.95, help="interval level (default 0.95)")
    parser.add_argument("--out", default=None,
                        help="directory for table.md, table.csv, forest.png, comparison.json (default: print only)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.resamples < 1:
        print(f"scvc compare: error: --resamples must be >= 1, got {args.resamples}", file=sys.stderr)
        return 2
    if not 0.0 < args.confidence < 1.0:
        print(f"scvc compare: error: --confidence must lie in (0, 1), got {args.confidence}", file=sys.stderr)
        return 2
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", TruncatedRecordWarning)
            try:
                rows, settings, num_seed_mismatches = compare_dirs(args.control, args.method,
                                                                   num_resamples=args.resamples, seed=args.seed,
                                                                   confidence=args.confidence)
            finally:  # a truncated last record is worth knowing even when the pairing then fails
                for warning in caught:
                    print(f"scvc compare: warning: {warning.message}", file=sys.stderr)
    except (SCVCError, FileNotFoundError) as err:  # unreadable or unpaired runs (RecordError, CellMismatchError)
        return fail("scvc compare: error", err)
    if num_seed_mismatches:
        print(f"scvc compare: warning: {num_seed_mismatches} cells ran with different episode seeds in the two "
              "runs; the comparison stays paired by task, but initial states may differ", file=sys.stderr)
    print(markdown_table(rows, seed=args.seed), end="")
    if args.out is None:
        print(f"(pass --out DIR to write {TABLE_MD}, {TABLE_CSV}, {FOREST_PNG}, {COMPARISON_JSON})", file=sys.stderr)
        return 0
    paths = write_comparison(rows, args.out, settings)
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0
