"""``scvc export``: a training checkpoint as an inference checkpoint, with its provenance beside it.

    scvc export --ckpt runs/lift_reference/version_0/checkpoints/epoch=26-step=7000.ckpt \\
                --out checkpoints/lift_reference.ckpt [--eval evals/lift_reference/fresh_7000 ...]

Writes ``OUT`` (EMA weights, stored hyper-parameters, block spec, normalisation statistics, sampler range, what it
was trained on; no optimizer state: :func:`scvc_lightning.checkpoints.export_inference_checkpoint`) and
``OUT`` with ``.json`` for ``.ckpt``: the provenance (training command and commit, shard fingerprint, source
checkpoint and its sha256, the exported file's sha256 and size) and, for each ``--eval`` directory that evaluated
this file (its ``eval_config.json`` names the exported file's sha256), the measured success with its Wilson 95%
interval. Run it again with ``--eval`` after evaluating the exported file: the checkpoint is rewritten byte for
byte identical (the record depends only on its inputs) and the provenance gains the evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scvc_lightning.checkpoints import evaluation_record, export_inference_checkpoint
from scvc_lightning.commands import fail
from scvc_lightning.errors import SCVCError
from scvc_lightning.runs import git_commit, sha256_file, write_json_atomic


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc export", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a checkpoint written by `scvc fit`")
    parser.add_argument("--out", required=True, help="the inference checkpoint to write (.ckpt)")
    parser.add_argument("--weights", choices=("ema", "current"), default="ema",
                        help="which weights to keep (default: ema, the average)")
    parser.add_argument("--eval", nargs="*", default=[], metavar="DIR",
                        help="`scvc eval` directories of the exported file, recorded with their success rates")
    parser.add_argument("--train-command", help="the fit's command line, for checkpoints that do not record it")
    parser.add_argument("--train-commit", help="the fit's git commit, for checkpoints that do not record it")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if out.suffix != ".ckpt":
        print(f"scvc export: --out {out} must end in .ckpt (its provenance goes to the .json beside it)",
              file=sys.stderr)
        return 2
    source = Path(args.ckpt)
    if not source.is_file():
        print(f"scvc export: --ckpt {source} does not exist; pass a .ckpt written by `scvc fit`", file=sys.stderr)
        return 2
    training = {k: v for k, v in (("command", args.train_command), ("commit", args.train_commit)) if v}
    try:
        record = export_inference_checkpoint(source, out, weights=args.weights, training=training)
        sha = sha256_file(out)
        evaluations = [evaluation_record(Path(d), sha) for d in args.eval]
    except (SCVCError, FileNotFoundError, ValueError) as exc:
        return fail("scvc export", exc)
    commit = git_commit(Path.cwd())
    provenance = {"file": out.name, "sha256": sha, "size_bytes": out.stat().st_size, **record,
                  "exported_at_commit": None if commit is None else str(commit), "evaluations": evaluations}
    sidecar = out.with_suffix(".json")
    write_json_atomic(sidecar, provenance)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, sha256 {sha[:16]}...) and {sidecar}")
    for e in evaluations:
        print(f"  {e['dir']}: {e['successes']}/{e['trials']} ({100 * e['rate']:.1f}%, Wilson 95% "
              f"[{100 * e['low']:.1f}, {100 * e['high']:.1f}])")
    print(json.dumps({k: provenance[k] for k in ("source", "shards", "training") if k in provenance}, indent=1))
    return 0
