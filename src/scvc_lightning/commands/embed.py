"""``scvc embed``: instruction text embeddings into a cache that training and evaluation look up.

    scvc embed --encoder /models/t5-11b --instructions instructions.txt --out text/libero_t5.safetensors
    scvc embed --encoder /models/t5-11b --from-shards shards/libero --out text/libero_t5.safetensors
    scvc embed --encoder /models/t5-11b --instruction "put the bowl on the plate" --out text/libero_t5.safetensors
    scvc embed --import-released-pickle Cosmos-Policy-LIBERO-Predict2-2B/libero_t5_embeddings.pkl \\
        --out text/libero_t5.safetensors

With ``--encoder``: the T5 encoder and tokenizer of a local directory (transformers, nothing downloads) embed each
instruction as Cosmos-Predict2 and Cosmos Policy do (padded to --max-length 512 tokens, zero past the instruction);
instructions already in the cache are kept, not recomputed. With ``--import-released-pickle``: the release's
embeddings file, which is a pickle, so for a file you trust only. The cache is one safetensors file, one entry
per instruction, recording the encoder's name, width and length (:mod:`scvc_lightning.text.cache`).
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback

from scvc_lightning.errors import SCVCError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc embed", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--out", required=True, metavar="CACHE.safetensors", help="the cache to write or add to")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--encoder", metavar="DIR", help="a local T5 encoder directory (config, weights, tokenizer)")
    source.add_argument("--import-released-pickle", metavar="PATH",
                        help="unpickles: only for a file you trust (the release's libero_t5_embeddings.pkl)")
    what = parser.add_argument_group("instructions to embed (with --encoder; combine freely)")
    what.add_argument("--instructions", metavar="FILE", help="a text file, one instruction per line")
    what.add_argument("--from-shards", metavar="DIR", help="every sample's language instruction in a shard directory")
    what.add_argument("--instruction", action="append", default=[], metavar="TEXT", help="one instruction (repeatable)")
    enc = parser.add_argument_group("encoding (with --encoder)")
    enc.add_argument("--max-length", type=int, default=512, help="tokens per instruction, padded (default 512)")
    enc.add_argument("--batch-size", type=int, default=8, help="instructions per encoder call (default 8)")
    enc.add_argument("--device", default="cpu", help="where the encoder runs (default cpu)")
    enc.add_argument("--encoder-dtype", choices=("float32", "bfloat16", "float16"), default="float32",
                     help="the encoder's weights (default float32)")
    enc.add_argument("--encoder-name", help="the encoder name the cache records (default: the directory's name)")
    parser.add_argument("--dtype", choices=("bfloat16", "float32", "float16"), default="bfloat16",
                        help="how the embeddings are stored (default bfloat16, as the release stores them)")
    parser.add_argument("--overwrite", action="store_true", help="replace the cache instead of adding to it")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    listed = args.instructions or args.from_shards or args.instruction
    if args.encoder and not listed:
        parser.error("--encoder needs the instructions to embed: --instructions FILE, --from-shards DIR or "
                     "--instruction TEXT")
    if args.import_released_pickle and listed:
        parser.error("--import-released-pickle imports the file's own instructions; add others with --encoder")
    try:
        if args.import_released_pickle:
            from scvc_lightning.text.released import import_into_cache

            cache = import_into_cache(args.out, args.import_released_pickle, overwrite=args.overwrite,
                                      store_dtype=args.dtype)
            added = None
        else:
            from scvc_lightning.text.instructions import instructions_from_shards, read_instruction_file
            from scvc_lightning.text.t5 import embed_into_cache

            wanted = list(args.instruction)
            if args.instructions:
                wanted += read_instruction_file(args.instructions)
            if args.from_shards:
                wanted += instructions_from_shards(args.from_shards)
            cache, added = embed_into_cache(
                args.out, args.encoder, wanted, overwrite=args.overwrite, max_length=args.max_length,
                batch_size=args.batch_size, device=args.device, dtype=args.encoder_dtype,
                encoder_name=args.encoder_name, store_dtype=args.dtype)
    except SCVCError as exc:
        if os.environ.get("SCVC_DEBUG"):
            traceback.print_exc()
        print(f"scvc embed: {exc}", file=sys.stderr)
        return 2
    what = "imported" if added is None else f"{len(added)} encoded"
    print(f"wrote {args.out}: {len(cache)} instructions ({what}), encoder {cache.encoder}, width {cache.width}, "
          f"max_length {cache.max_length}, stored as {args.dtype}")
    for text in (added or [])[:20]:
        print(f"  + {text}")
    return 0
